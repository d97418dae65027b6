"""Sim-to-sim: the native-MuJoCo observation equals the training env's for the same state (both
robots), the full-contact model collides every robot geom, the biped's bookkeeping from MjData
equals its env's, and short runs write their metrics."""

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
import sim2sim
from envs import A1BipedConfig, A1BipedEnv, a1_biped, aliengo
from tests.conftest import JittedEnv
from tests.helpers import random_actor_arrays

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
WALKER = os.path.join(REPO, "docs", "walking_cpu", "combined_floor", "policy.npz")


def moved_to_mjdata(jitted, key: int, seed: int):
    """(env state, action, MjData of that state): five steps of one random action from a reset,
    a moving, tilted robot rather than the spawn pose."""
    state = jitted.reset(jax.random.PRNGKey(key))
    action = jnp.asarray(np.random.default_rng(seed).uniform(-1, 1, 12), jnp.float32)
    for _ in range(5):
        state = jitted.step(state, action)
    data = mujoco.MjData(jitted.env.mj_model)
    data.qpos[:] = np.asarray(state.pipeline_state.qpos)
    data.qvel[:] = np.asarray(state.pipeline_state.qvel)
    mujoco.mj_kinematics(jitted.env.mj_model, data)
    return state, action, data


def test_observation_from_mjdata_matches_the_training_env(nominal):
    state, action, data = moved_to_mjdata(nominal, key=4, seed=0)
    frame = sim2sim.proprio_frame(data, np.asarray(state.info["command"]), np.asarray(action),
                                  aliengo.DEFAULT_JOINT_POS)
    newest = np.asarray(state.obs["state"])[-45:]  # the env's newest frame (noise off)
    np.testing.assert_allclose(frame, newest, atol=1e-5)
    assert np.abs(frame[3:6]).max() > 0.01  # the base really rotates


@pytest.fixture(scope="module")
def biped():
    """The A1 without randomisation or observation noise (as tests/test_a1_biped.py's, so that
    the compiled programs are shared through the persistent cache)."""
    return JittedEnv(A1BipedEnv(A1BipedConfig(randomise=False, obs_noise=0.0)))


def test_biped_observation_and_bookkeeping_from_mjdata_match_the_training_env(biped):
    env = biped.env
    state, action, data = moved_to_mjdata(biped, key=3, seed=1)
    command = np.asarray(state.info["command"])
    frame = sim2sim.proprio_frame(data, command, np.asarray(action), a1_biped.DEFAULT_JOINT_POS)
    np.testing.assert_allclose(frame, np.asarray(state.obs["state"])[-45:], atol=1e-5)
    assert np.abs(frame[3:6]).max() > 0.01  # the base really rotates
    # The heading-frame velocity and R_task (r_ori-gated tracking) the metrics use.
    record = sim2sim.BipedWatch(env.mj_model, command)(data)
    lin_vel = np.asarray(state.obs["privileged_state"])[a1_biped.privileged_slice("lin_vel")]
    assert record["vx"] == pytest.approx(lin_vel[0] / a1_biped.OBS_SCALES["lin_vel"], abs=1e-5)
    assert record["task_reward"] == pytest.approx(float(state.info["task_reward"]), abs=1e-5)
    assert not record["fell"] and record["stood_up"] == float(state.info["stood_up"]) == 0.0


def test_biped_trunk_on_the_floor_is_one_fall_counted_once():
    model, _, _ = sim2sim.full_contact_model("a1_biped", physics_dt=0.002)
    data = mujoco.MjData(model)
    data.qpos[:] = model.qpos0
    data.qpos[2] = 0.04  # the trunk box in the floor
    data.qpos[7:19] = a1_biped.DEFAULT_JOINT_POS
    mujoco.mj_forward(model, data)
    assert model.geom("trunk").id in sim2sim.floor_contacts(model, data)
    watch = sim2sim.BipedWatch(model, (0.0, 0.0, 0.0))
    assert watch(data)["fell"] and not watch(data)["fell"]  # down until it stands up again
    assert watch.down == 1.0 and watch.stood_up == 0.0


@pytest.mark.parametrize("robot", ["aliengo", "a1_biped"])
def test_full_contact_model_collides_every_robot_geom_with_the_floor(robot):
    model, _, _ = sim2sim.full_contact_model(robot, "flat", 0.5, 0.002)
    floor = model.geom("floor").id
    for g in range(model.ngeom):
        if g != floor:
            assert model.geom_contype[g] & model.geom_conaffinity[floor] == 0  # no self pairs
            assert model.geom_conaffinity[g] & model.geom_contype[floor]
    assert model.opt.timestep == 0.002
    data = mujoco.MjData(model)  # on its side, 3 cm up: the trunk and thighs touch the floor
    data.qpos[:] = model.qpos0
    data.qpos[2], data.qpos[3:7] = 0.03, (np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0)
    mujoco.mj_forward(model, data)
    touching = {model.geom(g).name for g in sim2sim.floor_contacts(model, data)}
    assert {"trunk", "FR_thigh", "RR_thigh"} <= touching


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """The committed CPU-recipe walker (plain PPO with the velocity estimator, iteration 500:
    docs/walking_cpu/combined_floor/), exported. A real training script's file, without a
    training run in the suite."""
    export_dir = str(tmp_path_factory.mktemp("sim2sim") / "export")
    export_policy.export(WALKER, export_dir)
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


@pytest.fixture(scope="module")
def exported_biped(tmp_path_factory):
    """An A1 biped policy without training: a policy.npz in hinf_ppo_a1_biped.py's save_policy
    format (flax names, normaliser, __meta__) with small random weights, exported."""
    folder = tmp_path_factory.mktemp("sim2sim_biped")
    obs_size, hidden = 6 * 45, 16
    arrays = random_actor_arrays(obs_size, hidden)
    meta = {"script": "hinf_ppo_a1_biped.py", "robot": "a1_biped", "iteration": 0,
            "actor_hidden": [hidden], "activation": "elu", "obs_size": obs_size,
            "action_size": 12, "history_length": 6, "action_scale": 0.5, "control_dt": 0.02,
            "normaliser_clip": 10.0, "variant": "ours", "disturber": "hinf", "hinf_loss": "ours"}
    arrays["__meta__"] = np.array(json.dumps(meta))
    np.savez(folder / "policy.npz", **arrays)
    export_dir = str(folder / "export")
    export_policy.export(str(folder / "policy.npz"), export_dir)
    return export_dir


def test_a_short_biped_sim2sim_run_completes_and_writes_metrics(exported_biped, capsys):
    out = os.path.join(exported_biped, "metrics.json")
    code = sim2sim.main([exported_biped, "--protocol", "biped-impulse", "--axis", "y",
                         "--seconds", "1.0", "--out", out])
    assert code == 0, capsys.readouterr().err
    with open(out) as f:
        metrics = json.load(f)
    assert metrics["robot"] == "a1_biped" and metrics["protocol"] == "biped-impulse"
    assert metrics["axis"] == "y" and metrics["command"] == [0.0, 0.0, 0.0]
    assert isinstance(metrics["fell"], bool) and metrics["falls"] >= 0
    assert 0.0 <= metrics["stood_up_fraction"] <= 1.0 and 0.0 <= metrics["mean_r_ori"] <= 1.0
    assert np.isfinite(metrics["mean_vx"]) and 0.0 <= metrics["mean_cost"] <= a1_biped.R_TASK_MAX
    assert "falls, stood up" in capsys.readouterr().out


@pytest.mark.parametrize("flags, message", [
    (["--protocol", "sudden"], "error: --protocol: sudden does not apply to the a1_biped"),
    (["--terrain", "stairs_up"], "error: --terrain: the A1 biped runs on flat ground only"),
])
def test_a_protocol_or_terrain_the_biped_does_not_run_is_one_clear_line(
        exported_biped, capsys, flags, message):
    assert sim2sim.main([exported_biped, *flags]) == 2
    err = capsys.readouterr().err
    assert err.startswith(message) and err.count("\n") == 1


def test_missing_export_is_one_clear_line(tmp_path):
    result = subprocess.run([sys.executable, os.path.join(REPO, "sim2sim.py"), str(tmp_path)],
                            capture_output=True, text=True, timeout=120, cwd=REPO)
    assert result.returncode == 2 and result.stderr.startswith("error: no policy.npz")


def test_biped_bookkeeping_survives_a_retrace():
    """The cached env behind biped_bookkeeping is built eagerly: built inside the first trace,
    it held that trace's tracers and the next trace (after jax.clear_caches(), or new shapes)
    raised UnexpectedTracerError."""
    ngeom = sim2sim._biped_env().mj_model.ngeom
    sim2sim._biped_env.cache_clear()  # the first build happens inside the trace, as in a run
    args = (jnp.zeros(19).at[2].set(0.3).at[3].set(1.0), jnp.zeros(18), jnp.zeros((ngeom, 3)),
            jnp.zeros(9), jnp.zeros(3), jnp.array(0.0), jnp.array(False))
    first = sim2sim.biped_bookkeeping(*args)
    jax.clear_caches()
    second = sim2sim.biped_bookkeeping(*args)
    assert float(first["r_ori"]) == float(second["r_ori"])
