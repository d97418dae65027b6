"""Sim-to-sim: the native-MuJoCo observation equals the training env's for the same state,
the full-contact model collides every robot geom, and a short run writes its metrics."""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import export_policy
import hinf_ppo_aliengo as hp
import sim2sim
from envs import aliengo

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_observation_from_mjdata_matches_the_training_env(nominal):
    env = nominal.env
    state = nominal.reset(jax.random.PRNGKey(4))
    action = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, 12), jnp.float32)
    for _ in range(5):  # a moving, tilted robot, not the spawn pose
        state = nominal.step(state, action)
    data = mujoco.MjData(env.mj_model)
    data.qpos[:] = np.asarray(state.pipeline_state.qpos)
    data.qvel[:] = np.asarray(state.pipeline_state.qvel)
    mujoco.mj_kinematics(env.mj_model, data)
    frame = sim2sim.proprio_frame(data, np.asarray(state.info["command"]), np.asarray(action),
                                  aliengo.DEFAULT_JOINT_POS)
    newest = np.asarray(state.obs["state"])[-45:]  # the env's newest frame (noise off)
    np.testing.assert_allclose(frame, newest, atol=1e-5)
    assert np.abs(frame[3:6]).max() > 0.01  # the base really rotates


def test_full_contact_model_collides_every_robot_geom_with_the_floor():
    model, _ = sim2sim.full_contact_model("flat", 0.5, 0.002)
    floor = model.geom("floor").id
    for g in range(model.ngeom):
        if g != floor:
            assert model.geom_contype[g] & model.geom_conaffinity[floor] == 0  # no self pairs
            assert model.geom_conaffinity[g] & model.geom_contype[floor]


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """A policy trained for a few iterations (a real, if poor, walker) exported."""
    folder = tmp_path_factory.mktemp("sim2sim")
    old = os.getcwd()
    os.chdir(folder)
    try:
        hp.main(hp.Args(num_envs=8, rollout_length=4, num_minibatches=2, update_epochs=2,
                        actor_hidden=(16,), critic_hidden=(16,), terrain="flat", iterations=2,
                        run_name="walker", variant="ours"))
    finally:
        os.chdir(old)
    export_dir = str(folder / "export")
    export_policy.export(str(folder / "runs" / "walker" / "policy.npz"), export_dir)
    return export_dir


def test_a_short_sim2sim_run_completes_and_writes_metrics(exported):
    out = os.path.join(exported, "metrics.json")
    result = subprocess.run(
        [sys.executable, os.path.join(REPO, "sim2sim.py"), exported, "--protocol", "sudden",
         "--seconds", "1.0", "--out", out],
        capture_output=True, text=True, timeout=300, cwd=REPO)
    assert result.returncode == 0, result.stderr
    with open(out) as f:
        metrics = json.load(f)
    assert metrics["protocol"] == "sudden" and isinstance(metrics["fell"], bool)
    assert np.isfinite(metrics["mean_vx"]) and metrics["tracking_error"] >= 0.0
    assert "no fall" in result.stdout or "fell at" in result.stdout


def test_missing_export_is_one_clear_line(tmp_path):
    result = subprocess.run([sys.executable, os.path.join(REPO, "sim2sim.py"), str(tmp_path)],
                            capture_output=True, text=True, timeout=120, cwd=REPO)
    assert result.returncode == 2 and result.stderr.startswith("error: no policy.npz")
