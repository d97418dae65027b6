"""Unitree A1 walking on its hind legs in MJX: the paper's biped task (Section 5.4, Table 1).

The robot starts each episode on four legs and has to learn to stand up on its hind legs (trunk
pitched nose-up so that its x-axis points along v* = (0.2, 0, 1) / norm in its heading frame),
then track a small velocity command there, while an external force pushes its trunk. Same
structure and interface as `envs/aliengo.py`, so one training script pattern serves both robots.

Brax `Env` interface: `reset(rng) -> State`, `step(state, action) -> State`, both jittable and
vmappable. Construction takes one `A1BipedConfig`; every bad value is reported there, naming
the field.

What a step does (50 Hz policy, 4 physics substeps of 5 ms):
  1. q_target = q_default + action_scale * action; for the first `delay_substeps` substeps of
     the step the previous target is still in force (randomised system delay).
  2. Each substep: tau = motor_strength * (Kp (q_target - q) - Kd qdot), clipped to the motor
     limits, with `info["disturbance"]` (N, world frame, norm clipped to max_force, 50 N by
     default) applied at the trunk's centre of mass.
  3. Ground contacts of the trunk, thighs, calves and feet, read geometrically from their
     primitive shapes against the floor height (no solver cost).
  4. Rewards (Table 1), cost C = R_task_max - R_task, the stand-up / fall bookkeeping,
     termination, command resampling, observations.

`state.info` keys other code relies on (those of the Aliengo env, plus two flags):
  disturbance (3,)   the external force for the coming step, N, world frame (envs/disturbance.py)
  command (3,)       vx, vy (m/s, heading frame), yaw rate (rad/s, about world z)
  task_reward        sum of the starred (task) terms with their scales, before dt scaling
  R_task_max         the upper bound of task_reward (1.5)
  cost               R_task_max - task_reward, in [0, R_task_max]
  truncation         1.0 when the episode ended by time-out (bootstrap from the last state)
  fell               1.0 on the step a fall happens (see `A1BipedEnv._falls`); with the default
                     terminate_on_fall it also ends the episode
  stood_up           1.0 while the robot is up on its hind legs, from the first step it got
                     there until a fall
  down               1.0 after a fall until the robot stands up again (so that, with
                     terminate_on_fall=False, each fall is counted once)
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

ASSETS = os.path.join(os.path.dirname(__file__), "assets")
SCENE_XML = os.path.join(ASSETS, "scene_a1.xml")

TERRAIN_NAMES = ("flat",)
LEGS = ("FR", "FL", "RR", "RL")
FRONT_LEGS = ("FR", "FL")
JOINT_NAMES = tuple(f"{leg}_{part}_joint" for leg in LEGS for part in ("hip", "thigh", "calf"))
# Nominal four-legged pose (rad), per leg hip, thigh, calf: legged_gym's A1 (docs/robots.md, "A1").
# Zero action holds it: the trunk settles at 0.27 m (measured, MJX, nominal gains).
DEFAULT_JOINT_POS = np.array([0.0, 0.8, -1.5] * 2 + [0.0, 1.0, -1.5] * 2, np.float32)
# rad/s, from docs/robots.md, "A1" (the model file holds ranges and torque limits).
JOINT_VEL_LIMITS = np.full(12, 21.0, np.float32)

# PD gains: Table 3's nominal, which are A1 gains (docs/paper-readings.md);
# Table 3's x[0.8, 1.2] multipliers apply to them.
KP_NOMINAL = 20.0
KD_NOMINAL = 0.5

# The ideal orientation of the body x-axis when standing on the hind legs (Appendix C), in the
# robot's heading frame (x along `heading_yaw`, z up): nearly upright, leaning 0.2 towards the
# way the robot faces. A world-frame v* would make the task depend on the random reset yaw: a
# robot facing world -x could then reach r_ori 0.93 at best with a forward lean
# (docs/paper-readings.md, "biped v*").
V_STAR = np.array([0.2, 0.0, 1.0], np.float32) / np.linalg.norm([0.2, 0.0, 1.0])


def v_star_world(yaw: jnp.ndarray) -> jnp.ndarray:
    """(3,) V_STAR, a heading-frame vector, in the world frame of a robot heading yaw."""
    cos_yaw, sin_yaw = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.array([cos_yaw * V_STAR[0] - sin_yaw * V_STAR[1],
                      sin_yaw * V_STAR[0] + cos_yaw * V_STAR[1], V_STAR[2]])
ROOT_HEIGHT_CAP = 0.55  # m, Table 1's root height term saturates here

# Table 1, paper names in the comments. Starred terms (R_task) and auxiliary ones; scale
# before dt. Only the two tracking terms are starred; Section 4.2 says the task terms also keep
# orientation and base height, and orientation does enter R_task through the r_ori factor, but
# root height is not starred, so it stays auxiliary here.
TASK_REWARD_SCALES = {
    "tracking_lin_vel": 1.0,  # linear velocity tracking*, exp(-||v_xy - v_cmd||^2 / sigma) r_ori
    "tracking_ang_vel": 0.5,  # angular velocity tracking*, exp(-(w_z - w_cmd)^2 / sigma) r_ori
}
AUX_REWARD_SCALES = {
    "joint_vel": -2e-4,  # joint velocities, ||qdot||^2
    "joint_acc": -2.5e-7,  # joint accelerations, ||qddot||^2
    "action_rate": -0.01,  # action rate, ||a_t - a_{t-1}||^2 (the table's a_{t+1} - a_t)
    "joint_pos_limits": -10.0,  # joint position limits, 1[q not in (q_min, q_max)]
    "joint_vel_limits": -10.0,  # joint velocity limits
    "torque_limits": -10.0,  # torque limits
    "collision": -1.0,  # collision, sum_{j in P} j^contact / |P|
    "extra_collision": -1.0,  # extra collision, sum_{j in E_p} j^contact / |E_p|
    # front feet contact, 1[sum_{f in FL, FR} f^contact == 0] with scale +1.0: despite the
    # name, a reward of 1 for having neither front foot on the ground.
    "front_feet_contact": 1.0,
    "orientation": 1.0,  # orientation r_ori = (0.5 cos_sim(v_f, v*) + 0.5)^2
    "root_height": 1.0,  # root height, min(h, 0.55)
}
REWARD_SCALES = {**TASK_REWARD_SCALES, **AUX_REWARD_SCALES}
# Each tracking term is at most 1 (r_ori <= 1), so R_task <= 1.0 + 0.5 (cost is computed before
# dt scaling, as for the Aliengo; see README "Units of C and ||d||").
R_TASK_MAX = float(sum(TASK_REWARD_SCALES.values()))

# The penalised link sets of Table 1 ("P: the joints whose collisions with the ground are
# penalised; E_p: those with stronger penalisation"; the paper names neither, this is the
# reading): P = the trunk and every thigh and calf, i.e. all links but the feet; E_p = the
# front thighs and calves, which must stay off the ground once the robot stands (a front-leg
# contact after standing up is a fall). E_p is inside P, so front-leg contacts count twice.
P_LINKS = ("trunk",) + tuple(f"{leg}_{part}" for part in ("thigh", "calf") for leg in LEGS)
E_P_LINKS = tuple(f"{leg}_{part}" for part in ("thigh", "calf") for leg in FRONT_LEGS)

# Observations: the Aliengo's proprioceptive frame, scales and noise (envs/legged.py).
FORCE_OBS_SCALE = 0.02  # 50 N (the biped's training maximum) -> 1.0 in the privileged obs
# The privileged (critic and disturber) observation, in order: (name, size). The Aliengo's
# flat-ground parts, plus the stood-up flag, which the fall termination depends on.
PRIVILEGED_LAYOUT = (
    ("proprio", PROPRIO_SIZE),  # the actor's current frame, without noise
    ("lin_vel", 3),  # heading frame (the tracked one), x OBS_SCALES["lin_vel"]
    ("disturbance", 3),  # the force applied during the last step, N x FORCE_OBS_SCALE, world
    ("physics", 5),  # friction, restitution, Kp factor, Kd factor, delay / max delay
    ("motor_strength", 12),  # factor - 1
    ("base_height", 1),  # m above the ground under the base
    ("foot_contacts", 4),  # 1.0 where a foot touches the ground (FR, FL, RR, RL)
    ("stood_up", 1),  # info["stood_up"] after this step
)


def privileged_slice(name: str) -> slice:
    """Where a part of PRIVILEGED_LAYOUT sits in obs["privileged_state"]."""
    return legged.privileged_slice(PRIVILEGED_LAYOUT, name)


@dataclasses.dataclass(frozen=True)
class A1BipedConfig:
    """Everything that changes what the env simulates. Validated on construction."""

    # The biped task is trained and evaluated on flat ground (Section 5.4); the only floor here.
    terrain: str = "flat"
    # Command ranges (min, max), sampled uniformly per episode and every command_resample_s.
    # The paper gives no ranges for the biped task; these are small ones of our choosing, for
    # walking slowly on the hind legs.
    lin_vel_x: tuple[float, float] = (-0.3, 0.3)  # m/s, heading frame
    lin_vel_y: tuple[float, float] = (-0.2, 0.2)  # m/s, heading frame
    ang_vel_yaw: tuple[float, float] = (-0.5, 0.5)  # rad/s, about the world vertical
    # (vx, vy, yaw rate) held for the whole episode instead of sampling (evaluation).
    fixed_command: Optional[tuple[float, float, float]] = None
    command_resample_s: float = 10.0
    episode_length_s: float = 20.0
    randomise: bool = True
    randomisation: randomisation.RandomisationConfig = randomisation.RandomisationConfig()
    # N, the norm of info["disturbance"] is clipped to this. The paper's biped disturbers
    # sample in [0, 50] N (Section 5.4); its evaluation pushes of 100-150 N need a larger value.
    max_force: float = 50.0
    obs_noise: float = 1.0  # multiplies the per-term noise amplitudes; 0 turns noise off
    history_length: int = 6  # proprioceptive frames stacked in the actor observation
    # Clip each step's total reward at zero (legged_gym's only_positive_rewards), as for the
    # Aliengo, so that a fall is never a way out of penalties.
    only_positive_rewards: bool = True
    # legged_gym's A1 uses 0.25; standing up takes the rear thighs about 0.9 rad from the
    # nominal pose, 3.5 units of action at 0.25, so this task uses the Aliengo env's 0.5.
    action_scale: float = 0.5
    action_clip: float = 10.0  # actions are clipped to [-action_clip, action_clip]
    kp: float = KP_NOMINAL
    kd: float = KD_NOMINAL
    # The joint position limit term counts a joint outside this fraction of its range, centred
    # (legged_gym's soft_dof_pos_limit), as for the Aliengo.
    joint_pos_soft_limit: float = 0.9
    # Standing up: the robot counts as up on its hind legs (info["stood_up"]) when both front
    # feet are off the ground, the base is higher than stand_height above the ground (on four
    # legs it stands at 0.27 m; on its hind legs about 0.55 m) and the cosine between the body
    # x-axis and v* exceeds stand_min_cos (0.8: about 37 degrees).
    stand_height: float = 0.4  # m
    stand_min_cos: float = 0.8
    # Falls (see A1BipedEnv._falls): always the trunk touching the ground or the base below
    # min_base_height; once stood up, also a front leg (thigh, calf or foot) touching the ground
    # or the base below min_standing_height.
    min_base_height: float = 0.12  # m
    min_standing_height: float = 0.3  # m
    # True for training (a fall ends the episode); False for evaluation, which counts the
    # falls (info["fell"]) of a 20 s episode.
    terminate_on_fall: bool = True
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
        if self.terrain not in TERRAIN_NAMES:
            raise ValueError(
                f"terrain: unknown terrain {self.terrain!r}; choose one of {TERRAIN_NAMES}")
        legged.validate_common(self)
        if not self.stand_height > 0:
            raise ValueError(f"stand_height: must be > 0, got {self.stand_height}")
        if self.min_standing_height < 0:
            raise ValueError(f"min_standing_height: must be >= 0, got {self.min_standing_height}")
        if not -1.0 <= self.stand_min_cos < 1.0:
            raise ValueError(f"stand_min_cos: must be in [-1, 1), got {self.stand_min_cos}")
        if self.min_standing_height >= self.stand_height:
            raise ValueError(
                f"min_standing_height: {self.min_standing_height} m must be below stand_height "
                f"{self.stand_height} m, or standing up would itself be a fall")

    @property
    def dt(self) -> float:
        """Control period, s."""
        return self.sim_dt * self.decimation


def load_model(config: A1BipedConfig, heightfield: terrain.HeightField) -> mujoco.MjModel:
    """The scene with the floor's hfield sized and filled from `heightfield`, as the Aliengo's."""
    return legged.load_scene(SCENE_XML, heightfield, config.sim_dt)


def heading_yaw(rot: jnp.ndarray) -> jnp.ndarray:
    """Which way the robot faces (rad about world z), for any pitch between level and upright.

    On four legs that is the body x-axis; on the hind legs the x-axis points almost straight up
    and the belly (-z) faces forward. The horizontal part of (x - z) is forward in both, and
    for every nose-up pitch in between (cos p + sin |p| >= 1), so it never degenerates here.
    """
    forward = rot[:, 0] - rot[:, 2]
    return jnp.arctan2(forward[1], forward[0])


class A1BipedEnv(Env):
    """See the module docstring. `env.dt` is the control period (0.02 s)."""

    def __init__(self, config: A1BipedConfig = A1BipedConfig()):
        self.config = config
        self.heightfield = terrain.flat_heightfield()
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
        self.front_foot_index = np.array([LEGS.index(leg) for leg in FRONT_LEGS])
        # Links checked against the ground geometrically: the trunk box and the thigh and
        # calf capsules, in the order of P_LINKS.
        self.trunk_geom_id = geom("trunk")
        self.trunk_half_size = jnp.asarray(m.geom_size[self.trunk_geom_id], jnp.float32)
        self.capsule_geom_ids = np.array([geom(name) for name in P_LINKS[1:]])
        self.capsule_sizes = jnp.asarray(m.geom_size[self.capsule_geom_ids, :2], jnp.float32)
        self.extra_index = np.array([P_LINKS.index(name) for name in E_P_LINKS])

        joints = legged.joint_tables(m, JOINT_NAMES, config.joint_pos_soft_limit)
        self.joint_range = joints["joint_range"]  # (12, 2) rad
        self.torque_limits = joints["torque_limits"]  # (12,) N m
        self.soft_joint_pos_limits = joints["soft_joint_pos_limits"]  # (12, 2) rad
        self.default_joint_pos = jnp.asarray(DEFAULT_JOINT_POS)

        self.heights = jnp.asarray(self.heightfield.heights)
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
        """Quantities every reward, observation and termination reads.

        The velocity command is tracked in the heading frame (world velocity rotated by the
        robot's heading, `heading_yaw`) and the yaw rate about the world vertical: in the body
        frame of a robot standing on its hind legs, x points up and z backwards, so the body
        frame's v_xy and w_z, which the Aliengo tracks, would be the wrong quantities.
        """
        rot = quat_to_rot(data.qpos[3:7])  # body -> world
        base_pos = data.qpos[:3]
        yaw = heading_yaw(rot)
        cos_yaw, sin_yaw = jnp.cos(yaw), jnp.sin(yaw)
        v_world = data.qvel[:3]  # MJX qvel[:3] is world frame
        ang_vel = data.qvel[3:6]  # body frame
        return {
            "rot": rot,
            "lin_vel": jnp.array([  # heading frame
                cos_yaw * v_world[0] + sin_yaw * v_world[1],
                -sin_yaw * v_world[0] + cos_yaw * v_world[1],
                v_world[2],
            ]),
            "yaw_rate": (rot @ ang_vel)[2],  # rad/s about world z
            "ang_vel": ang_vel,
            "gravity": rot.T @ jnp.array([0.0, 0.0, -1.0]),
            "v_f": rot[:, 0],  # the body x-axis in the world frame
            "v_star": v_star_world(yaw),  # its ideal direction, world frame
            "height": base_pos[2] - self.ground_height(base_pos[:2]),
            "q": data.qpos[7:],
            "qd": data.qvel[6:],
        }

    def _foot_contacts(self, data) -> jnp.ndarray:
        return legged.foot_contacts(data, self.foot_geom_ids, self.foot_radius, self.ground_height)

    def _link_contacts(self, data) -> jnp.ndarray:
        """(len(P_LINKS),) 1.0 where a link of P_LINKS is at or below the ground: the trunk box
        by its 8 corners, each capsule by its two end spheres (on flat ground a capsule's
        lowest point is an end's). Geometric, so it costs nothing in the solver."""
        corners = legged.box_corners(data, np.array([self.trunk_geom_id]),
                                     self.trunk_half_size[None])[0]  # (8, 3)
        trunk = jnp.any(corners[:, 2] <= self.ground_height(corners[:, :2]))

        centre = data.geom_xpos[self.capsule_geom_ids]  # (8, 3)
        axis = data.geom_xmat[self.capsule_geom_ids][:, :, 2]  # (8, 3), capsule's local z
        radius, half_length = self.capsule_sizes[:, 0], self.capsule_sizes[:, 1]  # (8,)
        ends = centre[:, None, :] + jnp.array([-1.0, 1.0])[None, :, None] * (
            half_length[:, None, None] * axis[:, None, :])  # (8, 2, 3)
        below = ends[..., 2] - radius[:, None] <= self.ground_height(ends[..., :2])  # (8, 2)
        return jnp.concatenate([trunk[None], jnp.any(below, axis=1)]).astype(jnp.float32)

    def _cos_to_v_star(self, kin: dict) -> jnp.ndarray:
        return jnp.dot(kin["v_f"], kin["v_star"]) / (jnp.linalg.norm(kin["v_f"]) + 1e-9)

    def _is_standing(self, kin: dict, foot_contacts: jnp.ndarray) -> jnp.ndarray:
        """Up on the hind legs: front feet in the air, base high, body x near v*."""
        c = self.config
        return (
            (jnp.sum(foot_contacts[self.front_foot_index]) == 0)
            & (kin["height"] > c.stand_height)
            & (self._cos_to_v_star(kin) > c.stand_min_cos)
        )

    def _falls(self, kin, foot_contacts, link_contacts, stood_up, finite) -> jnp.ndarray:
        """The evaluation's fall: at any time the trunk on the ground, the base below
        min_base_height or the simulation blowing up; after the robot has stood up, also a
        front leg (thigh, calf or foot) on the ground or the base below min_standing_height
        (it came down off its hind legs)."""
        c = self.config
        trunk_contact = link_contacts[0] > 0
        front_leg_contact = (jnp.sum(link_contacts[self.extra_index])
                             + jnp.sum(foot_contacts[self.front_foot_index])) > 0
        collapsed = trunk_contact | (kin["height"] < c.min_base_height) | ~finite
        came_down = (stood_up > 0) & (front_leg_contact | (kin["height"] < c.min_standing_height))
        return collapsed | came_down

    def _proprio(self, kin: dict, command: jnp.ndarray, last_action: jnp.ndarray) -> jnp.ndarray:
        return legged.proprio_frame(kin, command, last_action, self.default_joint_pos)

    def _privileged(self, proprio, kin, force, params, foot_contacts, stood_up) -> jnp.ndarray:
        """Critic/disturber observation (PRIVILEGED_LAYOUT): the clean frame plus what only
        the simulator knows."""
        parts = {
            "proprio": proprio,
            "lin_vel": kin["lin_vel"] * OBS_SCALES["lin_vel"],
            "disturbance": force * FORCE_OBS_SCALE,
            "physics": legged.physics_obs(params, self.config.randomisation.delay_substeps[1]),
            "motor_strength": params["motor_strength"] - 1.0,
            "base_height": kin["height"][None],
            "foot_contacts": foot_contacts,
            "stood_up": jnp.reshape(stood_up, (1,)),
        }
        return jnp.concatenate([parts[name] for name, _ in PRIVILEGED_LAYOUT])

    def _observe(self, kin, command, last_action, force, params, foot_contacts, stood_up,
                 history, rng):
        """Returns (obs dict, new history). The history holds noisy frames, newest last."""
        proprio = self._proprio(kin, command, last_action)
        history = legged.push_history(history, proprio, self._noise_scales, rng)
        obs = {
            "state": history.reshape(-1),
            "privileged_state": self._privileged(
                proprio, kin, force, params, foot_contacts, stood_up),
        }
        return obs, history

    # ----------------------------------------------------------------- reset / step
    def reset(self, rng: jax.Array) -> State:
        """On four legs in the (randomised) nominal pose, feet just above the ground: as in the
        paper, the policy has to learn to stand up."""
        c = self.config
        k_params, k_joints, k_yaw, k_cmd, k_noise, rng = jax.random.split(rng, 6)
        params, q0 = legged.initial_pose(k_params, k_joints, c, self.default_joint_pos,
                                         self.joint_range)
        yaw = jax.random.uniform(k_yaw, (), jnp.float32, -jnp.pi, jnp.pi)
        model = randomisation.apply_to_model(self.mjx_model, params, self.floor_geom_id)
        data = legged.spawn(model, self._data_template, jnp.zeros(2), yaw, q0,
                            self.foot_geom_ids, self.foot_radius, self.ground_height)

        command = legged.sample_command(k_cmd, c)
        zeros12 = jnp.zeros(12)
        kin = self._kinematics(data)
        foot_contacts = self._foot_contacts(data)
        # Start the history with copies of the first frame, as if the robot had stood still.
        first = self._proprio(kin, command, zeros12)
        history = jnp.tile(first[None], (c.history_length, 1))
        obs, history = self._observe(kin, command, zeros12, jnp.zeros(3), params, foot_contacts,
                                     jnp.float32(0.0), history, k_noise)
        info = legged.initial_info(rng, command, params, history, self.R_task_max)
        info.update(stood_up=jnp.float32(0.0), down=jnp.float32(0.0))
        metrics = {name: jnp.float32(0.0) for name in REWARD_SCALES}
        return State(data, obs, jnp.float32(0.0), jnp.float32(0.0), metrics, info)

    def reset_pool(self, state: State, rng: jax.Array) -> State:
        """Fresh reset states (N, ...) for a batch of N robots in `state`, to swap in where their
        episodes end (flat ground: no terrain curriculum, unlike AliengoEnv.reset_pool)."""
        return jax.vmap(self.reset)(jax.random.split(rng, state.done.shape[0]))

    def restart_states(self, stepped: State, pool):
        """The pool entry each robot restarts from if its episode ended: its own draw."""
        return pool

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

        # --- contacts, read geometrically
        kin = self._kinematics(data)
        foot_contacts = self._foot_contacts(data)  # (4,) FR, FL, RR, RL
        link_contacts = self._link_contacts(data)  # (9,) P_LINKS

        # --- rewards (Table 1)
        joint_acc = (kin["qd"] - info["last_joint_vel"]) / c.dt
        command = info["command"]
        r_ori = rewards.orientation_alignment(kin["v_f"], kin["v_star"])
        raw = {
            # the tracking terms are gated by r_ori: stand first, then follow the command
            "tracking_lin_vel": rewards.tracking_lin_vel(kin["lin_vel"][:2], command[:2]) * r_ori,
            "tracking_ang_vel": rewards.tracking_ang_vel(kin["yaw_rate"], command[2]) * r_ori,
            "joint_vel": rewards.joint_vel(kin["qd"]),
            "joint_acc": rewards.joint_acc(joint_acc),
            "action_rate": rewards.action_rate(action, info["last_action"]),
            "joint_pos_limits": rewards.outside_limits(
                kin["q"], self.soft_joint_pos_limits[:, 0], self.soft_joint_pos_limits[:, 1]),
            "joint_vel_limits": rewards.outside_limits(
                kin["qd"], -JOINT_VEL_LIMITS, JOINT_VEL_LIMITS),
            "torque_limits": rewards.outside_limits(
                torque, -self.torque_limits, self.torque_limits),
            "collision": rewards.contact_fraction(link_contacts),
            "extra_collision": rewards.contact_fraction(link_contacts[self.extra_index]),
            "front_feet_contact": rewards.no_contact(foot_contacts[self.front_foot_index]),
            "orientation": r_ori,
            # the paper's literal min(e^h, 0.55) is constant; min(h, 0.55) (clarifications)
            "root_height": rewards.root_height(kin["height"], ROOT_HEIGHT_CAP),
        }
        # legged_gym convention: each term is multiplied by its scale and by the control dt.
        contributions = {name: REWARD_SCALES[name] * c.dt * raw[name] for name in raw}
        reward = sum(contributions.values())
        if c.only_positive_rewards:
            reward = jnp.maximum(reward, 0.0)
        task_reward = sum(TASK_REWARD_SCALES[name] * raw[name] for name in TASK_REWARD_SCALES)
        finite = jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))
        task_reward = jnp.where(finite, task_reward, 0.0)
        cost = jnp.maximum(self.R_task_max - task_reward, 0.0)

        # --- standing up and falls. A fall counts once: `down` holds until the robot stands
        # up again, which only matters when falls do not end the episode (evaluation).
        standing = self._is_standing(kin, foot_contacts)
        falling = self._falls(kin, foot_contacts, link_contacts, info["stood_up"], finite)
        fell = falling & (info["down"] == 0)
        stood_up = ((info["stood_up"] > 0) | standing) & ~falling
        down = jnp.where(standing & ~falling, False, (info["down"] > 0) | falling)

        episode_step = info["episode_step"] + 1
        timeout = episode_step >= self.episode_steps
        ended_by_fall = (fell & c.terminate_on_fall) | ~finite
        done = ended_by_fall | timeout

        # --- commands: resampled every command_resample_s
        resample = (episode_step % self.command_resample_steps) == 0
        command = jnp.where(resample, legged.sample_command(k_cmd, c), command)

        stood_up = stood_up.astype(jnp.float32)
        obs, history = self._observe(kin, command, action, force, params, foot_contacts,
                                     stood_up, info["obs_history"], k_noise)
        obs = jax.tree.map(lambda x: jnp.where(finite, x, 0.0), obs)
        info = legged.step_info(
            info, rng=rng, command=command, force=force, action=action, joint_vel=kin["qd"],
            history=history, task_reward=task_reward, cost=cost,
            truncation=timeout & ~ended_by_fall, fell=fell)
        info.update(stood_up=stood_up, down=down.astype(jnp.float32))
        return state.replace(
            pipeline_state=data,
            obs=obs,
            reward=jnp.where(finite, reward, 0.0),
            done=done.astype(jnp.float32),
            metrics=contributions,
            info=info,
        )
