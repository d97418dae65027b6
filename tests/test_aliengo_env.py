"""The Aliengo env: standing, the external force, rewards in context, termination, commands,
determinism and numerical stability."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import AliengoConfig, AliengoEnv, disturbance, legged
from envs.aliengo import (
    R_TASK_MAX,
    REWARD_SCALES,
    privileged_slice,
)
from tests.helpers import body_rotation, centre_of_mass, with_info, with_qpos

ZERO_ACTION = jnp.zeros(12)


def run(jitted, state, steps, action=ZERO_ACTION):
    for _ in range(steps):
        state = jitted.step(state, action)
    return state


def test_observation_sizes_match_the_layout(nominal):
    state = nominal.reset(jax.random.PRNGKey(0))
    sizes = nominal.env.observation_size
    assert state.obs["state"].shape == sizes["state"] == (6 * 45,)
    assert state.obs["privileged_state"].shape == sizes["privileged_state"]


def test_reset_places_the_feet_just_above_the_ground(nominal):
    state = nominal.reset(jax.random.PRNGKey(1))
    feet_z = np.asarray(state.pipeline_state.geom_xpos[nominal.env.foot_geom_ids, 2])
    assert feet_z.min() - nominal.env.foot_radius == pytest.approx(0.005, abs=1e-4)


def test_reset_geometry_is_native_mujocos_at_the_same_pose(randomised):
    """The reset computes kinematics only (legged.spawn), so the geoms' poses, all a state's
    observation reads besides qpos and qvel, must be complete: native MuJoCo's mj_forward of
    the reset's qpos puts every geom where the reset did."""
    import mujoco
    env = randomised.env
    state = randomised.reset(jax.random.PRNGKey(3))
    data = mujoco.MjData(env.mj_model)
    data.qpos[:] = np.asarray(state.pipeline_state.qpos)
    mujoco.mj_forward(env.mj_model, data)
    np.testing.assert_allclose(np.asarray(state.pipeline_state.geom_xpos), data.geom_xpos,
                               atol=1e-5)
    np.testing.assert_allclose(np.asarray(state.pipeline_state.geom_xmat).reshape(-1, 9),
                               data.geom_xmat, atol=1e-5)
    assert float(np.abs(state.pipeline_state.qvel).max()) == 0.0  # at rest


def test_zero_action_stands_at_nominal_height_for_two_seconds(nominal):
    state = nominal.reset(jax.random.PRNGKey(0))
    heights = []
    for _ in range(100):  # 2 s at 50 Hz
        state = nominal.step(state, ZERO_ACTION)
        assert float(state.done) == 0.0
        heights.append(float(state.pipeline_state.qpos[2]))
    # settled for the last second, at the base-height target (0.33 m, measured standing height)
    assert np.ptp(heights[50:]) < 0.005
    assert heights[-1] == pytest.approx(nominal.env.config.base_height_target, abs=0.01)
    gravity = np.asarray(state.obs["privileged_state"][privileged_slice("proprio")][6:9])
    np.testing.assert_allclose(gravity, [0, 0, -1], atol=0.02)  # upright


def test_horizontal_force_accelerates_an_airborne_robot_at_f_over_m(nominal):
    env = nominal.env
    state = nominal.reset(jax.random.PRNGKey(0))
    qpos = state.pipeline_state.qpos.at[2].set(2.0)  # feet far off the ground
    state = with_info(with_qpos(state, qpos), disturbance=jnp.array([100.0, 0.0, 0.0]))
    com0 = centre_of_mass(env.mj_model, qpos)
    steps = 10
    state = run(nominal, state, steps)
    com1 = centre_of_mass(env.mj_model, state.pipeline_state.qpos)
    mass = env.mj_model.body_subtreemass[env.trunk_body_id]
    t = steps * env.dt
    expected = 0.5 * 100.0 / mass * t**2  # from rest: x = F t^2 / (2 m)
    assert (com1[0] - com0[0]) / expected == pytest.approx(1.0, abs=0.03)
    assert abs(com1[1] - com0[1]) < 0.02 * expected
    # and the privileged observation shows the force (N x 0.01, world frame)
    shown = np.asarray(state.obs["privileged_state"][privileged_slice("disturbance")])
    np.testing.assert_allclose(shown, [1.0, 0.0, 0.0], atol=1e-6)
    # the base is high above flat ground: its height entry says so, the terrain samples are 0
    privileged = state.obs["privileged_state"]
    assert float(privileged[privileged_slice("base_height")][0]) > 1.5
    np.testing.assert_array_equal(np.asarray(privileged[privileged_slice("height_samples")]), 0.0)


def test_force_above_the_maximum_is_clipped_keeping_its_direction(nominal):
    state = nominal.reset(jax.random.PRNGKey(0))
    state = nominal.step(with_info(state, disturbance=jnp.array([0.0, 300.0, 400.0])), ZERO_ACTION)
    np.testing.assert_allclose(np.asarray(state.info["disturbance"]), [0.0, 60.0, 80.0], rtol=1e-5)
    clipped = disturbance.clip_force_norm(jnp.array([[30.0, 40.0, 0.0], [3.0, 4.0, 0.0]]), 10.0)
    np.testing.assert_allclose(np.asarray(clipped), [[6.0, 8.0, 0.0], [3.0, 4.0, 0.0]], rtol=1e-6)


def test_push_and_noise_separates_the_disturbers_mean_force_from_its_sampling_noise():
    # samples of a Gaussian with mean (0.3, -0.4, 0) (|mean| 0.5) and std (0.1, 0.2, 0.3), in
    # units of a 100 N bound: the push is |mean| x 100 = 50 N, the noise mean(std) x 100 = 20 N
    log_std = jnp.log(jnp.array([0.1, 0.2, 0.3]))
    noise = jax.random.normal(jax.random.PRNGKey(0), (200_000, 3))
    sample = jnp.array([0.3, -0.4, 0.0]) + jnp.exp(log_std) * noise
    push, noise_n = disturbance.push_and_noise(sample, log_std, 100.0)
    assert float(push) == pytest.approx(50.0, abs=0.5)
    assert float(noise_n) == pytest.approx(20.0, rel=1e-6)
    # no mean force: the push is ~0 however large the noise, not its RMS norm (37 N here)
    push, _ = disturbance.push_and_noise(jnp.exp(log_std) * noise, log_std, 100.0)
    assert float(push) < 5.0


def test_rewards_match_hand_computation_on_a_real_step(nominal):
    env = nominal.env
    dt = env.dt
    state = nominal.reset(jax.random.PRNGKey(3))
    state = with_info(state, command=jnp.array([0.6, -0.2, 0.4]))
    a1 = 0.3 * jnp.sin(jnp.arange(12.0))
    a2 = 0.3 * jnp.cos(jnp.arange(12.0))
    s1 = nominal.step(state, a1)
    s2 = nominal.step(s1, a2)
    qpos = np.asarray(s2.pipeline_state.qpos, np.float64)
    qvel = np.asarray(s2.pipeline_state.qvel, np.float64)
    rot = body_rotation(qpos)
    v_body = rot.T @ qvel[:3]
    w_body = qvel[3:6]
    g_body = rot.T @ np.array([0.0, 0.0, -1.0])
    command = np.array([0.6, -0.2, 0.4])
    qd1 = np.asarray(s1.pipeline_state.qvel[6:], np.float64)
    a1, a2 = np.asarray(a1), np.asarray(a2)
    hand = {
        "tracking_lin_vel": np.exp(-np.sum((v_body[:2] - command[:2]) ** 2) / 0.25),
        "tracking_ang_vel": np.exp(-((w_body[2] - command[2]) ** 2) / 0.25),
        "lin_vel_z": v_body[2] ** 2,
        "ang_vel_xy": w_body[0] ** 2 + w_body[1] ** 2,
        "joint_acc": np.sum(((qvel[6:] - qd1) / dt) ** 2),
        "action_rate": np.sum((a2 - a1) ** 2),
        "smoothness": np.sum((a2 - 2 * a1 + 0.0) ** 2),
        "orientation": g_body[0] ** 2 + g_body[1] ** 2,
        "base_height": (qpos[2] - 0.0 - 0.33) ** 2,  # flat floor at z = 0
    }
    for name, raw in hand.items():
        assert float(s2.metrics[name]) == pytest.approx(REWARD_SCALES[name] * dt * raw, rel=2e-3,
                                                        abs=1e-9), name
    total = sum(float(v) for v in s2.metrics.values())
    assert float(s2.reward) == pytest.approx(max(total, 0.0), rel=1e-5, abs=1e-9)
    task = hand["tracking_lin_vel"] + 0.5 * hand["tracking_ang_vel"]
    assert float(s2.info["task_reward"]) == pytest.approx(task, rel=2e-3)
    assert float(s2.info["R_task_max"]) == R_TASK_MAX == 1.5
    assert float(s2.info["cost"]) == pytest.approx(1.5 - task, rel=2e-3, abs=1e-6)


def test_torque_limit_term_counts_saturated_motors_and_the_reward_is_clipped_at_zero(nominal):
    state = nominal.reset(jax.random.PRNGKey(0))
    # targets 5 rad away: Kp x 5 = 200 N m >> 35-44 N m, so all 12 motors saturate
    state = nominal.step(state, jnp.full(12, 10.0))
    assert float(state.metrics["torque_limits"]) == pytest.approx(-5.0 * nominal.env.dt * 12)
    # the terms sum to less than zero; legged_gym's only_positive_rewards makes the reward 0
    assert sum(float(v) for v in state.metrics.values()) < -0.5
    assert float(state.reward) == 0.0


def test_a_non_finite_physics_state_is_a_fall_of_maximum_cost(nominal):
    """One NaN cost would make the rollout's sum C, and so eta, NaN for the rest of the run."""
    state = nominal.reset(jax.random.PRNGKey(0))
    data = state.pipeline_state
    broken = state.replace(pipeline_state=data.replace(qvel=data.qvel.at[0].set(jnp.nan)))
    after = nominal.step(broken, ZERO_ACTION)
    assert (float(after.done), float(after.info["fell"])) == (1.0, 1.0)
    assert float(after.info["task_reward"]) == 0.0
    assert float(after.info["cost"]) == R_TASK_MAX  # the maximum
    assert float(after.reward) == 0.0
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(after.obs))


def test_time_out_is_a_truncation_and_a_fall_is_not(nominal):
    env = nominal.env
    state = nominal.reset(jax.random.PRNGKey(0))
    last = with_info(state, episode_step=jnp.int32(env.episode_steps - 1))
    timed_out = nominal.step(last, ZERO_ACTION)
    assert env.episode_steps == 1000  # 20 s at 50 Hz
    assert (float(timed_out.done), float(timed_out.info["truncation"]),
            float(timed_out.info["fell"])) == (1.0, 1.0, 0.0)
    assert float(nominal.step(state, ZERO_ACTION).done) == 0.0

    # Upside down, resting on its back: trunk touches the ground and roll is pi.
    qpos = state.pipeline_state.qpos.at[2].set(0.05).at[3:7].set(jnp.array([0.0, 1.0, 0.0, 0.0]))
    fallen = nominal.step(with_qpos(state, qpos), ZERO_ACTION)
    assert (float(fallen.done), float(fallen.info["truncation"]),
            float(fallen.info["fell"])) == (1.0, 0.0, 1.0)


def test_commands_are_resampled_every_ten_seconds(nominal):
    env = nominal.env
    assert env.command_resample_steps == 500
    state = nominal.reset(jax.random.PRNGKey(0))
    before = np.asarray(state.info["command"])
    kept = nominal.step(with_info(state, episode_step=jnp.int32(497)), ZERO_ACTION)
    np.testing.assert_array_equal(np.asarray(kept.info["command"]), before)
    resampled = nominal.step(with_info(state, episode_step=jnp.int32(499)), ZERO_ACTION)
    new = np.asarray(resampled.info["command"])
    assert not np.allclose(new, before)
    c = env.config
    assert c.lin_vel_x[0] <= new[0] <= c.lin_vel_x[1] and c.ang_vel_yaw[0] <= new[2] <= c.ang_vel_yaw[1]


def test_fixed_command_mode_for_evaluation():
    env = AliengoEnv(AliengoConfig(fixed_command=(1.0, 0.0, 0.0)))
    for seed in range(3):
        command = legged.sample_command(jax.random.PRNGKey(seed), env.config)
        np.testing.assert_array_equal(np.asarray(command), [1.0, 0.0, 0.0])


def test_fixed_seed_reproduces_a_trajectory_exactly(randomised):
    def trajectory(seed):
        state = randomised.reset(jax.random.PRNGKey(seed))
        rng = jax.random.PRNGKey(100)
        out = []
        for _ in range(15):
            rng, k = jax.random.split(rng)
            state = randomised.step(state, jax.random.uniform(k, (12,), minval=-1, maxval=1))
            out.append(np.asarray(state.obs["state"]))
        return np.stack(out), np.asarray(state.pipeline_state.qpos)

    obs_a, qpos_a = trajectory(7)
    obs_b, qpos_b = trajectory(7)
    obs_c, _ = trajectory(8)
    np.testing.assert_array_equal(obs_a, obs_b)
    np.testing.assert_array_equal(qpos_a, qpos_b)
    assert not np.allclose(obs_a, obs_c)


def test_ten_seconds_of_random_actions_and_100N_forces_stay_finite(randomised):
    env = randomised.env
    batch, steps = 16, 500  # 10 s

    def body(carry, rng):
        state, resets = carry
        k_act, k_force, k_reset = jax.random.split(rng, 3)
        state.info["disturbance"] = disturbance.uniform_force(k_force, 100.0, (batch,))
        action = jax.random.uniform(k_act, (batch, 12), minval=-1.0, maxval=1.0)
        state = jax.vmap(env.step)(state, action)
        fresh = jax.vmap(env.reset)(jax.random.split(k_reset, batch))
        done = state.done.astype(bool)
        # auto-reset, as the training wrapper does; keep the finished step's outputs
        reset_state = jax.tree.map(
            lambda f, s: jnp.where(done.reshape((-1,) + (1,) * (s.ndim - 1)), f, s),
            fresh.replace(reward=state.reward, done=state.done, metrics=state.metrics),
            state)
        finite = jnp.all(jnp.isfinite(state.obs["state"])) & jnp.all(
            jnp.isfinite(state.obs["privileged_state"])) & jnp.all(jnp.isfinite(state.reward))
        return (reset_state, resets + done.sum()), (
            finite, jnp.max(jnp.abs(state.pipeline_state.qvel)), jnp.min(state.info["cost"]))

    @jax.jit
    def rollout(rng):
        state = jax.vmap(env.reset)(jax.random.split(rng, batch))
        (state, resets), (finite, max_qvel, min_cost) = jax.lax.scan(
            body, (state, jnp.int32(0)), jax.random.split(rng, steps))
        return finite, max_qvel, resets, min_cost

    finite, max_qvel, resets, min_cost = rollout(jax.random.PRNGKey(0))
    assert bool(jnp.all(finite))
    assert float(jnp.min(min_cost)) >= 0.0  # the cost is never negative
    assert float(jnp.max(max_qvel)) < 1e3
    assert int(resets) > 0  # the random policy falls, and the reset path is exercised
