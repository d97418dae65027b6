"""A1 biped env throughput, and what each extra colliding geom would cost.

jit(vmap(env.step)) with random actions and random forces up to 50 N, from the env's reset
(on four legs), for the model as shipped and for variants where more of its primitive geoms
collide with the floor (each hfield pair adds 4 contact slots to every MJX step, whether or
not it touches). The numbers are in the header of envs/assets/a1.xml. Each figure is the
median of --repeats timed calls of a `lax.scan` of --unroll steps; the shipped model is timed
first and last, as runs on a shared machine drift.

    python benchmarks/a1_env_throughput.py --batch 128
"""

from __future__ import annotations

import dataclasses
import os
import statistics
import sys
import time
from typing import Optional

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import run_utils  # noqa: E402
from run_utils import check_bounds  # noqa: E402


@dataclasses.dataclass
class Args:
    """A1 biped env throughput, and what each extra colliding geom would cost."""

    batch: int = 128
    """number of envs stepped together"""
    unroll: int = 25
    """env steps per timed call"""
    repeats: int = 3
    """timed calls per model (median taken)"""


def validate(args: Args) -> Args:
    """Every bad flag as one readable error, before any env is built."""
    check_bounds(args, ("batch", "unroll", "repeats"), 1)
    return args


if __name__ == "__main__":  # a mistaken flag is answered before the heavy imports below
    if code := run_utils.run_cli(validate, Args):  # (cli() parses them again: milliseconds)
        sys.exit(code)

import jax  # noqa: E402
import mujoco  # noqa: E402

from envs import a1_biped, disturbance  # noqa: E402

LEGS = a1_biped.LEGS
# Extra colliding geoms per variant (the feet always collide).
VARIANTS = {
    "shipped": (),
    "+ trunk box": ("trunk",),
    "+ front thigh and calf capsules": tuple(f"{leg}_{p}" for leg in ("FR", "FL")
                                             for p in ("thigh", "calf")),
    "+ 4 calf capsules": tuple(f"{leg}_calf" for leg in LEGS),
    "+ trunk, 4 thighs, 4 calves": ("trunk",) + tuple(f"{leg}_{p}" for leg in LEGS
                                                      for p in ("thigh", "calf")),
}


def make_env(extra_geoms: tuple[str, ...]) -> a1_biped.A1BipedEnv:
    """The default env with `extra_geoms` colliding with the floor like the feet do."""
    original = a1_biped.load_model

    def load_model(config, heightfield):
        model = original(config, heightfield)
        for name in extra_geoms:
            g = model.geom(name).id
            model.geom_contype[g], model.geom_conaffinity[g] = 0, 1
            model.geom_condim[g] = 3
        return model

    a1_biped.load_model = load_model
    try:
        return a1_biped.A1BipedEnv(a1_biped.A1BipedConfig())
    finally:
        a1_biped.load_model = original


def measure(env, batch: int, unroll: int, repeats: int) -> tuple[float, float, int]:
    """(env steps/s, compile s, contact slots)."""
    def one_step(state, rng):
        k_action, k_force = jax.random.split(rng)
        action = jax.random.uniform(k_action, (batch, 12), minval=-1, maxval=1)
        state.info["disturbance"] = disturbance.uniform_force(k_force, 50.0, (batch,))
        return jax.vmap(env.step)(state, action), None

    def rollout(state, rng):
        return jax.lax.scan(one_step, state, jax.random.split(rng, unroll))[0]

    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), batch))
    t0 = time.perf_counter()
    compiled = jax.jit(rollout).lower(state, jax.random.PRNGKey(1)).compile()
    compile_s = time.perf_counter() - t0
    state = jax.block_until_ready(compiled(state, jax.random.PRNGKey(1)))
    times = []
    for i in range(repeats):
        t0 = time.perf_counter()
        state = jax.block_until_ready(compiled(state, jax.random.PRNGKey(2 + i)))
        times.append(time.perf_counter() - t0)
    ncon = int(state.pipeline_state._impl.contact.dist.shape[-1])
    return batch * unroll / statistics.median(times), compile_s, ncon


def main(args: Args):
    args = validate(args)
    print(f"batch {args.batch}, mujoco {mujoco.__version__}, jax {jax.__version__}")
    print("| colliding geoms | contact slots | env steps/s | compile (s) |")
    print("| --- | ---: | ---: | ---: |")
    for name, geoms in list(VARIANTS.items()) + [("shipped (again)", ())]:
        rate, compile_s, ncon = measure(make_env(geoms), args.batch, args.unroll, args.repeats)
        print(f"| feet {name} | {ncon} | {rate:,.0f} | {compile_s:.1f} |", flush=True)


def cli(argv: Optional[list[str]] = None) -> int:
    """The command line: argv (default sys.argv[1:]) -> exit code, 0, or 2 after one stderr
    line `error: ...` (tyro's own parse errors keep its format)."""
    return run_utils.run_cli(main, Args, argv)


if __name__ == "__main__":
    sys.exit(cli())
