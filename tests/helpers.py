"""Small helpers for tests: editing states, reading MuJoCo quantities natively."""

import jax.numpy as jnp
import mujoco
import numpy as np


def with_info(state, **updates):
    info = dict(state.info)
    info.update(updates)
    return state.replace(info=info)


def with_qpos(state, qpos, qvel=None):
    data = state.pipeline_state
    qvel = jnp.zeros_like(data.qvel) if qvel is None else qvel
    return state.replace(pipeline_state=data.replace(qpos=jnp.asarray(qpos), qvel=qvel))


def centre_of_mass(mj_model, qpos) -> np.ndarray:
    """Whole-robot centre of mass (world, m) for a configuration, with native MuJoCo."""
    data = mujoco.MjData(mj_model)
    data.qpos[:] = np.asarray(qpos)
    mujoco.mj_fwdPosition(mj_model, data)
    return data.subtree_com[mj_model.body("trunk").id].copy()


def body_rotation(qpos) -> np.ndarray:
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, np.asarray(qpos[3:7], np.float64))
    return rot.reshape(3, 3)
