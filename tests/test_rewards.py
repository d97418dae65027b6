"""Each Table 2 term against a hand computation."""

import numpy as np
import pytest

from envs import rewards


def test_tracking_terms():
    # ||(0.5, 0.2) - (1.0, 0.0)||^2 = 0.25 + 0.04 = 0.29
    assert float(rewards.tracking_lin_vel(np.array([0.5, 0.2]), np.array([1.0, 0.0]))) == (
        pytest.approx(np.exp(-0.29 / 0.25)))
    assert float(rewards.tracking_lin_vel(np.array([1.0, 0.0]), np.array([1.0, 0.0]))) == 1.0
    assert float(rewards.tracking_ang_vel(0.3, -0.2)) == pytest.approx(np.exp(-0.25 / 0.25))


def test_velocity_penalties():
    assert float(rewards.lin_vel_z(-0.3)) == pytest.approx(0.09)
    assert float(rewards.ang_vel_xy(np.array([0.3, -0.4]))) == pytest.approx(0.25)


def test_joint_power_and_its_distribution():
    tau = np.array([1.0, -2.0, 3.0])
    qd = np.array([2.0, 1.0, -1.0])
    # |tau| |qd| = (2, 2, 3): sum 7, population variance 17/3 - 49/9 = 2/9
    assert float(rewards.joint_power(tau, qd)) == pytest.approx(7.0)
    assert float(rewards.joint_power_distribution(tau, qd)) == pytest.approx(2.0 / 9.0)


def test_acceleration_action_rate_and_smoothness():
    assert float(rewards.joint_acc(np.array([10.0, -20.0]))) == pytest.approx(500.0)
    a, a1, a2 = np.array([1.0, 0.0]), np.array([0.5, 0.5]), np.array([0.0, 2.0])
    assert float(rewards.action_rate(a, a1)) == pytest.approx(0.25 + 0.25)
    # a - 2 a1 + a2 = (0, 1)
    assert float(rewards.smoothness(a, a1, a2)) == pytest.approx(1.0)


def test_limit_indicator_counts_joints_outside_the_open_interval():
    values = np.array([-1.5, -1.0, 0.0, 1.9, 2.0, 3.0])
    # outside (-1, 2): -1.5, -1.0 (on the bound), 2.0 (on the bound), 3.0
    assert float(rewards.outside_limits(values, -1.0, 2.0)) == 4.0


def test_orientation_and_base_height():
    assert float(rewards.orientation(np.array([0.1, -0.2]))) == pytest.approx(0.05)
    assert float(rewards.base_height(0.30, 0.33)) == pytest.approx(0.0009)


# The paper's tables, typed in from the text (not read from the code they check). Starred terms
# are R_task; every other term is auxiliary.
PAPER_TABLE_2_ALIENGO = {  # Table 2, Unitree Aliengo locomotion
    "tracking_lin_vel": 1.0, "tracking_ang_vel": 0.5,  # starred
    "lin_vel_z": -2.0, "ang_vel_xy": -0.05, "joint_power": -2e-5,
    "joint_power_distribution": -1e-5, "joint_acc": -2.5e-7, "action_rate": -0.01,
    "smoothness": -0.01, "joint_pos_limits": -5.0, "joint_vel_limits": -5.0,
    "torque_limits": -5.0, "orientation": -0.2, "base_height": -1.0,
}
PAPER_TABLE_1_A1_BIPED = {  # Table 1, Unitree A1 standing (biped) task
    "tracking_lin_vel": 1.0, "tracking_ang_vel": 0.5,  # starred
    "joint_vel": -2e-4, "joint_acc": -2.5e-7, "action_rate": -0.01, "joint_pos_limits": -10.0,
    "joint_vel_limits": -10.0, "torque_limits": -10.0, "collision": -1.0,
    "extra_collision": -1.0, "front_feet_contact": 1.0, "orientation": 1.0, "root_height": 1.0,
}
STARRED = {"tracking_lin_vel", "tracking_ang_vel"}


@pytest.mark.parametrize("module, table", [
    ("envs.aliengo", PAPER_TABLE_2_ALIENGO), ("envs.a1_biped", PAPER_TABLE_1_A1_BIPED)],
    ids=["aliengo-table-2", "a1-biped-table-1"])
def test_reward_scales_are_the_papers_tables(module, table):
    import importlib

    env_module = importlib.import_module(module)
    assert env_module.REWARD_SCALES == table
    assert set(env_module.TASK_REWARD_SCALES) == STARRED
    assert env_module.R_TASK_MAX == 1.5  # the starred scales' sum: each term is at most 1
