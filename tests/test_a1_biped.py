"""The A1 biped env (envs/a1_biped.py): the model against docs/robots.md, "A1", standing on four
legs, Table 1's terms by hand, r_ori, the hind-legs pose, the force interface, cost, falls and
configuration errors.

One nominal env is jitted once for the module (each MJX compile costs 10-20 s here); tests
that need another situation edit the state by hand instead of building another env.
"""

import types

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from envs import A1BipedConfig, A1BipedEnv, a1_biped, disturbance, legged, rewards
from envs.a1_biped import (
    DEFAULT_JOINT_POS,
    E_P_LINKS,
    JOINT_NAMES,
    LEGS,
    P_LINKS,
    R_TASK_MAX,
    REWARD_SCALES,
    SCENE_XML,
    V_STAR,
    privileged_slice,
)
from tests.conftest import JittedEnv
from tests.helpers import body_rotation, centre_of_mass, with_info, with_qpos

ZERO_ACTION = jnp.zeros(12)
# Hind-legs pose: rear thigh 1.873 and calf -1.0 put the rear feet straight below the rear hips
# when the trunk is pitched so that its x-axis is along v*; front legs in the nominal pose.
HIND_LEGS_JOINTS = np.array([0.0, 0.8, -1.5] * 2 + [0.0, 1.873, -1.0] * 2)


@pytest.fixture(scope="module")
def nominal():
    """The A1 without randomisation or observation noise, reset and step jitted once."""
    return JittedEnv(A1BipedEnv(A1BipedConfig(randomise=False, obs_noise=0.0)))


def run(jitted, state, steps, action=ZERO_ACTION):
    for _ in range(steps):
        state = jitted.step(state, action)
    return state


def pitch_quat(pitch: float) -> np.ndarray:
    """(w, x, y, z) rotation about the body y-axis; negative pitch lifts the nose."""
    return np.array([np.cos(pitch / 2), 0.0, np.sin(pitch / 2), 0.0])


def hind_legs_qpos(env) -> np.ndarray:
    """Trunk pitched nose-up so that its x-axis is exactly along v*, rear feet 1 mm above
    the ground, front feet in the air."""
    pitch = -np.arctan2(V_STAR[2], V_STAR[0])  # body x = (cos p, 0, -sin p) = v*
    qpos = np.concatenate([[0.0, 0.0, 1.0], pitch_quat(pitch), HIND_LEGS_JOINTS])
    data = mujoco.MjData(env.mj_model)
    data.qpos[:] = qpos
    mujoco.mj_kinematics(env.mj_model, data)
    rear_feet_z = data.geom_xpos[env.foot_geom_ids[2:], 2]
    qpos[2] -= rear_feet_z.min() - env.foot_radius - 0.001
    return qpos


def native_geoms(env, qpos) -> types.SimpleNamespace:
    """geom_xpos / geom_xmat of a configuration from native MuJoCo, in MJX's shapes."""
    data = mujoco.MjData(env.mj_model)
    data.qpos[:] = qpos
    mujoco.mj_kinematics(env.mj_model, data)
    return types.SimpleNamespace(geom_xpos=jnp.asarray(data.geom_xpos),
                                 geom_xmat=jnp.asarray(data.geom_xmat.reshape(-1, 3, 3)))


# ---------------------------------------------------------------------------- model facts


@pytest.fixture(scope="module")
def model():
    return mujoco.MjModel.from_xml_path(SCENE_XML)


def test_mass_matches_the_sheet(model):
    # trunk 4.713 + 4 legs x (hip 0.696 + thigh 1.013 + calf with foot 0.226); a1.md: ~12.5 kg
    mass = model.body_subtreemass[model.body("trunk").id]
    assert mass == pytest.approx(12.453, abs=1e-6)
    assert mass == pytest.approx(12.5, rel=0.03)


def test_link_offsets_joint_ranges_and_motors(model):
    for leg in LEGS:
        front = 1 if leg[0] == "F" else -1
        left = 1 if leg[1] == "L" else -1
        np.testing.assert_allclose(model.body(f"{leg}_hip").pos, [0.183 * front, 0.047 * left, 0])
        np.testing.assert_allclose(model.body(f"{leg}_thigh").pos, [0, 0.08505 * left, 0])
        np.testing.assert_allclose(model.body(f"{leg}_calf").pos, [0, 0, -0.2])
        np.testing.assert_allclose(model.geom(f"{leg}_foot").pos, [0, 0, -0.2])
        assert model.geom(f"{leg}_foot").size[0] == pytest.approx(0.02)
    ranges = {"hip": (-0.8029, 0.8029), "thigh": (-1.0472, 4.1888), "calf": (-2.6965, -0.9163)}
    assert model.nu == 12
    for i, name in enumerate(JOINT_NAMES):
        joint = model.joint(name)
        np.testing.assert_allclose(joint.range, ranges[name.split("_")[1]])
        assert model.actuator_trnid[i, 0] == joint.id
        np.testing.assert_allclose(model.actuator_ctrlrange[i], [-33.5, 33.5])
    np.testing.assert_allclose(model.key("home").qpos[7:], DEFAULT_JOINT_POS)


def test_only_feet_collide_with_the_hfield_floor(model):
    assert model.geom("floor").type[0] == mujoco.mjtGeom.mjGEOM_HFIELD
    colliding = {model.geom(i).name for i in range(model.ngeom)
                 if model.geom_contype[i] or model.geom_conaffinity[i]}
    assert colliding == {"floor"} | {f"{leg}_foot" for leg in LEGS}
    # the penalised links are all there, as the geometric contact check reads them
    assert model.geom(P_LINKS[0]).type[0] == mujoco.mjtGeom.mjGEOM_BOX  # the trunk
    for name in P_LINKS[1:]:
        assert model.geom(name).type[0] == mujoco.mjtGeom.mjGEOM_CAPSULE
    assert set(E_P_LINKS) <= set(P_LINKS)


# ---------------------------------------------------------------------------- configuration


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"terrain": "stairs_up"}, "terrain"),
        ({"max_force": -1.0}, "max_force"),
        ({"lin_vel_x": (0.5, -0.5)}, "lin_vel_x"),
        ({"ang_vel_yaw": (1.0, 0.0)}, "ang_vel_yaw"),
        ({"fixed_command": (0.1, 0.0)}, "fixed_command"),
        ({"episode_length_s": 0.0}, "episode_length_s"),
        ({"kp": 0.0}, "kp"),
        ({"obs_noise": -0.1}, "obs_noise"),
        ({"history_length": 0}, "history_length"),
        ({"decimation": 0}, "decimation"),
        ({"stand_min_cos": 1.5}, "stand_min_cos"),
        ({"min_standing_height": 0.45}, "min_standing_height"),
    ],
)
def test_bad_values_raise_a_clear_error(kwargs, field):
    with pytest.raises(ValueError, match=field):
        A1BipedConfig(**kwargs)


def test_defaults():
    config = A1BipedConfig()
    assert config.dt == pytest.approx(0.02)
    assert config.max_force == 50.0  # the biped's disturbers sample in [0, 50] N
    assert (config.kp, config.kd) == (20.0, 0.5)  # Table 3's nominal gains
    assert config.episode_length_s == 20.0
    env = A1BipedEnv(A1BipedConfig(fixed_command=(0.2, 0.0, 0.0)))
    assert env.R_task_max == R_TASK_MAX == 1.5
    for seed in range(2):
        np.testing.assert_allclose(
            np.asarray(legged.sample_command(jax.random.PRNGKey(seed), env.config)), [0.2, 0.0, 0.0], rtol=1e-6)


# ---------------------------------------------------------------------------- pure terms


def test_r_ori_at_known_orientations():
    def r_ori(v_f):
        return float(rewards.orientation_alignment(jnp.asarray(v_f), jnp.asarray(V_STAR)))

    assert r_ori(V_STAR) == pytest.approx(1.0, abs=1e-6)  # body x along v*
    assert r_ori(3.0 * V_STAR) == pytest.approx(1.0, abs=1e-6)  # only the direction counts
    assert r_ori(-V_STAR) == pytest.approx(0.0, abs=1e-6)
    assert r_ori([V_STAR[2], 0.0, -V_STAR[0]]) == pytest.approx(0.25)  # perpendicular
    # on four legs, body x = world x: cos_sim = 0.2 / sqrt(1.04)
    assert r_ori([1.0, 0.0, 0.0]) == pytest.approx((0.5 * 0.2 / np.sqrt(1.04) + 0.5) ** 2)


def test_new_table_1_terms():
    assert float(rewards.joint_vel(np.array([1.0, -2.0, 3.0]))) == pytest.approx(14.0)
    assert float(rewards.root_height(0.3, 0.55)) == pytest.approx(0.3)
    assert float(rewards.root_height(0.7, 0.55)) == pytest.approx(0.55)
    assert float(rewards.contact_fraction(np.array([1.0, 0.0, 1.0, 0.0]))) == pytest.approx(0.5)
    # front feet contact: 1 only when neither front foot touches
    assert float(rewards.no_contact(np.array([0.0, 0.0]))) == 1.0
    assert float(rewards.no_contact(np.array([1.0, 0.0]))) == 0.0


def test_link_contacts_read_the_shapes_geometrically(nominal):
    env = nominal.env
    # Kneeling on the front legs: front thighs vertical, calves folded forward, horizontal, so
    # the front knees sit 5 mm above the ground (thigh radius 0.015, calf radius 0.01: both
    # touch); rear thighs stretched back horizontally at hip height, calves down to 5 cm.
    joints = np.array([0.0, 0.0, -np.pi / 2] * 2 + [0.0, np.pi / 2, -1.0] * 2)
    qpos = np.concatenate([[0.0, 0.0, 0.2 + 0.005], [1.0, 0, 0, 0], joints])
    contacts = np.asarray(env._link_contacts(native_geoms(env, qpos)))
    touching = {name for name, c in zip(P_LINKS, contacts) if c}
    assert touching == {"FR_thigh", "FL_thigh", "FR_calf", "FL_calf"} == set(E_P_LINKS)
    assert float(rewards.contact_fraction(contacts)) == pytest.approx(4 / 9)
    # Upside down at 5 cm: only the trunk (legs point up).
    qpos = np.concatenate([[0.0, 0.0, 0.05], [0.0, 1.0, 0, 0], DEFAULT_JOINT_POS])
    contacts = np.asarray(env._link_contacts(native_geoms(env, qpos)))
    assert {name for name, c in zip(P_LINKS, contacts) if c} == {"trunk"}
    # Nominal four-legged stance: no link touches.
    qpos = np.concatenate([[0.0, 0.0, 0.30], [1.0, 0, 0, 0], DEFAULT_JOINT_POS])
    assert not np.any(np.asarray(env._link_contacts(native_geoms(env, qpos))))


# ---------------------------------------------------------------------------- the env


def test_observation_sizes_match_the_layout(nominal):
    state = nominal.reset(jax.random.PRNGKey(0))
    sizes = nominal.env.observation_size
    assert state.obs["state"].shape == sizes["state"] == (6 * 45,)
    assert state.obs["privileged_state"].shape == sizes["privileged_state"]
    assert set(state.info) >= {"rng", "command", "disturbance", "randomisation", "episode_step",
                               "last_action", "last_last_action", "last_joint_vel",
                               "obs_history", "task_reward", "R_task_max", "cost", "truncation",
                               "fell", "stood_up", "down"}
    assert set(state.metrics) == set(REWARD_SCALES)


def test_stands_on_four_legs_at_zero_action_for_two_seconds(nominal):
    state = nominal.reset(jax.random.PRNGKey(0))
    heights = []
    for _ in range(100):  # 2 s at 50 Hz
        state = nominal.step(state, ZERO_ACTION)
        assert float(state.done) == 0.0 and float(state.info["fell"]) == 0.0
        heights.append(float(state.pipeline_state.qpos[2]))
    assert np.ptp(heights[50:]) < 0.005  # settled for the last second
    assert heights[-1] == pytest.approx(0.27, abs=0.02)  # measured; Menagerie's home is 0.27 m
    gravity = np.asarray(state.obs["privileged_state"][privileged_slice("proprio")][6:9])
    np.testing.assert_allclose(gravity, [0, 0, -1], atol=0.03)  # level, on four legs
    np.testing.assert_array_equal(
        np.asarray(state.obs["privileged_state"][privileged_slice("foot_contacts")]), [1, 1, 1, 1])
    assert float(state.metrics["front_feet_contact"]) == 0.0  # front feet are on the ground
    assert float(state.info["stood_up"]) == 0.0


def hand_terms(env, before, after, action, last_action):
    """Table 1's raw terms from the states around one step, computed here from MuJoCo's
    quantities without the env's helpers."""
    qpos = np.asarray(after.pipeline_state.qpos, np.float64)
    qvel = np.asarray(after.pipeline_state.qvel, np.float64)
    command = np.asarray(before.info["command"], np.float64)
    rot = body_rotation(qpos)
    forward = rot[:, 0] - rot[:, 2]  # heading: horizontal part of (x - z), see heading_yaw
    yaw = np.arctan2(forward[1], forward[0])
    c, s = np.cos(yaw), np.sin(yaw)
    v_heading = np.array([c * qvel[0] + s * qvel[1], -s * qvel[0] + c * qvel[1]])
    yaw_rate = (rot @ qvel[3:6])[2]
    v_f = rot[:, 0]
    v_star = np.array([c * V_STAR[0], s * V_STAR[0], V_STAR[2]])  # heading frame -> world (vy* = 0)
    r_ori = (0.5 * np.dot(v_f, v_star) / np.linalg.norm(v_star) + 0.5) ** 2
    qd_before = np.asarray(before.pipeline_state.qvel[6:], np.float64)
    lo, hi = env.joint_range[:, 0], env.joint_range[:, 1]
    mid, half = (lo + hi) / 2, (hi - lo) / 2 * 0.9
    front_feet_z = np.asarray(after.pipeline_state.geom_xpos[env.foot_geom_ids[:2], 2])
    return {
        "tracking_lin_vel": np.exp(-np.sum((v_heading - command[:2]) ** 2) / 0.25) * r_ori,
        "tracking_ang_vel": np.exp(-((yaw_rate - command[2]) ** 2) / 0.25) * r_ori,
        "joint_vel": np.sum(qvel[6:] ** 2),
        "joint_acc": np.sum(((qvel[6:] - qd_before) / env.dt) ** 2),
        "action_rate": np.sum((np.asarray(action) - np.asarray(last_action)) ** 2),
        "joint_pos_limits": np.sum(np.abs(qpos[7:] - mid) >= half),
        "joint_vel_limits": np.sum(np.abs(qvel[6:]) >= 21.0),
        "front_feet_contact": float(np.all(front_feet_z - 0.02 >= 0.01)),  # flat floor at 0
        "orientation": r_ori,
        "root_height": min(qpos[2], 0.55),
    }


def check_metrics(env, state, hand):
    for name, raw in hand.items():
        assert float(state.metrics[name]) == pytest.approx(
            REWARD_SCALES[name] * env.dt * raw, rel=2e-3, abs=1e-8), name
    total = sum(float(v) for v in state.metrics.values())
    assert float(state.reward) == pytest.approx(max(total, 0.0), rel=1e-5, abs=1e-8)
    task = hand["tracking_lin_vel"] + 0.5 * hand["tracking_ang_vel"]
    assert float(state.info["task_reward"]) == pytest.approx(task, rel=2e-3)
    assert float(state.info["R_task_max"]) == 1.5
    assert float(state.info["cost"]) == pytest.approx(1.5 - task, rel=2e-3, abs=1e-6)
    assert float(state.info["cost"]) >= 0.0


def test_rewards_match_hand_computation_on_four_legs(nominal):
    env = nominal.env
    state = with_info(nominal.reset(jax.random.PRNGKey(3)), command=jnp.array([0.2, -0.1, 0.3]))
    a1 = 0.3 * jnp.sin(jnp.arange(12.0))
    a2 = 0.3 * jnp.cos(jnp.arange(12.0))
    s1 = nominal.step(state, a1)
    s2 = nominal.step(s1, a2)
    hand = hand_terms(env, s1, s2, a2, a1)
    assert hand["front_feet_contact"] == 0.0 and hand["orientation"] < 0.4
    check_metrics(env, s2, hand)
    assert float(s2.metrics["collision"]) == 0.0 == float(s2.metrics["extra_collision"])
    # torque saturation: targets far away saturate all 12 motors (Kp 20 x 5 rad >> 33.5 N m)
    s3 = nominal.step(s2, jnp.full(12, 10.0))
    assert float(s3.metrics["torque_limits"]) == pytest.approx(-10.0 * env.dt * 12)


def test_hind_legs_pose_gets_front_feet_reward_and_high_r_ori(nominal):
    env = nominal.env
    state = nominal.reset(jax.random.PRNGKey(0))
    # moving a little, so that the heading-frame velocities are exercised too
    qvel = jnp.zeros(18).at[:3].set(jnp.array([0.1, 0.05, 0.0])).at[5].set(0.2)
    state = with_info(with_qpos(state, hind_legs_qpos(env), qvel),
                      command=jnp.array([0.1, 0.0, 0.0]))
    stood = nominal.step(state, ZERO_ACTION)
    hand = hand_terms(env, state, stood, ZERO_ACTION, ZERO_ACTION)
    assert hand["front_feet_contact"] == 1.0
    # Table 1's "front feet contact", 1[no front foot on the ground], scale +1.0
    assert float(stood.metrics["front_feet_contact"]) == pytest.approx(1.0 * env.dt)
    assert float(stood.metrics["orientation"]) / env.dt > 0.99  # body x still along v*
    assert float(stood.metrics["root_height"]) / env.dt == pytest.approx(0.55, abs=0.01)
    check_metrics(env, stood, hand)
    assert (float(stood.info["stood_up"]), float(stood.info["fell"]), float(stood.done)) == (
        1.0, 0.0, 0.0)
    assert float(stood.obs["privileged_state"][privileged_slice("stood_up")][0]) == 1.0
    np.testing.assert_array_equal(
        np.asarray(stood.obs["privileged_state"][privileged_slice("foot_contacts")]), [0, 0, 1, 1])


@pytest.mark.parametrize("yaw", [0.0, np.pi / 2, np.pi, -2.5])
def test_v_star_is_reachable_at_every_heading(nominal, yaw):
    """v* is a heading-frame lean: the hind-legs pose turned to any heading keeps r_ori 1 and
    counts as standing. With a world-frame v* (the reading not taken), the same pose facing
    away from world +x scores less, and facing world -x 0.92."""
    env = nominal.env
    qpos = hind_legs_qpos(env)
    turn = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
    mujoco.mju_mulQuat(qpos[3:7], turn, qpos[3:7].copy())  # yaw about world z, after the pitch
    kin = env._kinematics(types.SimpleNamespace(qpos=jnp.asarray(qpos), qvel=jnp.zeros(18)))
    np.testing.assert_allclose(float(a1_biped.heading_yaw(kin["rot"])),
                               np.arctan2(np.sin(yaw), np.cos(yaw)), atol=1e-5)
    assert float(rewards.orientation_alignment(kin["v_f"], kin["v_star"])) == pytest.approx(
        1.0, abs=1e-5)
    assert float(env._cos_to_v_star(kin)) == pytest.approx(1.0, abs=1e-5)
    world_frame = float(rewards.orientation_alignment(kin["v_f"], jnp.asarray(V_STAR)))
    expected = (0.5 * (0.04 * np.cos(yaw) + 1.0) / 1.04 + 0.5) ** 2  # v*(yaw) . v*(0)
    assert world_frame == pytest.approx(expected, abs=1e-5)


def test_force_accelerates_an_airborne_robot_at_f_over_m(nominal):
    env = nominal.env
    state = nominal.reset(jax.random.PRNGKey(0))
    qpos = state.pipeline_state.qpos.at[2].set(2.0)  # feet far off the ground
    state = with_info(with_qpos(state, qpos), disturbance=jnp.array([0.0, 50.0, 0.0]))
    com0 = centre_of_mass(env.mj_model, qpos)
    steps = 10
    state = run(nominal, state, steps)
    com1 = centre_of_mass(env.mj_model, state.pipeline_state.qpos)
    mass = env.mj_model.body_subtreemass[env.trunk_body_id]
    expected = 0.5 * 50.0 / mass * (steps * env.dt) ** 2  # from rest: y = F t^2 / (2 m)
    assert (com1[1] - com0[1]) / expected == pytest.approx(1.0, abs=0.03)
    assert abs(com1[0] - com0[0]) < 0.02 * expected
    shown = np.asarray(state.obs["privileged_state"][privileged_slice("disturbance")])
    np.testing.assert_allclose(shown, [0.0, 1.0, 0.0], atol=1e-6)  # N x 0.02, world frame


def test_force_above_50_newtons_is_clipped_keeping_its_direction(nominal):
    state = nominal.reset(jax.random.PRNGKey(0))
    state = nominal.step(with_info(state, disturbance=jnp.array([0.0, 60.0, 80.0])), ZERO_ACTION)
    np.testing.assert_allclose(np.asarray(state.info["disturbance"]), [0.0, 30.0, 40.0], rtol=1e-5)


def test_falls_are_flagged_once_and_end_the_episode(nominal):
    env = nominal.env
    state = nominal.reset(jax.random.PRNGKey(0))
    # Upside down with the trunk on the ground: a fall at any time, even before standing up.
    qpos = np.concatenate([[0.0, 0.0, 0.05], [0.0, 1.0, 0.0, 0.0], DEFAULT_JOINT_POS])
    fallen = nominal.step(with_qpos(state, qpos), ZERO_ACTION)
    assert (float(fallen.done), float(fallen.info["fell"]), float(fallen.info["truncation"]),
            float(fallen.info["down"])) == (1.0, 1.0, 0.0, 1.0)
    assert float(fallen.metrics["collision"]) == pytest.approx(-1.0 * env.dt / 9)  # trunk only
    # Still on the ground a step later (no reset): the same fall is not counted again.
    again = nominal.step(fallen, ZERO_ACTION)
    assert (float(again.info["fell"]), float(again.info["down"])) == (0.0, 1.0)

    # On four legs: fine before standing up ...
    assert float(nominal.step(state, ZERO_ACTION).info["fell"]) == 0.0
    # ... but after standing up, front feet on the ground means it came down: a fall.
    came_down = nominal.step(with_info(state, stood_up=jnp.float32(1.0)), ZERO_ACTION)
    assert (float(came_down.done), float(came_down.info["fell"]),
            float(came_down.info["stood_up"])) == (1.0, 1.0, 0.0)

    # Standing up again clears `down`, so the next fall counts.
    up = with_info(with_qpos(state, hind_legs_qpos(env)), down=jnp.float32(1.0))
    up = nominal.step(up, ZERO_ACTION)
    assert (float(up.info["down"]), float(up.info["stood_up"]), float(up.done)) == (0.0, 1.0, 0.0)


def test_time_out_is_a_truncation(nominal):
    env = nominal.env
    assert env.episode_steps == 1000  # 20 s at 50 Hz
    state = nominal.reset(jax.random.PRNGKey(0))
    timed_out = nominal.step(with_info(state, episode_step=jnp.int32(999)), ZERO_ACTION)
    assert (float(timed_out.done), float(timed_out.info["truncation"]),
            float(timed_out.info["fell"])) == (1.0, 1.0, 0.0)


def test_saturated_motors_give_a_negative_sum_and_the_reward_is_clipped_at_zero(nominal):
    state = nominal.reset(jax.random.PRNGKey(0))
    state = nominal.step(state, jnp.full(12, 10.0))  # targets 5 rad away: every motor saturates
    assert float(state.metrics["torque_limits"]) == pytest.approx(-10.0 * nominal.env.dt * 12)
    assert sum(float(v) for v in state.metrics.values()) < -1.0
    assert float(state.reward) == 0.0  # legged_gym's only_positive_rewards


def test_a_non_finite_physics_state_is_a_fall_of_maximum_cost(nominal):
    state = nominal.reset(jax.random.PRNGKey(0))
    data = state.pipeline_state
    broken = state.replace(pipeline_state=data.replace(qvel=data.qvel.at[0].set(jnp.nan)))
    after = nominal.step(broken, ZERO_ACTION)
    assert (float(after.done), float(after.info["task_reward"])) == (1.0, 0.0)
    assert float(after.info["cost"]) == R_TASK_MAX
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(after.obs))


def test_randomised_batched_rollout_with_50N_forces_stays_finite():
    """The default config (Table 3 randomisation, noise), vmapped: 2 s of random actions and
    random forces, with auto-reset; costs stay in [0, R_task_max]."""
    env = A1BipedEnv(A1BipedConfig())
    batch, steps = 8, 100

    def body(carry, rng):
        state = carry
        k_act, k_force, k_reset = jax.random.split(rng, 3)
        state.info["disturbance"] = disturbance.uniform_force(k_force, 50.0, (batch,))
        action = jax.random.uniform(k_act, (batch, 12), minval=-1.0, maxval=1.0)
        state = jax.vmap(env.step)(state, action)
        fresh = jax.vmap(env.reset)(jax.random.split(k_reset, batch))
        done = state.done.astype(bool)
        reset_state = jax.tree.map(
            lambda f, s: jnp.where(done.reshape((-1,) + (1,) * (s.ndim - 1)), f, s),
            fresh.replace(reward=state.reward, done=state.done, metrics=state.metrics), state)
        finite = (jnp.all(jnp.isfinite(state.obs["state"]))
                  & jnp.all(jnp.isfinite(state.obs["privileged_state"]))
                  & jnp.all(jnp.isfinite(state.reward)))
        return reset_state, (finite, jnp.max(jnp.abs(state.pipeline_state.qvel)),
                             state.info["cost"])

    @jax.jit
    def rollout(rng):
        state = jax.vmap(env.reset)(jax.random.split(rng, batch))
        return jax.lax.scan(body, state, jax.random.split(rng, steps))[1]

    finite, max_qvel, cost = rollout(jax.random.PRNGKey(0))
    assert bool(jnp.all(finite))
    assert float(jnp.max(max_qvel)) < 1e3
    assert 0.0 <= float(jnp.min(cost)) and float(jnp.max(cost)) <= 1.5
