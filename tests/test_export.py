"""Export: the NumPy forward pass of an exported policy reproduces the training script's JAX
actor, and the manifest states the controller contract."""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import export_policy
import hinf_ppo_aliengo as hp
import run_utils
from deploy.numpy_policy import NumpyPolicy
from envs import aliengo, legged

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def trained_like_policy(tmp_path_factory):
    """A policy.npz as the training script writes it, with random weights and normaliser."""
    path = str(tmp_path_factory.mktemp("policy") / "policy.npz")
    actor = hp.GaussianPolicy((64, 32), 12, 0.5)
    params = actor.init(jax.random.PRNGKey(0), jnp.zeros((1, 270)))
    rng = np.random.default_rng(0)
    stats = hp.RunningStats(jnp.asarray(rng.normal(size=270), jnp.float32),
                            jnp.asarray(rng.uniform(0.01, 4.0, 270), jnp.float32),
                            jnp.float32(1000.0))
    arrays = {f"actor{k}": v for k, v in run_utils.flatten_with_names(params).items()}
    arrays["obs_mean"], arrays["obs_var"] = np.asarray(stats.mean), np.asarray(stats.var)
    meta = {"robot": "aliengo", "actor_hidden": [64, 32], "obs_size": 270, "action_size": 12,
            "history_length": 6, "action_scale": 0.5, "control_dt": 0.02}
    arrays["__meta__"] = np.array(json.dumps(meta))
    run_utils.write_npz(path, arrays)
    return path, actor, params, stats


def test_numpy_actions_match_the_jax_actor(trained_like_policy, tmp_path):
    path, actor, params, stats = trained_like_policy
    npz_path, json_path = export_policy.export(path, str(tmp_path))
    policy = NumpyPolicy(npz_path, json_path)
    obs = np.random.default_rng(1).normal(size=(256, 270)).astype(np.float32) * 3.0
    jax_action, _ = actor.apply(params, stats.normalise(jnp.asarray(obs)))
    np.testing.assert_allclose(policy.act(obs), np.asarray(jax_action), atol=1e-5)
    # the whole path to joint targets, with the clip
    targets = policy.joint_targets(np.full(12, 20.0))
    np.testing.assert_allclose(targets, aliengo.DEFAULT_JOINT_POS + 0.5 * 10.0, atol=1e-6)


def test_manifest_states_the_controller_contract(trained_like_policy, tmp_path):
    path = trained_like_policy[0]
    _, json_path = export_policy.export(path, str(tmp_path))
    with open(json_path) as f:
        manifest = json.load(f)
    observation = manifest["observation"]
    frame = sum(part["size"] for part in observation["frame"])
    assert frame == legged.PROPRIO_SIZE and frame * observation["history_length"] == 270
    assert [p["name"] for p in observation["frame"]][:3] == ["command", "base_ang_vel",
                                                              "projected_gravity"]
    assert manifest["joint_names"] == list(aliengo.JOINT_NAMES)
    np.testing.assert_allclose(manifest["default_joint_pos"], aliengo.DEFAULT_JOINT_POS)
    assert manifest["pd"]["kp"] == 40.0 and manifest["pd"]["kd"] == 2.0
    assert manifest["control_dt"] == pytest.approx(0.02)
    assert manifest["network"]["layers"] == [[270, 64], [64, 32], [32, 12]]


def test_a_missing_or_foreign_file_is_one_clear_line(tmp_path):
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    for bad in (str(tmp_path / "missing.npz"), str(tmp_path / "other.npz")):
        result = subprocess.run([sys.executable, os.path.join(REPO, "export_policy.py"), bad],
                                capture_output=True, text=True, timeout=120, cwd=REPO)
        assert result.returncode == 2
        assert result.stderr.startswith("error:") and len(result.stderr.strip().splitlines()) == 1


def test_a_failed_export_leaves_the_previous_one_whole(trained_like_policy, tmp_path,
                                                       monkeypatch):
    """The files are written to temporary files and renamed: a write that fails half-way (a
    full disk, a kill) leaves the old export as it was and no temporary file behind."""
    path = trained_like_policy[0]
    export_policy.export(path, str(tmp_path))
    before = {name: (tmp_path / name).read_bytes() for name in ("policy.npz", "policy.json")}

    def half_written(f, **arrays):
        f.write(b"PK\x03\x04 half an archive")
        raise OSError("No space left on device")

    monkeypatch.setattr(export_policy.np, "savez", half_written)
    with pytest.raises(OSError, match="No space left"):
        export_policy.export(path, str(tmp_path))
    assert sorted(os.listdir(tmp_path)) == ["policy.json", "policy.npz"]
    assert {name: (tmp_path / name).read_bytes() for name in before} == before
