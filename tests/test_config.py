"""Bad configuration values fail when the config is built, naming the field."""

import pytest

from envs import AliengoConfig


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"terrain": "moon"}, "terrain"),
        ({"terrain": "stairs_up", "terrain_difficulty": 1.5}, "terrain_difficulty"),
        ({"max_force": -1.0}, "max_force"),
        ({"lin_vel_x": (1.0, -1.0)}, "lin_vel_x"),
        ({"lin_vel_y": (0.5, 0.0)}, "lin_vel_y"),
        ({"ang_vel_yaw": (2.0, 1.0)}, "ang_vel_yaw"),
        ({"fixed_command": (1.0, 0.0)}, "fixed_command"),
        ({"episode_length_s": 0.0}, "episode_length_s"),
        ({"obs_noise": -0.1}, "obs_noise"),
        ({"history_length": 0}, "history_length"),
    ],
)
def test_bad_values_raise_a_clear_error(kwargs, field):
    with pytest.raises(ValueError, match=field):
        AliengoConfig(**kwargs)


def test_defaults_are_valid_and_the_control_rate_is_50_hz():
    config = AliengoConfig()
    assert config.dt == pytest.approx(0.02)
    assert config.max_force == 100.0
