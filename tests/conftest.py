"""Shared fixtures. Compiling MJX programs dominates the suite's time (about 10 s per jitted
env function on a 2-core CPU), so envs and their jitted reset/step are built once per session
and reused, and JAX's persistent compilation cache (.jax_cache/) lets a rerun skip most of it.

Slow learning tests are marked `slow` and skipped unless `--run-slow` is given.
"""

import os

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")  # quiet XLA's cache-loading notices

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update(
    "jax_compilation_cache_dir",
    os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), ".jax_cache"),
)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)

from envs import AliengoConfig, AliengoEnv  # noqa: E402


def pytest_addoption(parser):
    parser.addoption("--run-slow", action="store_true", help="also run tests marked slow")


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: learning tests that take minutes (--run-slow)")


def pytest_collection_modifyitems(config, items):
    if config.getoption("--run-slow"):
        return
    skip_slow = pytest.mark.skip(reason="slow; run with --run-slow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip_slow)


class JittedEnv:
    """An env with its reset and step jitted once (unbatched)."""

    def __init__(self, env):
        self.env = env
        self.reset = jax.jit(env.reset)
        self.step = jax.jit(env.step)


@pytest.fixture(scope="session")
def nominal():
    """Aliengo without randomisation or observation noise."""
    return JittedEnv(AliengoEnv(AliengoConfig(randomise=False, obs_noise=0.0)))


@pytest.fixture(scope="session")
def randomised():
    """Aliengo with the default config: Table 3 randomisation and observation noise on."""
    return JittedEnv(AliengoEnv(AliengoConfig()))
