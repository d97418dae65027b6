"""Raw Aliengo env throughput: jit(vmap(env.step)) with random actions and random 100 N forces.

Prints env (control) steps/s and physics steps/s per batch size, with compile time apart, and
beside them bare `mjx.step` on the same model (same batch, same contacts, constant ctrl) as the
reference: the ratio is what the env's PD loop, rewards, observations and randomisation cost.
Each figure is the median of --repeats timed calls of a `lax.scan` of --unroll steps.

    python benchmarks/env_throughput.py --batch-sizes 1 32 128 512
    python benchmarks/env_throughput.py --batch-sizes 128 --terrains flat curriculum

With several --terrains, each batch size runs every terrain in turn (same process) and the
last table gives each terrain's env steps/s as a ratio to the first's.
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
from run_utils import UserError, check_bounds  # noqa: E402


@dataclasses.dataclass
class Args:
    """Raw Aliengo env throughput: jit(vmap(env.step)) with random actions and random 100 N
    forces, beside bare mjx.step on the same model."""

    batch_sizes: tuple[int, ...] = (1, 32, 128, 512)
    """numbers of envs stepped together (one table row each)"""
    unroll: int = 50
    """env steps per timed call"""
    repeats: int = 5
    """timed calls per figure (median taken)"""
    terrains: tuple[str, ...] = ("flat",)
    """AliengoConfig.terrain values, e.g. flat curriculum; each batch size runs each in turn"""


def validate(args: Args) -> Args:
    """Every bad flag as one readable error, before any env is built; the terrains' names last
    (they import JAX)."""
    if not args.batch_sizes or min(args.batch_sizes) < 1:
        raise UserError(f"--batch-sizes: give one or more sizes >= 1, got {args.batch_sizes}")
    check_bounds(args, ("unroll", "repeats"), 1)
    if not args.terrains:
        raise UserError("--terrains: give one or more terrains")
    from envs.terrain import TERRAIN_NAMES

    for name in args.terrains:
        run_utils.check_choice(name, TERRAIN_NAMES, "terrains", "terrain")
    return args


if __name__ == "__main__":  # a mistaken flag is answered before the heavy imports below
    if code := run_utils.run_cli(validate, Args):  # (cli() parses them again: milliseconds)
        sys.exit(code)

import jax  # noqa: E402

from envs import AliengoConfig, AliengoEnv, disturbance  # noqa: E402
from envs.aliengo import mjx  # noqa: E402  (imported quietly by envs)


def timed(fn, state, repeats: int):
    """(compile seconds, median seconds per call) of jitted fn(state, rng) -> state."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(state, jax.random.PRNGKey(1)).compile()
    compile_s = time.perf_counter() - t0
    state = jax.block_until_ready(compiled(state, jax.random.PRNGKey(1)))  # warm-up
    times = []
    for i in range(repeats):
        t0 = time.perf_counter()
        state = jax.block_until_ready(compiled(state, jax.random.PRNGKey(2 + i)))
        times.append(time.perf_counter() - t0)
    return compile_s, statistics.median(times)


def timed_rollout(env, batch_size: int, unroll: int, repeats: int):
    """(compile s, median s per call) of unroll vmapped env steps with random actions in
    [-1, 1] and random forces up to the env's max force."""
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), batch_size))

    def one_step(state, rng):
        k_action, k_force = jax.random.split(rng)
        action = jax.random.uniform(k_action, (batch_size, env.action_size), minval=-1, maxval=1)
        force = disturbance.uniform_force(k_force, env.config.max_force, (batch_size,))
        state.info["disturbance"] = force
        return jax.vmap(env.step)(state, action), None

    def rollout(state, rng):
        return jax.lax.scan(one_step, state, jax.random.split(rng, unroll))[0]

    return timed(rollout, state, repeats), state


def measure(env, batch_size: int, unroll: int, repeats: int) -> dict:
    (compile_s, seconds), state = timed_rollout(env, batch_size, unroll, repeats)

    # Reference: bare physics from the same standing states, holding their torques.
    physics_steps = unroll * env.config.decimation

    def bare_physics(data, rng):
        def one(d, _):
            return jax.vmap(lambda x: mjx.step(env.mjx_model, x))(d), None
        return jax.lax.scan(one, data, None, length=physics_steps)[0]

    _, bare_seconds = timed(bare_physics, state.pipeline_state, repeats)
    env_steps_per_s = batch_size * unroll / seconds
    return {
        "batch": batch_size,
        "env_steps_per_s": env_steps_per_s,
        "physics_steps_per_s": env_steps_per_s * env.config.decimation,
        "bare_physics_steps_per_s": batch_size * physics_steps / bare_seconds,
        "compile_s": compile_s,
    }


def make_env(terrain: str) -> AliengoEnv:
    """The default env on one terrain."""
    return AliengoEnv(AliengoConfig(terrain=terrain))


def main(args: Args):
    args = validate(args)
    terrains = list(dict.fromkeys(args.terrains))
    envs = {name: make_env(name) for name in terrains}
    print("| terrain | batch | env steps/s | physics steps/s | bare mjx.step steps/s "
          "| env / bare | compile (s) |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    results = {}
    for b in args.batch_sizes:
        for name, env in envs.items():
            r = results[name, b] = measure(env, b, args.unroll, args.repeats)
            ratio = r["physics_steps_per_s"] / r["bare_physics_steps_per_s"]
            print(f"| {name} | {r['batch']} | {r['env_steps_per_s']:,.0f} "
                  f"| {r['physics_steps_per_s']:,.0f} | {r['bare_physics_steps_per_s']:,.0f} "
                  f"| {ratio:.2f} | {r['compile_s']:.1f} |", flush=True)
    if len(envs) > 1:
        first = terrains[0]
        print(f"\n| batch | " + " | ".join(f"{name} / {first}" for name in terrains[1:])
              + " |")
        print("| ---: |" + " ---: |" * (len(envs) - 1))
        for b in args.batch_sizes:
            ratios = [results[name, b]["env_steps_per_s"] / results[first, b]["env_steps_per_s"]
                      for name in terrains[1:]]
            print(f"| {b} | " + " | ".join(f"{x:.2f}" for x in ratios) + " |")


def cli(argv: Optional[list[str]] = None) -> int:
    """The command line: argv (default sys.argv[1:]) -> exit code, 0, or 2 after one stderr
    line `error: ...` (tyro's own parse errors keep its format)."""
    return run_utils.run_cli(main, Args, argv)


if __name__ == "__main__":
    sys.exit(cli())
