"""MJX's Warp implementation (`AliengoConfig(impl="warp")`): the env runs on it, follows MJX in
JAX, gets the randomised impratio, and the training script's per-env reset select handles its
state. Skipped where warp-lang is absent (CI installs requirements.txt only; warp-lang is in
requirements-warp.txt). On a CPU Warp's kernels compile once (about 40 s, cached in
~/.cache/warp) and then step 4 envs in about 60 ms per control step.

    PYTHONPATH=... python -m pytest -n 0 tests/test_warp.py
"""

import numpy as np
import pytest

pytest.importorskip("warp")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from envs import AliengoConfig, AliengoEnv, legged, randomisation  # noqa: E402

NUM_ENVS = 4
STEPS = 10  # control steps, 0.2 s
# Measured before the floor took the average with the terrain's coefficients (contact friction
# = the sampled value then; 4 randomised envs, frictions 0.30 / 1.43 / 1.75 / 1.36, actions
# 0.3 N(0, 1)):
# warp against jax, the largest difference over the 10 steps was 1.1 mm in base height,
# 0.055 m/s in base linear velocity and 0.59 rad/s in angular velocity (of up to 3.8 rad/s),
# all in the env at friction 0.30, whose feet slip; the env at 1.43 agreed to 1e-6. The two
# solve different contact sets (Warp keeps 1 contact per foot on flat ground, MJX in JAX 4)
# with 4 unconverged Newton iterations, so they part slowly. Without the impratio written for
# Warp (impratio_invsqrt left at 1) the env at friction 1.75 sank 23 mm lower and the linear
# velocities differed by 0.34 m/s, which these bounds reject.
HEIGHT_TOL = 0.005  # m
LIN_VEL_TOL = 0.15  # m/s
ANG_VEL_TOL = 1.0  # rad/s


def make_env(impl: str) -> AliengoEnv:
    return AliengoEnv(AliengoConfig(
        terrain="flat", impl=impl, naconmax=legged.WARP_CONTACTS_PER_ENV * NUM_ENVS))


@pytest.fixture(scope="module")
def rollouts():
    """{impl: (env, jitted step, first state, last state, (STEPS, NUM_ENVS, 9) base positions
    and velocities)} from the same reset keys and actions, randomisation on."""
    keys = jax.random.split(jax.random.PRNGKey(0), NUM_ENVS)
    actions = 0.3 * jax.random.normal(jax.random.PRNGKey(1), (STEPS, NUM_ENVS, 12))
    out = {}
    for impl in ("jax", "warp"):
        env = make_env(impl)
        step = jax.jit(jax.vmap(env.step))
        first = state = jax.jit(jax.vmap(env.reset))(keys)
        trajectory = []
        for action in actions:
            state = step(state, action)
            data = state.pipeline_state
            # np.asarray waits for each step: a Warp call still running when the interpreter
            # exits can hang it
            trajectory.append(np.concatenate(
                [np.asarray(data.qpos[:, :3]), np.asarray(data.qvel[:, :6])], axis=1))
        out[impl] = (env, step, first, state, np.stack(trajectory))
    return out


def test_config_rejects_an_unknown_impl():
    with pytest.raises(ValueError, match="impl"):
        AliengoConfig(impl="cuda")


def test_warp_follows_jax_from_the_same_reset(rollouts):
    jax_run, warp_run = rollouts["jax"][4], rollouts["warp"][4]
    assert np.isfinite(warp_run).all()
    np.testing.assert_array_equal(
        rollouts["warp"][3].info["randomisation"]["friction"],
        rollouts["jax"][3].info["randomisation"]["friction"])
    assert not np.asarray(rollouts["warp"][3].done).any()  # all still standing
    difference = np.abs(warp_run - jax_run)
    assert difference[..., 2].max() < HEIGHT_TOL
    assert difference[..., 3:6].max() < LIN_VEL_TOL
    assert difference[..., 6:9].max() < ANG_VEL_TOL


def test_randomised_impratio_reaches_warp(rollouts):
    env = rollouts["warp"][0]
    params = randomisation.nominal_params(12)
    # the sampled coefficient whose contact with the terrain has friction 2.5
    params["friction"] = jnp.float32(2 * 2.5 - randomisation.TERRAIN_FRICTION)
    model = randomisation.apply_to_model(env.mjx_model, params, env.floor_geom_id)
    impratio = randomisation.pyramidal_impratio(2.5)
    assert float(impratio) > 10  # far from Warp's default of 1
    assert float(model.opt.impratio) == pytest.approx(float(impratio))
    # MuJoCo Warp reads only this derived field
    assert float(model.opt._impl.impratio_invsqrt) == pytest.approx(1.0 / np.sqrt(impratio),
                                                                    rel=1e-5)


def test_training_reset_select_handles_warp_state(rollouts):
    import hinf_ppo_aliengo

    _, step, fresh, finished, _ = rollouts["warp"]
    done = jnp.array([True, False, True, False])
    state = hinf_ppo_aliengo.tree_where(done, fresh, finished)
    qpos = np.asarray(state.pipeline_state.qpos)
    np.testing.assert_array_equal(qpos[0], np.asarray(fresh.pipeline_state.qpos[0]))
    np.testing.assert_array_equal(qpos[1], np.asarray(finished.pipeline_state.qpos[1]))
    after = step(state, jnp.zeros((NUM_ENVS, 12)))
    assert np.isfinite(np.asarray(after.pipeline_state.qpos)).all()
