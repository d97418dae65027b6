"""What the training, attack and evaluation scripts share: robot envs, terrains, reward terms,
domain randomisation and the external-force interface (see envs/disturbance.py)."""

import contextlib
import io

# mujoco.mjx prints "Failed to import warp" on import when its GPU-only Warp backend is
# absent (always, on a CPU install); keep that out of every script's output.
with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx  # noqa: F401

from envs.a1_biped import A1BipedConfig, A1BipedEnv  # noqa: E402
from envs.aliengo import AliengoConfig, AliengoEnv  # noqa: E402
from envs.randomisation import RandomisationConfig  # noqa: E402

__all__ = ["A1BipedConfig", "A1BipedEnv", "AliengoConfig", "AliengoEnv", "RandomisationConfig"]
