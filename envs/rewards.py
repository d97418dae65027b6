"""Reward terms as pure functions, one per row of the paper's reward tables.

Each returns the raw term (before its scale). The envs multiply by the table's scale and by the
control dt, as legged_gym does, and sum. Kept free of env state so tests can check each one
against a hand computation.
"""

from __future__ import annotations

import jax.numpy as jnp

SIGMA_TRACK = 0.25  # not given in the paper; legged_gym's tracking_sigma


def tracking_lin_vel(lin_vel_xy: jnp.ndarray, command_xy: jnp.ndarray, sigma=SIGMA_TRACK):
    """exp(-||v_xy - v_xy^cmd||^2 / sigma): base-frame planar velocity vs. command."""
    return jnp.exp(-jnp.sum(jnp.square(lin_vel_xy - command_xy), axis=-1) / sigma)


def tracking_ang_vel(yaw_rate: jnp.ndarray, command_yaw_rate: jnp.ndarray, sigma=SIGMA_TRACK):
    """exp(-(omega_z - omega_z^cmd)^2 / sigma)."""
    return jnp.exp(-jnp.square(yaw_rate - command_yaw_rate) / sigma)


def lin_vel_z(lin_vel_z_body: jnp.ndarray):
    """v_z^2."""
    return jnp.square(lin_vel_z_body)


def ang_vel_xy(ang_vel_xy_body: jnp.ndarray):
    """||omega_xy||^2."""
    return jnp.sum(jnp.square(ang_vel_xy_body), axis=-1)


def joint_power(torque: jnp.ndarray, joint_vel: jnp.ndarray):
    """sum |tau| |qdot|."""
    return jnp.sum(jnp.abs(torque) * jnp.abs(joint_vel), axis=-1)


def joint_power_distribution(torque: jnp.ndarray, joint_vel: jnp.ndarray):
    """Var[|tau| |qdot|] over the joints (population variance)."""
    return jnp.var(jnp.abs(torque) * jnp.abs(joint_vel), axis=-1)


def joint_acc(joint_acc_: jnp.ndarray):
    """||qddot||^2."""
    return jnp.sum(jnp.square(joint_acc_), axis=-1)


def action_rate(action: jnp.ndarray, last_action: jnp.ndarray):
    """||a_t - a_{t-1}||^2."""
    return jnp.sum(jnp.square(action - last_action), axis=-1)


def smoothness(action: jnp.ndarray, last_action: jnp.ndarray, last_last_action: jnp.ndarray):
    """||a_t - 2 a_{t-1} + a_{t-2}||^2."""
    return jnp.sum(jnp.square(action - 2.0 * last_action + last_last_action), axis=-1)


def outside_limits(value: jnp.ndarray, lower: jnp.ndarray, upper: jnp.ndarray):
    """sum over joints of 1[value not in (lower, upper)]: the joint position, velocity and
    torque limit terms."""
    outside = (value <= lower) | (value >= upper)
    return jnp.sum(outside.astype(jnp.float32), axis=-1)


def orientation(projected_gravity_xy: jnp.ndarray):
    """||g_xy||^2, gravity in the base frame."""
    return jnp.sum(jnp.square(projected_gravity_xy), axis=-1)


def base_height(height: jnp.ndarray, target: float):
    """(h - h_target)^2, h measured from the ground under the base."""
    return jnp.square(height - target)


# ---------------------------------------------------------------- Table 1 (A1 biped) terms


def joint_vel(joint_vel_: jnp.ndarray):
    """||qdot||^2."""
    return jnp.sum(jnp.square(joint_vel_), axis=-1)


def orientation_alignment(v_f: jnp.ndarray, v_star: jnp.ndarray):
    """r_ori = (0.5 cos_sim(v_f, v*) + 0.5)^2, in [0, 1]; 1 when the body x-axis v_f points
    along v*. The paper's literal form is (0.5 cos(v_f . v*) + 0.5)^2, which peaks when v_f is
    perpendicular to v*; its text says cosine similarity (docs/paper-readings.md)."""
    cos_sim = jnp.sum(v_f * v_star, axis=-1) / (
        jnp.linalg.norm(v_f, axis=-1) * jnp.linalg.norm(v_star, axis=-1) + 1e-9)
    return jnp.square(0.5 * cos_sim + 0.5)


def root_height(height: jnp.ndarray, cap: float):
    """min(h, cap). The paper's literal min(e^h, 0.55) is 0.55 for every h > -0.6 m, a constant
    (docs/paper-readings.md)."""
    return jnp.minimum(height, cap)


def contact_fraction(contacts: jnp.ndarray):
    """sum_{j in set} j^contact / |set|: the collision and extra collision terms; contacts is
    (..., |set|) of 0/1."""
    return jnp.mean(contacts, axis=-1)


def no_contact(contacts: jnp.ndarray):
    """1[sum_f f^contact == 0]: the front feet contact term, 1 when none of these touches."""
    return (jnp.sum(contacts, axis=-1) == 0).astype(jnp.float32)
