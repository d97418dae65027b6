"""The Aliengo model against docs/robots.md, "Aliengo"."""

import jax
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from envs.aliengo import DEFAULT_JOINT_POS, JOINT_NAMES, LEGS, SCENE_XML


@pytest.fixture(scope="module")
def model():
    return mujoco.MjModel.from_xml_path(SCENE_XML)


def test_total_mass_matches_the_sheet(model):
    # trunk 11.041 + 4 legs x (hip 1.993 + thigh 0.639 + calf 0.207 + foot 0.06)
    assert model.body_subtreemass[model.body("trunk").id] == pytest.approx(22.637, abs=1e-6)


def test_link_lengths_and_offsets(model):
    for leg in LEGS:
        front = 1 if leg[0] == "F" else -1
        left = 1 if leg[1] == "L" else -1
        np.testing.assert_allclose(model.body(f"{leg}_hip").pos, [0.2407 * front, 0.051 * left, 0])
        np.testing.assert_allclose(model.body(f"{leg}_thigh").pos, [0, 0.083 * left, 0])
        np.testing.assert_allclose(model.body(f"{leg}_calf").pos, [0, 0, -0.25])  # thigh length
        np.testing.assert_allclose(model.body(f"{leg}_foot").pos, [0, 0, -0.25])  # calf length
        assert model.geom(f"{leg}_foot").size[0] == pytest.approx(0.0265)


def test_joint_ranges_and_torque_limits(model):
    expected = {
        "hip": ((-1.2217, 1.2217), 35.278),
        "thigh": ((-2.094, 4.189), 35.278),
        "calf": ((-2.775, -0.646), 44.4),
    }
    assert model.nu == 12
    for i, name in enumerate(JOINT_NAMES):
        (lo, hi), torque = expected[name.split("_")[1]]
        joint = model.joint(name)
        assert joint.limited[0]
        np.testing.assert_allclose(joint.range, [lo, hi])
        assert model.actuator_trnid[i, 0] == joint.id
        np.testing.assert_allclose(model.actuator_ctrlrange[i], [-torque, torque])


def test_only_feet_collide_with_the_hfield_floor(model):
    floor = model.geom("floor")
    assert floor.type[0] == mujoco.mjtGeom.mjGEOM_HFIELD
    colliding = {
        model.geom(i).name
        for i in range(model.ngeom)
        if model.geom_contype[i] or model.geom_conaffinity[i]
    }
    assert colliding == {"floor"} | {f"{leg}_foot" for leg in LEGS}


def test_mjx_loads_the_model_and_steps_it(model):
    mx = mjx.put_model(model)
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
    np.testing.assert_allclose(data.qpos[7:], DEFAULT_JOINT_POS)
    data.qpos[2] = 1.0
    dx = jax.jit(mjx.step)(mx, mjx.put_data(model, data))
    assert float(dx.qvel[2]) == pytest.approx(-9.81 * model.opt.timestep, rel=1e-3)  # free fall
