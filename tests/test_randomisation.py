"""Domain randomisation: Table 3 ranges, per-env differences, and that the physics follows."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from envs import RandomisationConfig, randomisation
from envs.aliengo import DEFAULT_JOINT_POS, KD_NOMINAL, KP_NOMINAL
from tests.helpers import with_info

TABLE_3 = {
    "friction": (0.2, 2.75),
    "restitution": (0.0, 1.0),
    "kp_factor": (0.8, 1.2),
    "kd_factor": (0.8, 1.2),
}


@pytest.fixture(scope="module")
def batch_reset(randomised):
    states = jax.jit(jax.vmap(randomised.env.reset))(jax.random.split(jax.random.PRNGKey(0), 256))
    return states


def test_samples_stay_in_table_3_ranges_and_differ_between_envs(batch_reset):
    params = batch_reset.info["randomisation"]
    for name, (lo, hi) in TABLE_3.items():
        values = np.asarray(params[name])
        assert values.min() >= lo and values.max() <= hi, name
        assert values.std() > 0.2 * (hi - lo) / np.sqrt(12), name  # spread like a uniform
    strength = np.asarray(params["motor_strength"])
    assert strength.shape == (256, 12) and strength.min() >= 0.9 and strength.max() <= 1.1
    delay = np.asarray(params["delay_substeps"])
    assert set(np.unique(delay)) == {0, 1, 2, 3, 4}
    assert KP_NOMINAL == 40.0 and KD_NOMINAL == 2.0  # Table 3's multipliers apply to these


def test_initial_joint_positions_are_half_to_one_and_a_half_times_nominal(batch_reset):
    q0 = np.asarray(batch_reset.pipeline_state.qpos[:, 7:])
    nonzero = DEFAULT_JOINT_POS != 0
    ratio = q0[:, nonzero] / DEFAULT_JOINT_POS[nonzero]
    # calf joints are clipped to their range (-2.775, -0.646), which cuts x1.5 of -1.5 rad
    assert ratio.min() >= 0.5 - 1e-6 and ratio.max() <= 1.5 + 1e-6
    assert ratio.std() > 0.2
    np.testing.assert_array_equal(q0[:, ~nonzero], 0.0)  # hips are nominally 0


def test_config_rejects_reversed_ranges():
    with pytest.raises(ValueError, match="friction"):
        RandomisationConfig(friction=(2.0, 1.0))
    with pytest.raises(ValueError, match="restitution"):
        RandomisationConfig(restitution=(0.0, 1.5))


def test_friction_is_applied_to_the_floor_contact(nominal):
    """A 60 N sideways push slides the feet of a robot on ice far more than on rubber."""
    env = nominal.env
    state = nominal.reset(jax.random.PRNGKey(0))
    for _ in range(25):  # settle
        state = nominal.step(state, jnp.zeros(12))

    def foot_slide(friction):
        params = dict(state.info["randomisation"], friction=jnp.float32(friction))
        s = with_info(state, randomisation=params, disturbance=jnp.array([0.0, 60.0, 0.0]))
        y0 = np.asarray(s.pipeline_state.geom_xpos[env.foot_geom_ids, 1])
        for _ in range(25):  # 0.5 s
            s = nominal.step(s, jnp.zeros(12))
        return float(np.mean(np.asarray(s.pipeline_state.geom_xpos[env.foot_geom_ids, 1]) - y0))

    def coefficient(contact_friction):  # the sampled value whose contact has this friction
        return 2.0 * contact_friction - randomisation.TERRAIN_FRICTION

    # 60 N > mu m g = 11 N on ice (mu 0.05); far below 444 N on rubber (mu 2)
    slide_ice, slide_rubber = foot_slide(coefficient(0.05)), foot_slide(coefficient(2.0))
    assert slide_ice > 0.15  # m in 0.5 s
    assert slide_ice > 3 * abs(slide_rubber)


def test_the_floor_gets_the_average_of_the_sampled_and_the_terrain_coefficients(nominal):
    """As PhysX combines the robot's randomised coefficients with legged_gym's terrain (friction
    1, restitution 0): Table 3's ranges act as friction 0.6-1.875 and a bounce of 0-0.5."""
    env = nominal.env
    for sampled, contact in [((0.2, 0.0), (0.6, 0.0)), ((2.75, 1.0), (1.875, 0.5)),
                             ((1.0, 0.4), (1.0, 0.2))]:
        params = {"friction": jnp.float32(sampled[0]), "restitution": jnp.float32(sampled[1])}
        model = randomisation.apply_to_model(env.mjx_model, params, env.floor_geom_id)
        assert float(model.geom_friction[env.floor_geom_id, 0]) == pytest.approx(contact[0])
        np.testing.assert_allclose(model.geom_solref[env.floor_geom_id],
                                   randomisation.restitution_to_solref(jnp.float32(contact[1])))
        assert float(model.opt.impratio) == pytest.approx(
            float(randomisation.pyramidal_impratio(jnp.float32(contact[0]))))


@pytest.mark.parametrize("friction", [0.2, 2.75])
def test_feet_rest_on_the_floor_at_both_ends_of_the_friction_range(nominal, friction):
    """Pyramidal cones soften the normal contact with mu^2; the per-episode impratio keeps
    the feet on the floor at the range's top (contact friction 1.875; uncompensated, at 2.5,
    they sank about 20 cm and it fell)."""
    env = nominal.env
    state = nominal.reset(jax.random.PRNGKey(0))
    state = with_info(state, randomisation=dict(state.info["randomisation"],
                                                friction=jnp.float32(friction)))
    for _ in range(50):
        state = nominal.step(state, jnp.zeros(12))
    feet_z = np.asarray(state.pipeline_state.geom_xpos[env.foot_geom_ids, 2])
    np.testing.assert_allclose(feet_z, env.foot_radius, atol=0.005)
    assert float(state.pipeline_state.qpos[2]) == pytest.approx(0.33, abs=0.015)
    assert float(randomisation.pyramidal_impratio(jnp.float32(1.0))) == 1.0


BOUNCE_XML = """
<mujoco>
  <option timestep="0.005" integrator="implicitfast" cone="pyramidal" iterations="4"
          ls_iterations="8"/>
  <asset><hfield name="h" nrow="3" ncol="3" size="5 5 1 0.5"/></asset>
  <worldbody>
    <geom name="floor" type="hfield" hfield="h" priority="1"/>
    <body><freejoint/><geom type="sphere" size="0.0265" mass="0.3"/></body>
  </worldbody>
</mujoco>
"""


@pytest.mark.parametrize("restitution", [0.0, 0.2, 0.5, 0.8, 1.0])
def test_restitution_sets_the_bounce_of_a_dropped_foot(restitution):
    model = mujoco.MjModel.from_xml_string(BOUNCE_XML)
    model.geom_solref[0] = np.asarray(randomisation.restitution_to_solref(jnp.float32(restitution)))
    data = mujoco.MjData(model)
    data.qpos[2] = 0.0265 + 0.001
    data.qvel[2] = -1.0
    rebound = 0.0
    for _ in range(100):
        mujoco.mj_step(model, data)
        rebound = max(rebound, data.qvel[2])
    expected = max(restitution, float(randomisation.RESTITUTION_TABLE[-1, 1]))
    assert rebound / 1.0 == pytest.approx(expected, abs=0.03)
