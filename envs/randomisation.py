"""Domain randomisation, resampled every episode (paper Section 4.4 and Table 3).

Table 3 gives: ground friction [0.2, 2.75], ground restitution [0, 1], joint Kp x[0.8, 1.2],
joint Kd x[0.8, 1.2], initial joint positions x[0.5, 1.5] of nominal. The text also names motor
strength and system delay without ranges; this repo uses motor strength x[0.9, 1.1] per joint
and a delay of 0 to 4 physics substeps (0 to 20 ms, up to one control step) before a new
joint target takes effect.

Friction and restitution are model fields. Instead of building one model per environment
(MuJoCo Playground's vmapped model with in_axes), each episode's values live in
`state.info["randomisation"]` and the env writes them into the floor geom of its model at every
step; under vmap this gives each environment its own model, and it lets values change at each
reset, as the paper randomises "in each episode". The floor geom has priority 1, so its
friction and solref alone define the foot contacts.

Friction and pyramidal cones: MuJoCo regularises each pyramidal-cone contact row by
(1 + mu^2) 2 mu^2 / impratio, so the normal contact grows softer with mu^2: measured with this
model standing still at zero action, mu = 2.5 let the feet sink 20 cm into the floor and the
robot collapse (elliptic cones do not, but cost 2.5x here). The env therefore sets impratio per
episode to max(1, (1 + mu^2) 2 mu^2 / 4), which keeps the rows as stiff as at mu = 1 for every
mu >= 1, and leaves MuJoCo's default (impratio 1) below.

How a coefficient acts (a reading; docs/paper-readings.md): the paper trains in Isaac Gym,
where all environments share one terrain, so legged_gym-style code randomises "ground"
friction and restitution per episode on the robot's own collision shapes. The terrain keeps
legged_gym's friction 1.0 and restitution 0, and PhysX combines the two shapes' coefficients
by their average. The floor here therefore gets the average of the sampled coefficient and
that terrain value (`combined_with_terrain`): friction 0.6 to 1.875, restitution (the bounce)
0 to 0.5. Taken at face value, a restitution near 1 made the floor a trampoline: with a
walking policy at a 1.0 m/s command, the robots with restitutions of 0.75-1 ran 2.03 m/s on
average (up to 2.78), those below 0.5 1.04, and across 64 randomised robots the
restitution's correlation with the speed was 0.82, the other parameters' at most 0.28
(docs/walking_cpu/restitution/). PhysX also ignores
restitution for impacts below 0.5 m/s (legged_gym's bounce_threshold_velocity); a MuJoCo
contact has no such threshold, so slow foot strikes here still bounce at up to 0.5.

MuJoCo has no restitution coefficient; a soft contact is a damped spring. The
floor's solref is set in MuJoCo's direct form (-stiffness, -damping) with the stiffness of the
default timeconst (0.02 s) and damping 2 zeta / timeconst, and zeta is chosen from a table
measured in MuJoCo itself: a foot-sized sphere (r = 0.0265 m) dropped at 1 m/s on the hfield,
at this repo's solver settings (dt 5 ms, implicitfast, pyramidal), bounces back at e times its
impact speed. At dt 5 ms the most damped contact still bounces at e = 0.075, so restitutions
below that act as 0.075; tests/test_randomisation.py measures the bounce again.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

CONTACT_TIMECONST = 0.02  # s, MuJoCo's default solref timeconst
# (damping ratio zeta, measured restitution e) of the floor contact; see the module docstring.
# NumPy, not jnp: importing envs must not start JAX's backend (jax.distributed comes first).
RESTITUTION_TABLE = np.array([
    [0.0, 1.056], [0.05, 0.900], [0.1, 0.789], [0.2, 0.607], [0.3, 0.477], [0.4, 0.386],
    [0.5, 0.315], [0.6, 0.262], [0.7, 0.220], [0.8, 0.187], [1.0, 0.139], [1.2, 0.107],
    [1.5, 0.075],
], np.float32)


@dataclasses.dataclass(frozen=True)
class RandomisationConfig:
    """Ranges (min, max). Multipliers are relative to the nominal value."""

    friction: tuple[float, float] = (0.2, 2.75)
    restitution: tuple[float, float] = (0.0, 1.0)
    kp_factor: tuple[float, float] = (0.8, 1.2)
    kd_factor: tuple[float, float] = (0.8, 1.2)
    initial_joint_factor: tuple[float, float] = (0.5, 1.5)
    motor_strength: tuple[float, float] = (0.9, 1.1)
    delay_substeps: tuple[int, int] = (0, 4)  # inclusive, physics substeps of 5 ms

    def __post_init__(self):
        for field in dataclasses.fields(self):
            lo, hi = getattr(self, field.name)
            if lo > hi:
                raise ValueError(f"randomisation.{field.name}: min {lo} > max {hi}")
            if lo < 0:
                raise ValueError(f"randomisation.{field.name}: negative value {lo}")
        if self.restitution[1] > 1.0:
            raise ValueError(f"randomisation.restitution: max {self.restitution[1]} > 1")


def nominal_params(num_joints: int) -> dict:
    """The values used when randomisation is off."""
    return {
        "friction": jnp.float32(1.0),
        "restitution": jnp.float32(0.0),
        "kp_factor": jnp.float32(1.0),
        "kd_factor": jnp.float32(1.0),
        "motor_strength": jnp.ones((num_joints,), jnp.float32),
        "delay_substeps": jnp.int32(0),
    }


def sample_params(rng: jax.Array, config: RandomisationConfig, num_joints: int) -> dict:
    """One episode's physical parameters (the initial joint factor is drawn by the env)."""
    keys = jax.random.split(rng, 6)

    def uniform(key, bounds, shape=()):
        return jax.random.uniform(key, shape, jnp.float32, bounds[0], bounds[1])

    return {
        "friction": uniform(keys[0], config.friction),
        "restitution": uniform(keys[1], config.restitution),
        "kp_factor": uniform(keys[2], config.kp_factor),
        "kd_factor": uniform(keys[3], config.kd_factor),
        "motor_strength": uniform(keys[4], config.motor_strength, (num_joints,)),
        "delay_substeps": jax.random.randint(
            keys[5], (), config.delay_substeps[0], config.delay_substeps[1] + 1, jnp.int32
        ),
    }


# legged_gym's terrain coefficients, which PhysX averages with the robot's sampled ones
TERRAIN_FRICTION = 1.0
TERRAIN_RESTITUTION = 0.0


def combined_with_terrain(params: dict) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(friction, restitution) of a foot-floor contact: the average of the episode's sampled
    coefficient (the robot's, in the paper's simulator) and the terrain's (see top)."""
    return (0.5 * (params["friction"] + TERRAIN_FRICTION),
            0.5 * (params["restitution"] + TERRAIN_RESTITUTION))


def restitution_to_solref(restitution: jnp.ndarray) -> jnp.ndarray:
    """Direct-form solref (-stiffness, -damping) whose bounce has this restitution (see top)."""
    e = jnp.clip(restitution, RESTITUTION_TABLE[-1, 1], 1.0)
    # The table's e falls as zeta rises; jnp.interp wants increasing x, so read it reversed.
    zeta = jnp.interp(e, RESTITUTION_TABLE[::-1, 1], RESTITUTION_TABLE[::-1, 0])
    stiffness = 1.0 / CONTACT_TIMECONST**2
    damping = 2.0 * zeta / CONTACT_TIMECONST
    return jnp.stack([jnp.full_like(zeta, -stiffness), -damping])


def pyramidal_impratio(friction: jnp.ndarray) -> jnp.ndarray:
    """impratio that keeps pyramidal contact rows as stiff as at friction 1 (see top)."""
    return jnp.maximum(1.0, (1.0 + friction**2) * 2.0 * friction**2 / 4.0)


def apply_to_model(model, params: dict, floor_geom_id: int):
    """The MJX model (JAX or Warp) whose floor has this episode's contact friction and bounce
    (its coefficients combined with the terrain's), and the impratio that keeps that
    friction's pyramidal contacts stiff."""
    mu, bounce = combined_with_terrain(params)
    friction = model.geom_friction.at[floor_geom_id, 0].set(mu)
    solref = model.geom_solref.at[floor_geom_id].set(restitution_to_solref(bounce))
    impratio = pyramidal_impratio(mu)
    opt = model.opt.replace(impratio=impratio)
    if model.impl.value == "warp":  # MuJoCo Warp ignores opt.impratio and reads 1 / sqrt(impratio)
        opt = opt.replace(_impl=opt._impl.replace(impratio_invsqrt=jax.lax.rsqrt(impratio)))
    return model.replace(geom_friction=friction, geom_solref=solref, opt=opt)
