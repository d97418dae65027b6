"""Unitree Aliengo velocity-command locomotion in MJX, as the paper's Tables 2 and 3 describe.

Brax `Env` interface: `reset(rng) -> State`, `step(state, action) -> State`, both jittable and
vmappable; batching and auto-reset are the training script's job. Construction takes one
`AliengoConfig`; every bad value is reported there, naming the field.

What a step does (50 Hz policy, 4 physics substeps of 5 ms):
  1. q_target = q_default + action_scale * action; for the first `delay_substeps` substeps of
     the step the previous target is still in force (randomised system delay).
  2. Each substep: tau = motor_strength * (Kp (q_target - q) - Kd qdot), clipped to the motor
     limits, with `info["disturbance"]` (N, world frame, norm clipped to max_force) applied at
     the trunk's centre of mass.
  3. Rewards (Table 2), cost C = R_task_max - R_task, termination, command resampling,
     observations.

`state.info` keys other code relies on:
  disturbance (3,)   the external force for the coming step, N, world frame (see envs/disturbance.py)
  command (3,)       vx, vy (m/s, base frame), yaw rate (rad/s)
  task_reward        sum of the starred (task) terms with their scales, before dt scaling
  R_task_max         the upper bound of task_reward (1.5)
  cost               R_task_max - task_reward, in [0, R_task_max]
  truncation         1.0 when the episode ended by time-out (bootstrap from the last state)
  fell               1.0 when it ended by a fall: an absorbing state, no reward and maximum
                     cost from then on (the learner's bootstrap; a non-finite state is a fall)
  terrain_level, terrain_column   the tile the episode started on (envs/terrain.py)
`state.metrics` holds every reward term's contribution (scale * dt * raw term) by name; the
reward is their sum, clipped at zero with `only_positive_rewards` (the default).
"""

from __future__ import annotations

import dataclasses
import os
from typing import Optional

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import Env, State
from mujoco import mjx

from envs import legged, randomisation, rewards, terrain
from envs.legged import OBS_SCALES, PROPRIO_SIZE, quat_to_rot
from envs.terrain import TerrainMapConfig

ASSETS = os.path.join(os.path.dirname(__file__), "assets")
SCENE_XML = os.path.join(ASSETS, "scene_aliengo.xml")

LEGS = ("FR", "FL", "RR", "RL")
JOINT_NAMES = tuple(f"{leg}_{part}_joint" for leg in LEGS for part in ("hip", "thigh", "calf"))
# Nominal standing pose (rad), per leg hip, thigh, calf: thigh 0.8 front / 1.0 rear.
DEFAULT_JOINT_POS = np.array([0.0, 0.8, -1.5] * 2 + [0.0, 1.0, -1.5] * 2, np.float32)
# rad/s, from docs/robots.md, "Aliengo" (the model file holds ranges and torque limits).
JOINT_VEL_LIMITS = np.array([20.0, 20.0, 15.89] * 4, np.float32)

# PD gains. The paper's Table 3 nominal (Kp 20, Kd 0.5) are A1 gains: on this 22.6 kg model,
# zero action, nominal pose, the trunk collapses to the ground within 2 s with Kp 20 / Kd 0.5,
# sags to 0.29 m with Kp 30 / Kd 1, and stands at 0.331 m with Kp 40 / Kd 2 (measured with
# MJX, feet-only contacts). The lab's Aliengo code uses 40 / 2, so those are the nominal gains
# here; Table 3's x[0.8, 1.2] multipliers apply to them.
KP_NOMINAL = 40.0
KD_NOMINAL = 2.0

# Table 2. Starred terms (the task reward R_task) and auxiliary ones; scale before dt.
TASK_REWARD_SCALES = {"tracking_lin_vel": 1.0, "tracking_ang_vel": 0.5}
AUX_REWARD_SCALES = {
    "lin_vel_z": -2.0,
    "ang_vel_xy": -0.05,
    "joint_power": -2e-5,
    "joint_power_distribution": -1e-5,
    "joint_acc": -2.5e-7,
    "action_rate": -0.01,
    "smoothness": -0.01,
    "joint_pos_limits": -5.0,
    "joint_vel_limits": -5.0,
    "torque_limits": -5.0,
    "orientation": -0.2,
    "base_height": -1.0,
}
REWARD_SCALES = {**TASK_REWARD_SCALES, **AUX_REWARD_SCALES}
# Each task term is at most 1, so R_task <= sum of the task scales (cost is computed before
# dt scaling, so that C is O(1) per step; see README "Units of C and ||d||").
R_TASK_MAX = float(sum(TASK_REWARD_SCALES.values()))

FORCE_OBS_SCALE = 0.01  # 100 N -> 1.0 in the privileged observation
# The privileged (critic and disturber) observation, in order: (name, size).
PRIVILEGED_LAYOUT = (
    ("proprio", PROPRIO_SIZE),  # the actor's current frame, without noise
    ("lin_vel", 3),  # base frame, x OBS_SCALES["lin_vel"]
    ("disturbance", 3),  # the force applied during the last step, N x FORCE_OBS_SCALE, world
    ("physics", 5),  # friction, restitution, Kp factor, Kd factor, delay / max delay
    ("motor_strength", 12),  # factor - 1
    ("base_height", 1),  # m above the ground under the base
    ("foot_contacts", 4),  # 1.0 where a foot touches the ground
    # ground z under the base - ground z at terrain.HEIGHT_SAMPLE_POINTS (yaw frame),
    # clipped to +-1 m: 0 everywhere on flat ground, positive where the ground is lower
    ("height_samples", len(terrain.HEIGHT_SAMPLE_POINTS)),
)


def privileged_slice(name: str) -> slice:
    """Where a part of PRIVILEGED_LAYOUT sits in obs["privileged_state"]."""
    return legged.privileged_slice(PRIVILEGED_LAYOUT, name)


def velocity_error(privileged_obs):
    """(...,) |v_xy - v_cmd_xy|, m/s, base frame, from the noise-free frame and true velocity."""
    v_xy = privileged_obs[..., privileged_slice("lin_vel")][..., :2] / OBS_SCALES["lin_vel"]
    command_xy = privileged_obs[..., :2] / legged.COMMAND_SCALE[:2]
    return jnp.linalg.norm(v_xy - command_xy, axis=-1)


@dataclasses.dataclass(frozen=True)
class AliengoConfig:
    """Everything that changes what the env simulates. Validated on construction."""

    # "flat", "curriculum" (the training map of envs/terrain.py) or one tile type everywhere
    # at terrain_difficulty (evaluation), e.g. "stairs_up".
    terrain: str = "flat"
    terrain_difficulty: float = 0.5  # in [0, 1], for a single tile type
    terrain_map: TerrainMapConfig = TerrainMapConfig()
    # Command ranges (min, max), sampled uniformly per episode and every command_resample_s.
    lin_vel_x: tuple[float, float] = (-1.0, 1.0)  # m/s
    lin_vel_y: tuple[float, float] = (-1.0, 1.0)  # m/s
    ang_vel_yaw: tuple[float, float] = (-1.0, 1.0)  # rad/s
    # (vx, vy, yaw rate) held for the whole episode instead of sampling (evaluation:
    # the paper's test command is (1.0, 0.0, 0.0)).
    fixed_command: Optional[tuple[float, float, float]] = None
    command_resample_s: float = 10.0
    episode_length_s: float = 20.0
    randomise: bool = True
    randomisation: randomisation.RandomisationConfig = randomisation.RandomisationConfig()
    max_force: float = 100.0  # N, the norm of info["disturbance"] is clipped to this
    obs_noise: float = 1.0  # multiplies the per-term noise amplitudes; 0 turns noise off
    history_length: int = 6  # proprioceptive frames stacked in the actor observation
    # Clip each step's total reward at zero, legged_gym's only_positive_rewards (its default,
    # and the lab's). Without it, Table 2's penalties outweigh the tracking terms early on, a
    # fall ends the episode without a penalty, and the policy learns to fall: measured here,
    # 64 envs, no disturber, the mean episode fell from 0.5 s to 0.2 s in 45 iterations.
    only_positive_rewards: bool = True
    action_scale: float = 0.5
    action_clip: float = 10.0  # actions are clipped to [-action_clip, action_clip]
    kp: float = KP_NOMINAL
    kd: float = KD_NOMINAL
    base_height_target: float = 0.33  # m above the ground; the measured nominal standing height
    # The joint position limit term counts a joint outside this fraction of its range, centred
    # (legged_gym's soft_dof_pos_limit: the simulator enforces the hard stop itself). The
    # velocity and torque terms use the motors' own limits; applied torques are clipped to
    # them, so the torque term counts saturated motors.
    joint_pos_soft_limit: float = 0.9
    # Fall detection: trunk or thigh boxes touching the ground, |roll| or |pitch| above these,
    # or the base lower than min_base_height above the ground.
    max_roll: float = 0.8  # rad
    max_pitch: float = 1.0  # rad
    min_base_height: float = 0.15  # m
    sim_dt: float = 0.005  # s
    decimation: int = 4  # physics substeps per control step
    # MJX implementation: "jax" (MJX in JAX, any device) or "warp" (MuJoCo Warp, for NVIDIA
    # GPUs; needs pip install -r requirements-warp.txt; see envs/legged.py put_mjx).
    impl: str = "jax"
    # MuJoCo Warp only, its preallocated buffers (envs/legged.py WARP_*): contacts in all, one
    # buffer shared by every environment of a vmapped call (the default holds 8192 envs), and
    # constraint rows per environment.
    naconmax: int = legged.WARP_CONTACTS_PER_ENV * 8192
    njmax: int = legged.WARP_NJMAX

    def __post_init__(self):
        if self.terrain not in terrain.TERRAIN_NAMES:
            raise ValueError(
                f"terrain: unknown terrain {self.terrain!r}; choose one of {terrain.TERRAIN_NAMES}"
            )
        if not 0.0 <= self.terrain_difficulty <= 1.0:
            raise ValueError(f"terrain_difficulty: must be in [0, 1], got {self.terrain_difficulty}")
        legged.validate_common(self)
        for name in ("max_roll", "max_pitch"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: must be > 0, got {getattr(self, name)}")

    @property
    def dt(self) -> float:
        """Control period, s."""
        return self.sim_dt * self.decimation


def load_model(config: AliengoConfig, heightfield: terrain.HeightField) -> mujoco.MjModel:
    """The scene with the floor's hfield sized and filled from `heightfield` (metres)."""
    return legged.load_scene(SCENE_XML, heightfield, config.sim_dt)


class AliengoEnv(Env):
    """See the module docstring. `env.dt` is the control period (0.02 s)."""

    def __init__(self, config: AliengoConfig = AliengoConfig()):
        self.config = config
        self.terrain_map = terrain.make_map(
            config.terrain, config.terrain_difficulty, config.terrain_map)
        self.heightfield = self.terrain_map.heightfield
        self.mj_model = load_model(config, self.heightfield)
        # MJX model and data template for config.impl, on this process's own device
        self.mjx_model, self._data_template = legged.put_mjx(self.mj_model, config)
        m = self.mj_model

        def body(name):
            return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)

        def geom(name):
            return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)

        self.trunk_body_id = body("trunk")
        self.floor_geom_id = geom("floor")
        self.foot_geom_ids = np.array([geom(f"{leg}_foot") for leg in LEGS])
        self.foot_radius = float(m.geom_size[self.foot_geom_ids[0], 0])
        # Boxes whose ground contact is a fall: trunk and thighs, checked at their corners.
        self.fall_geom_ids = np.array([geom("trunk")] + [geom(f"{leg}_thigh") for leg in LEGS])
        self.fall_geom_half_sizes = jnp.asarray(m.geom_size[self.fall_geom_ids], jnp.float32)

        joints = legged.joint_tables(m, JOINT_NAMES, config.joint_pos_soft_limit)
        self.joint_range = joints["joint_range"]  # (12, 2) rad
        self.torque_limits = joints["torque_limits"]  # (12,) N m
        self.soft_joint_pos_limits = joints["soft_joint_pos_limits"]  # (12, 2) rad
        self.default_joint_pos = jnp.asarray(DEFAULT_JOINT_POS)

        self.heights = jnp.asarray(self.heightfield.heights)
        self.tile_origins = jnp.asarray(self.terrain_map.tile_origins)  # (levels, columns, 3)
        self.curriculum = self.terrain_map.curriculum
        self.max_init_level = (config.terrain_map.max_init_level if self.curriculum
                               else self.terrain_map.num_levels - 1)
        self.episode_steps = int(round(config.episode_length_s / config.dt))
        self.command_resample_steps = int(round(config.command_resample_s / config.dt))
        self.R_task_max = R_TASK_MAX
        self._noise_scales = legged.noise_scales(config.obs_noise)

    # ----------------------------------------------------------------- Brax Env properties
    @property
    def dt(self) -> float:
        return self.config.dt

    @property
    def action_size(self) -> int:
        return 12

    @property
    def observation_size(self) -> dict:
        return {
            "state": (self.config.history_length * PROPRIO_SIZE,),
            "privileged_state": (sum(size for _, size in PRIVILEGED_LAYOUT),),
        }

    @property
    def backend(self) -> str:
        return "mjx"

    # ----------------------------------------------------------------- helpers
    def ground_height(self, xy: jnp.ndarray) -> jnp.ndarray:
        hf = self.heightfield
        return terrain.ground_height(self.heights, hf.half_size_x, hf.half_size_y, xy)

    def _kinematics(self, data) -> dict:
        """Base-frame quantities every reward, observation and termination reads."""
        rot = quat_to_rot(data.qpos[3:7])  # body -> world
        base_pos = data.qpos[:3]
        return {
            "rot": rot,
            "lin_vel": rot.T @ data.qvel[:3],  # body frame (MJX qvel[:3] is world frame)
            "ang_vel": data.qvel[3:6],  # body frame already
            "gravity": rot.T @ jnp.array([0.0, 0.0, -1.0]),
            "height": base_pos[2] - self.ground_height(base_pos[:2]),
            "q": data.qpos[7:],
            "qd": data.qvel[6:],
        }

    def _foot_contacts(self, data) -> jnp.ndarray:
        return legged.foot_contacts(data, self.foot_geom_ids, self.foot_radius, self.ground_height)

    def _fall_contact(self, data) -> jnp.ndarray:
        """True when a corner of the trunk box or of a thigh box is at or below the ground."""
        corners = legged.box_corners(data, self.fall_geom_ids, self.fall_geom_half_sizes)
        return jnp.any(corners[..., 2] <= self.ground_height(corners[..., :2]))

    def _proprio(self, kin: dict, command: jnp.ndarray, last_action: jnp.ndarray) -> jnp.ndarray:
        return legged.proprio_frame(kin, command, last_action, self.default_joint_pos)

    def _height_samples(self, data, rot) -> jnp.ndarray:
        """(187,) the ground under the base less the ground at each sample point: the
        terrain's shape only (the base height has its own entry). With legged_gym's base z -
        ground z instead, every sample on flat ground is a copy of the base height, and 187
        copies of one input slowed PPO's learning here (README, "Does it learn?").
        rot (3, 3) is the base's rotation (kinematics already has it)."""
        base = data.qpos[:3]
        yaw = jnp.arctan2(rot[1, 0], rot[0, 0])
        ground = self.ground_height(terrain.height_sample_points(base[:2], yaw))
        return jnp.clip(self.ground_height(base[:2]) - ground, -1.0, 1.0)

    def _privileged(self, proprio, kin, force, params, data) -> jnp.ndarray:
        """Critic/disturber observation (PRIVILEGED_LAYOUT): the clean frame plus what only
        the simulator knows."""
        parts = {
            "proprio": proprio,
            "lin_vel": kin["lin_vel"] * OBS_SCALES["lin_vel"],
            "disturbance": force * FORCE_OBS_SCALE,
            "physics": legged.physics_obs(params, self.config.randomisation.delay_substeps[1]),
            "motor_strength": params["motor_strength"] - 1.0,
            "base_height": kin["height"][None],
            "foot_contacts": self._foot_contacts(data),
            "height_samples": self._height_samples(data, kin["rot"]),
        }
        return jnp.concatenate([parts[name] for name, _ in PRIVILEGED_LAYOUT])

    def _observe(self, kin, command, last_action, force, params, data, history, rng):
        """Returns (obs dict, new history). The history holds noisy frames, newest last."""
        proprio = self._proprio(kin, command, last_action)
        history = legged.push_history(history, proprio, self._noise_scales, rng)
        obs = {
            "state": history.reshape(-1),
            "privileged_state": self._privileged(proprio, kin, force, params, data),
        }
        return obs, history

    # ----------------------------------------------------------------- reset / step
    def reset(self, rng: jax.Array) -> State:
        """A new episode on a random tile: levels up to max_init_level with the curriculum,
        any tile without."""
        k_level, k_column, rng = jax.random.split(rng, 3)
        level = jax.random.randint(k_level, (), 0, self.max_init_level + 1)
        column = jax.random.randint(k_column, (), 0, self.terrain_map.num_columns)
        return self.reset_on_tile(rng, level, column)

    def reset_on_tile(self, rng: jax.Array, level: jnp.ndarray, column: jnp.ndarray) -> State:
        """A new episode at the centre of tile (level, column), facing a random yaw."""
        c = self.config
        k_params, k_joints, k_yaw, k_cmd, k_noise, rng = jax.random.split(rng, 6)
        params, q0 = legged.initial_pose(k_params, k_joints, c, self.default_joint_pos,
                                         self.joint_range)
        yaw = jax.random.uniform(k_yaw, (), jnp.float32, -jnp.pi, jnp.pi)
        level = jnp.asarray(level, jnp.int32)
        column = jnp.asarray(column, jnp.int32)
        model = randomisation.apply_to_model(self.mjx_model, params, self.floor_geom_id)
        data = legged.spawn(model, self._data_template, self.tile_origins[level, column, :2], yaw,
                            q0, self.foot_geom_ids, self.foot_radius, self.ground_height)

        command = legged.sample_command(k_cmd, c)
        zeros12 = jnp.zeros(12)
        kin = self._kinematics(data)
        # Start the history with copies of the first frame, as if the robot had stood still.
        first = self._proprio(kin, command, zeros12)
        history = jnp.tile(first[None], (c.history_length, 1))
        obs, history = self._observe(kin, command, zeros12, jnp.zeros(3), params, data, history,
                                     k_noise)
        info = legged.initial_info(rng, command, params, history, self.R_task_max)
        info.update(terrain_level=level, terrain_column=column)
        metrics = {name: jnp.float32(0.0) for name in REWARD_SCALES}
        return State(data, obs, jnp.float32(0.0), jnp.float32(0.0), metrics, info)

    def step(self, state: State, action: jnp.ndarray) -> State:
        c = self.config
        info = dict(state.info)
        params = info["randomisation"]
        rng, k_cmd, k_noise = jax.random.split(info["rng"], 3)
        action = jnp.clip(action, -c.action_clip, c.action_clip)

        # --- physics: PD control with delay, external force on the trunk
        model = randomisation.apply_to_model(self.mjx_model, params, self.floor_geom_id)
        data, force, torque = legged.pd_physics(
            model, state.pipeline_state, c, params, action, info["last_action"],
            info["disturbance"], self.default_joint_pos, self.torque_limits, self.trunk_body_id)

        # --- rewards (Table 2)
        kin = self._kinematics(data)
        joint_acc = (kin["qd"] - info["last_joint_vel"]) / c.dt
        command = info["command"]
        raw = {
            "tracking_lin_vel": rewards.tracking_lin_vel(kin["lin_vel"][:2], command[:2]),
            "tracking_ang_vel": rewards.tracking_ang_vel(kin["ang_vel"][2], command[2]),
            "lin_vel_z": rewards.lin_vel_z(kin["lin_vel"][2]),
            "ang_vel_xy": rewards.ang_vel_xy(kin["ang_vel"][:2]),
            "joint_power": rewards.joint_power(torque, kin["qd"]),
            "joint_power_distribution": rewards.joint_power_distribution(torque, kin["qd"]),
            "joint_acc": rewards.joint_acc(joint_acc),
            "action_rate": rewards.action_rate(action, info["last_action"]),
            "smoothness": rewards.smoothness(action, info["last_action"], info["last_last_action"]),
            "joint_pos_limits": rewards.outside_limits(
                kin["q"], self.soft_joint_pos_limits[:, 0], self.soft_joint_pos_limits[:, 1]),
            "joint_vel_limits": rewards.outside_limits(
                kin["qd"], -JOINT_VEL_LIMITS, JOINT_VEL_LIMITS),
            "torque_limits": rewards.outside_limits(
                torque, -self.torque_limits, self.torque_limits),
            "orientation": rewards.orientation(kin["gravity"][:2]),
            "base_height": rewards.base_height(kin["height"], c.base_height_target),
        }
        # legged_gym convention: each term is multiplied by its scale and by the control dt.
        contributions = {name: REWARD_SCALES[name] * c.dt * raw[name] for name in raw}
        reward = sum(contributions.values())
        if c.only_positive_rewards:
            reward = jnp.maximum(reward, 0.0)
        task_reward = sum(TASK_REWARD_SCALES[name] * raw[name] for name in TASK_REWARD_SCALES)
        # A non-finite physics state is a fall (below) with no task reward and maximum cost:
        # one NaN cost would otherwise make the rollout's sum C, and so eta, NaN for good.
        finite = jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))
        task_reward = jnp.where(finite, task_reward, 0.0)
        cost = jnp.maximum(self.R_task_max - task_reward, 0.0)

        # --- termination: fall, or time-out (truncation, which the learner bootstraps)
        rot = kin["rot"]
        roll = jnp.arctan2(rot[2, 1], rot[2, 2])
        pitch = jnp.arcsin(jnp.clip(-rot[2, 0], -1.0, 1.0))
        fell = (
            self._fall_contact(data)
            | (jnp.abs(roll) > c.max_roll)
            | (jnp.abs(pitch) > c.max_pitch)
            | (kin["height"] < c.min_base_height)
            | ~finite
        )
        episode_step = info["episode_step"] + 1
        timeout = episode_step >= self.episode_steps
        done = fell | timeout

        # --- commands: resampled every command_resample_s
        resample = (episode_step % self.command_resample_steps) == 0
        command = jnp.where(resample, legged.sample_command(k_cmd, c), command)

        obs, history = self._observe(
            kin, command, action, force, params, data, info["obs_history"], k_noise)
        obs = jax.tree.map(lambda x: jnp.where(finite, x, 0.0), obs)
        info = legged.step_info(
            info, rng=rng, command=command, force=force, action=action, joint_vel=kin["qd"],
            history=history, task_reward=task_reward, cost=cost, truncation=timeout & ~fell,
            fell=fell)
        return state.replace(
            pipeline_state=data,
            obs=obs,
            reward=jnp.where(finite, reward, 0.0),
            done=done.astype(jnp.float32),
            metrics=contributions,
            info=info,
        )

    # ----------------------------------------------------------------- terrain curriculum
    # Fresh reset states for a batch of robots, drawn before their episodes end: on the
    # curriculum, one per possible move of each robot's level (down, stay, up); the move its
    # finished episode earns then picks one (restart_states). Drawing all three once per rollout
    # and selecting costs far less than a reset at every step.
    CURRICULUM_MOVES = (-1, 0, 1)

    def reset_pool(self, state: State, rng: jax.Array) -> State:
        """Reset states for a batch (N, ...) of robots in `state`: (N, ...) without the
        curriculum, (3, N, ...) with it, on each robot's terrain column one level down, on the
        same level and one level up (a random level above the top; terrain.next_level)."""
        num_envs = state.done.shape[0]
        if not self.curriculum:
            return jax.vmap(self.reset)(jax.random.split(rng, num_envs))
        level, column = state.info["terrain_level"], state.info["terrain_column"]  # (N,)
        k_level, k_reset = jax.random.split(rng)
        moves = jnp.array(self.CURRICULUM_MOVES)[:, None]  # (3, 1)
        levels = terrain.next_level(level[None], moves, self.terrain_map.num_levels,
                                    k_level)  # (3, N)
        columns = jnp.broadcast_to(column, levels.shape)
        keys = jax.random.split(k_reset, levels.shape)  # (3, N) keys
        return jax.vmap(jax.vmap(self.reset_on_tile))(keys, levels, columns)

    def restart_states(self, stepped: State, pool):
        """Of a reset pool, the entry each robot restarts from if its episode ended in
        `stepped` (a batch): with the curriculum, the draw on the level that episode earned.
        pool: any pytree with the pool's leading axes (the states, and values computed of
        them)."""
        if not self.curriculum:
            return pool
        pick = jax.vmap(self.curriculum_move)(stepped) + 1  # (N,) into CURRICULUM_MOVES
        return jax.tree.map(lambda x: x[pick, jnp.arange(pick.shape[0])], pool)

    def curriculum_move(self, state: State) -> jnp.ndarray:
        """-1, 0 or +1: where the episode that `state` ends moves its robot's level
        (terrain.curriculum_move on the distance from the tile centre); 0 without the
        curriculum."""
        if not self.curriculum:
            return jnp.int32(0)
        origin = self.tile_origins[state.info["terrain_level"], state.info["terrain_column"]]
        distance = jnp.linalg.norm(state.pipeline_state.qpos[:2] - origin[:2])
        command_distance = jnp.linalg.norm(state.info["command"][:2]) * self.config.episode_length_s
        return terrain.curriculum_move(distance, command_distance, self.terrain_map.tile_size)
