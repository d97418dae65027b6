"""What the Aliengo and A1 envs share, as plain functions: the scene with its height-field
floor, joint tables, the PD loop with delay and the external force, commands, proprioceptive
frames with noise and history, the spawn, and the `state.info` entries both keep.

Each env module (envs/aliengo.py, envs/a1_biped.py) keeps what is its own: the model, the
reward table, the privileged layout, falls, and the order a step does things in.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs import disturbance, randomisation, terrain

# Observation scales (legged_gym's) and per-term uniform noise amplitudes (in the term's own
# units, multiplied by its scale, as legged_gym does).
OBS_SCALES = {"lin_vel": 2.0, "ang_vel": 0.25, "joint_pos": 1.0, "joint_vel": 0.05}
COMMAND_SCALE = np.array([2.0, 2.0, 0.25], np.float32)
NOISE = {"ang_vel": 0.2, "gravity": 0.05, "joint_pos": 0.01, "joint_vel": 1.5}
PROPRIO_SIZE = 3 + 3 + 3 + 12 + 12 + 12  # command, ang vel, gravity, q - q0, qdot, last action



def command_mask(obs_size: int) -> np.ndarray:
    """(obs_size,) 1, and 0 at the command entries (the first 3) of every stacked frame."""
    mask = np.ones(obs_size, np.float32)
    for start in range(0, obs_size, PROPRIO_SIZE):
        mask[start:start + 3] = 0.0
    return mask


BOX_CORNER_SIGNS = np.array(
    [[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float32
)  # (8, 3)


# ------------------------------------------------------------------------------ model

# MJX implementations (config.impl): "jax", MJX written in JAX (any device, the default), and
# "warp", MuJoCo Warp's kernels called from JAX (NVIDIA GPUs; it also runs on CPU, slowly).
# Warp needs warp-lang (requirements-warp.txt); mujoco-mjx ships MuJoCo Warp itself.
IMPLS = ("jax", "warp")
# MuJoCo Warp's buffer sizes for both robots: only the four feet collide, with the floor's
# height field; Warp keeps at most 4 contacts per foot-hfield pair (1 on flat ground, up to
# 6.25 per robot measured on rough terrain), each pyramidal condim-3 contact is 4 constraint
# rows, and each of the 12 limited joints adds at most 1 row.
WARP_CONTACTS_PER_ENV = 4 * 4
WARP_NJMAX = 4 * WARP_CONTACTS_PER_ENV + 12


def load_scene(scene_xml: str, heightfield: terrain.HeightField, sim_dt: float) -> mujoco.MjModel:
    """A scene whose floor hfield ("terrain", geom "floor") is sized and filled from
    `heightfield` (metres; MuJoCo rescales hfield data to [0, 1], terrain.hfield_model_data
    undoes that through the hfield's z size and the geom's height)."""
    spec = mujoco.MjSpec.from_file(scene_xml)
    elevation, size_z, z_offset, base_depth = terrain.hfield_model_data(heightfield)
    hfield = spec.hfields[0]
    hfield.nrow, hfield.ncol = heightfield.nrow, heightfield.ncol
    hfield.size = [heightfield.half_size_x, heightfield.half_size_y, size_z, base_depth]
    hfield.userdata = elevation.ravel().tolist()
    floor = next(g for g in spec.geoms if g.name == "floor")
    floor.pos = [0.0, 0.0, z_offset]
    spec.option.timestep = sim_dt
    return spec.compile()


def put_mjx(m: mujoco.MjModel, config):
    """(MJX model, data template) of `m` for config.impl, on this process's own device (MJX's
    default, jax.devices()[0], is process 0's under jax.distributed, which other processes
    cannot read).

    MuJoCo Warp allocates its buffers up front: constraint rows per environment
    (config.njmax) and one contact buffer shared by all the environments of a vmapped call
    (config.naconmax in all; contacts past it are dropped with a warning)."""
    device = jax.local_devices()[0]
    model = mjx.put_model(m, impl=config.impl, device=device)
    if config.impl == "jax":
        return model, mjx.put_data(m, mujoco.MjData(m), device=device, impl="jax")
    from mujoco.mjx.third_party import mujoco_warp  # needs warp-lang

    # Warp prints a line whenever the solver uses all its iterations, which the 4 Newton
    # iterations (8 line-search) of these models do on most steps, by design, as MJX in JAX
    # does silently; the warnings about buffer overflows stay on.
    quiet = mujoco_warp.OverflowType.ITERATIONS | mujoco_warp.OverflowType.LS_ITERATIONS
    opt_warp = model.opt._impl
    opt = model.opt.replace(_impl=opt_warp.replace(warn_overflow=opt_warp.warn_overflow & ~quiet))
    data = mjx.put_data(m, mujoco.MjData(m), device=device, impl="warp",
                        naconmax=config.naconmax, njmax=config.njmax)
    return model.replace(opt=opt), data


def joint_tables(m: mujoco.MjModel, joint_names, soft_limit: float) -> dict:
    """Per-joint ranges (12, 2), torque limits (12,) and the soft position limits (12, 2)
    (soft_limit x the range, centred), checking the joints follow the free joint in qpos."""
    joint_ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in joint_names]
    qpos_index = [m.jnt_qposadr[j] for j in joint_ids]
    assert qpos_index == list(range(7, 7 + len(joint_ids))), "joints must follow the free joint"
    joint_range = np.array([m.jnt_range[j] for j in joint_ids], np.float32)
    middle = joint_range.mean(axis=1)
    half = 0.5 * (joint_range[:, 1] - joint_range[:, 0]) * soft_limit
    return {
        "joint_range": joint_range,
        "torque_limits": np.array(m.actuator_ctrlrange[:, 1], np.float32),
        "soft_joint_pos_limits": jnp.asarray(np.stack([middle - half, middle + half], 1)),
    }


def privileged_slice(layout, name: str) -> slice:
    """Where a part of a privileged layout ((name, size), ...) sits in the observation."""
    start = 0
    for part, size in layout:
        if part == name:
            return slice(start, start + size)
        start += size
    raise KeyError(name)


def validate_common(config) -> None:
    """The checks both env configs need, naming the field."""
    if config.impl not in IMPLS:
        raise ValueError(f"impl: unknown MJX implementation {config.impl!r}; choose one of {IMPLS}")
    for name in ("naconmax", "njmax"):
        if getattr(config, name) < 1:
            raise ValueError(f"{name}: must be >= 1, got {getattr(config, name)}")
    for name in ("lin_vel_x", "lin_vel_y", "ang_vel_yaw"):
        lo, hi = getattr(config, name)
        if lo > hi:
            raise ValueError(f"{name}: command range min {lo} > max {hi}")
    if config.fixed_command is not None and len(config.fixed_command) != 3:
        raise ValueError(f"fixed_command: needs (vx, vy, yaw_rate), got {config.fixed_command}")
    if config.max_force < 0:
        raise ValueError(f"max_force: must be >= 0 N, got {config.max_force}")
    for name in ("command_resample_s", "episode_length_s", "action_scale", "action_clip", "kp",
                 "sim_dt", "joint_pos_soft_limit"):
        if not getattr(config, name) > 0:
            raise ValueError(f"{name}: must be > 0, got {getattr(config, name)}")
    for name in ("obs_noise", "kd", "min_base_height"):
        if getattr(config, name) < 0:
            raise ValueError(f"{name}: must be >= 0, got {getattr(config, name)}")
    for name in ("history_length", "decimation"):
        if getattr(config, name) < 1:
            raise ValueError(f"{name}: must be >= 1, got {getattr(config, name)}")


# ------------------------------------------------------------------------------ geometry


def quat_to_rot(quat: jnp.ndarray) -> jnp.ndarray:
    """(w, x, y, z) unit quaternion -> (3, 3) rotation matrix, body to world."""
    w, x, y, z = quat
    return jnp.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def yaw_quat(yaw: jnp.ndarray) -> jnp.ndarray:
    return jnp.array([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)])


def box_corners(data, geom_ids, half_sizes) -> jnp.ndarray:
    """(len(geom_ids), 8, 3) world corners of box geoms with (n, 3) half sizes."""
    pos = data.geom_xpos[geom_ids]  # (n, 3)
    mat = data.geom_xmat[geom_ids]  # (n, 3, 3)
    offsets = half_sizes[:, None, :] * BOX_CORNER_SIGNS[None]  # (n, 8, 3)
    return pos[:, None, :] + jnp.einsum("gij,gkj->gki", mat, offsets)


def foot_contacts(data, foot_geom_ids, foot_radius, ground_height) -> jnp.ndarray:
    """(4,) 1.0 where a foot touches the ground (within 1 cm), read geometrically."""
    foot_pos = data.geom_xpos[foot_geom_ids]  # (4, 3)
    clearance = foot_pos[:, 2] - ground_height(foot_pos[:, :2]) - foot_radius
    return (clearance < 0.01).astype(jnp.float32)


# ------------------------------------------------------------------------------ commands, obs


def sample_command(rng: jax.Array, config) -> jnp.ndarray:
    """(vx, vy, yaw rate): config.fixed_command, or uniform in the config's ranges."""
    if config.fixed_command is not None:
        return jnp.asarray(config.fixed_command, jnp.float32)
    lo = jnp.array([config.lin_vel_x[0], config.lin_vel_y[0], config.ang_vel_yaw[0]])
    hi = jnp.array([config.lin_vel_x[1], config.lin_vel_y[1], config.ang_vel_yaw[1]])
    return jax.random.uniform(rng, (3,), jnp.float32, lo, hi)


def noise_scales(obs_noise: float) -> jnp.ndarray:
    """(PROPRIO_SIZE,) uniform noise amplitude for each entry of the proprioceptive frame."""
    return jnp.concatenate([
        jnp.zeros(3),  # commands
        jnp.full(3, NOISE["ang_vel"] * OBS_SCALES["ang_vel"]),
        jnp.full(3, NOISE["gravity"]),
        jnp.full(12, NOISE["joint_pos"] * OBS_SCALES["joint_pos"]),
        jnp.full(12, NOISE["joint_vel"] * OBS_SCALES["joint_vel"]),
        jnp.zeros(12),  # last action
    ]) * obs_noise


def proprio_frame(kin: dict, command, last_action, default_joint_pos) -> jnp.ndarray:
    """(PROPRIO_SIZE,) one noise-free frame of what the robot itself can measure."""
    return jnp.concatenate([
        command * COMMAND_SCALE,
        kin["ang_vel"] * OBS_SCALES["ang_vel"],
        kin["gravity"],
        (kin["q"] - default_joint_pos) * OBS_SCALES["joint_pos"],
        kin["qd"] * OBS_SCALES["joint_vel"],
        last_action,
    ])


def push_history(history, proprio, scales, rng) -> jnp.ndarray:
    """The (history_length, PROPRIO_SIZE) actor history with a noisy copy of `proprio` as
    its newest (last) frame."""
    noise = jax.random.uniform(rng, proprio.shape, minval=-1.0, maxval=1.0)
    return jnp.concatenate([history[1:], (proprio + noise * scales)[None]], axis=0)


def physics_obs(params: dict, max_delay: int) -> jnp.ndarray:
    """(5,) friction, restitution, Kp factor, Kd factor, delay / max delay."""
    return jnp.stack([params["friction"], params["restitution"], params["kp_factor"],
                      params["kd_factor"], params["delay_substeps"] / max(1, max_delay)])


# ------------------------------------------------------------------------------ reset, physics


def initial_pose(k_params: jax.Array, k_joints: jax.Array, config, default_joint_pos,
                 joint_range):
    """(Table 3 parameters, initial joint positions) of a new episode: sampled with
    config.randomise, nominal without."""
    if config.randomise:
        params = randomisation.sample_params(k_params, config.randomisation, 12)
        joint_factor = jax.random.uniform(
            k_joints, (12,), jnp.float32, *config.randomisation.initial_joint_factor)
    else:
        params = randomisation.nominal_params(12)
        joint_factor = jnp.ones(12)
    q0 = jnp.clip(default_joint_pos * joint_factor, joint_range[:, 0], joint_range[:, 1])
    return params, q0


def spawn(model, data_template, xy, yaw, q0, foot_geom_ids, foot_radius, ground_height):
    """Data with the robot at xy facing yaw, its lowest foot 5 mm above the ground under it,
    at rest, with its kinematics computed. Not a full mjx.forward: the envs read only qpos,
    qvel and the geoms' poses of a state, and mjx.step recomputes everything else from qpos
    and qvel (forward does not touch the solver's warm start). Rollouts from either are bitwise
    equal (20 steps of 16 randomised robots, 2026-12-17), and the vmapped reset compiles in
    half the time, without the contact solver (it is in every program that resets)."""
    qpos = jnp.concatenate([jnp.zeros(3), yaw_quat(yaw), q0]).at[:2].set(xy)
    data = data_template.replace(qpos=qpos, qvel=jnp.zeros_like(data_template.qvel))
    data = mjx.kinematics(model, data)
    foot_pos = data.geom_xpos[foot_geom_ids]
    lift = jnp.max(ground_height(foot_pos[:, :2]) - foot_pos[:, 2]) + foot_radius
    return mjx.kinematics(model, data.replace(qpos=qpos.at[2].set(lift + 0.005)))


def pd_physics(model, data, config, params, action, last_action, force, default_joint_pos,
               torque_limits, trunk_body_id):
    """One control step of physics: q_target = q_default + action_scale * action (the previous
    target for the first delay_substeps substeps, the randomised delay), tau = motor_strength *
    (Kp (q_target - q) - Kd qdot) clipped to the motor limits, every substep, with `force`
    (3,) N, world frame, norm clipped to max_force, at the trunk's centre of mass.
    Returns (data, the force as applied, the last substep's torque (12,) N m)."""
    force = disturbance.clip_force_norm(force, config.max_force)
    data = data.replace(
        xfrc_applied=disturbance.apply_body_force(data.xfrc_applied, trunk_body_id, force))
    previous_target = default_joint_pos + config.action_scale * last_action
    target = default_joint_pos + config.action_scale * action
    kp = config.kp * params["kp_factor"]
    kd = config.kd * params["kd_factor"]

    def substep(data, k):
        q_target = jnp.where(k < params["delay_substeps"], previous_target, target)
        tau = kp * (q_target - data.qpos[7:]) - kd * data.qvel[6:]
        tau = jnp.clip(params["motor_strength"] * tau, -torque_limits, torque_limits)
        return mjx.step(model, data.replace(ctrl=tau)), tau

    data, torques = jax.lax.scan(substep, data, jnp.arange(config.decimation))
    return data, force, torques[-1]  # legged_gym's rewards use the last substep's torque


# ------------------------------------------------------------------------------ info


def initial_info(rng, command, params, history, R_task_max) -> dict:
    """The `state.info` entries both envs keep, at the start of an episode."""
    zeros12 = jnp.zeros(12)
    return {
        "rng": rng,
        "command": command,
        "disturbance": jnp.zeros(3),
        "randomisation": params,
        "episode_step": jnp.int32(0),
        "last_action": zeros12,
        "last_last_action": zeros12,
        "last_joint_vel": zeros12,
        "obs_history": history,
        "task_reward": jnp.float32(0.0),
        "R_task_max": jnp.float32(R_task_max),
        "cost": jnp.float32(0.0),
        "truncation": jnp.float32(0.0),
        "fell": jnp.float32(0.0),
    }


def spread_episode_starts(state, rng: jax.Array, episode_steps: int):
    """Batched states with each env's episode clock at a random step in [0, episode_steps), as
    legged_gym does once at the start of training (init_at_random_ep_len). Started in step,
    every env would time out and resample its command in the same control step, and each
    rollout that holds that step would see a batch of time-outs, the next none."""
    clock = state.info["episode_step"]  # (num_envs,)
    start = jax.random.randint(rng, clock.shape, 0, episode_steps).astype(clock.dtype)
    return state.replace(info={**state.info, "episode_step": start})


def step_info(info: dict, *, rng, command, force, action, joint_vel, history, task_reward,
              cost, truncation, fell) -> dict:
    """Those entries after a step (a new dict; the env adds its own)."""
    return {
        **info,
        "rng": rng,
        "command": command,
        "disturbance": force,
        "episode_step": info["episode_step"] + 1,
        "last_action": action,
        "last_last_action": info["last_action"],
        "last_joint_vel": joint_vel,
        "obs_history": history,
        "task_reward": task_reward,
        "cost": cost,
        "truncation": truncation.astype(jnp.float32),
        "fell": fell.astype(jnp.float32),
    }
