"""The test suite. Most of its time is XLA compiling MJX programs on a 2-core CPU, and about
half of each compile is LLVM optimising the generated code. LLVM's level 1 instead of XLA's
default 2 (`--xla_backend_optimization_level=1`) cut a tiny `ours` run's XLA compile from 89 s
to 57 s here (2026-12-17), with its logged metrics equal to the default's within the golden
records' 1e-5 and no slower steps at 8 envs (level 0 compiled in 47 s but stepped 5x slower).
Over 30 attack iterations the numbers drift further (5e-5), so the golden records are made
with this flag too. Set here, before JAX is imported, it applies to pytest, to the scripts the
tests start as subprocesses (they inherit the environment) and to `python -m tests.golden`.
Training and benchmarks outside the tests keep XLA's default."""

import os

TEST_XLA_FLAGS = "--xla_backend_optimization_level=1"


def with_test_xla_flags(flags: str = "") -> str:
    """flags (an XLA_FLAGS value) with the suite's optimisation level added."""
    return flags if TEST_XLA_FLAGS in flags else f"{flags} {TEST_XLA_FLAGS}".strip()


os.environ["XLA_FLAGS"] = with_test_xla_flags(os.environ.get("XLA_FLAGS", ""))
