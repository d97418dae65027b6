"""The external-force interface shared by every disturber, curriculum and evaluation protocol.

Contract (both robots):
  * Before `env.step(state, action)`, put the force for the coming control step in
    `state.info["disturbance"]`: a (3,) array, newtons, world frame.
  * The env clips its norm to `config.max_force`, applies it at the trunk's centre of mass
    for every physics substep of that control step (MuJoCo's `xfrc_applied`, which acts at
    the body's centre of mass in world coordinates), writes the clipped force back into
    `info["disturbance"]` and shows it in the privileged observation.
  * The force persists: if nobody writes the field, the last force is applied again.
    Reset sets it to zero.

The samplers below are the non-learned disturbances of the paper: uniform (Section 5.1 and the
appendix's Baseline), and the curriculum whose upper bound grows with training.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def clip_force_norm(force: jnp.ndarray, max_force: float) -> jnp.ndarray:
    """Scale force (..., 3) down so that its norm is at most max_force (N); keep direction."""
    norm = jnp.linalg.norm(force, axis=-1, keepdims=True)
    scale = jnp.minimum(1.0, max_force / jnp.maximum(norm, 1e-9))
    return force * scale


def apply_body_force(xfrc_applied: jnp.ndarray, body_id: int, force: jnp.ndarray) -> jnp.ndarray:
    """xfrc_applied (nbody, 6) with `force` (3,) N as the only wrench, on body_id, no torque."""
    return jnp.zeros_like(xfrc_applied).at[body_id, :3].set(force)


def random_direction(rng: jax.Array, shape: tuple = ()) -> jnp.ndarray:
    """Unit vectors (*shape, 3), uniform on the sphere."""
    v = jax.random.normal(rng, shape + (3,))
    return v / jnp.maximum(jnp.linalg.norm(v, axis=-1, keepdims=True), 1e-9)


def uniform_force(rng: jax.Array, max_force: jnp.ndarray, shape: tuple = ()) -> jnp.ndarray:
    """Forces (*shape, 3): magnitude uniform in [0, max_force] N, direction uniform on the sphere."""
    k_mag, k_dir = jax.random.split(rng)
    magnitude = jax.random.uniform(k_mag, shape + (1,)) * max_force
    return magnitude * random_direction(k_dir, shape)


def push_and_noise(disturber_sample, log_std, max_force):
    """A learned disturber's force split into (deliberate push, exploration noise), N: the root
    mean square norm of its mean force over a rollout (E||sample||^2 = ||mean||^2 + sum sigma^2,
    the norm clip ignored) and its Gaussian's mean std. disturber_sample: (..., 3) in units of
    max_force; log_std: (3,). The logged force_N mixes the two (docs/design.md, "What the eta
    average does")."""
    sigma2 = jnp.sum(jnp.exp(2.0 * log_std))
    mean_square = jnp.mean(jnp.sum(jnp.square(disturber_sample), axis=-1))
    return (jnp.sqrt(jnp.maximum(0.0, mean_square - sigma2)) * max_force,
            jnp.mean(jnp.exp(log_std)) * max_force)
