"""What the training, attack and evaluation scripts share: robot envs, terrains, reward terms,
domain randomisation and the external-force interface (see envs/disturbance.py)."""

from envs.aliengo import AliengoConfig, AliengoEnv
from envs.randomisation import RandomisationConfig

__all__ = ["AliengoConfig", "AliengoEnv", "RandomisationConfig"]
