"""Raw Aliengo env throughput: jit(vmap(env.step)) with random actions and random 100 N forces.

Prints env (control) steps/s and physics steps/s per batch size, with compile time apart, and
beside them bare `mjx.step` on the same model (same batch, same contacts, constant ctrl) as the
reference: the ratio is what the env's PD loop, rewards, observations and randomisation cost.
Each figure is the median of --repeats timed calls of a `lax.scan` of --unroll steps.

    python benchmarks/env_throughput.py --batch-sizes 1 32 128 512
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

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


def measure(env, batch_size: int, unroll: int, repeats: int) -> dict:
    def one_step(state, rng):
        k_action, k_force = jax.random.split(rng)
        action = jax.random.uniform(k_action, (batch_size, env.action_size), minval=-1, maxval=1)
        force = disturbance.uniform_force(k_force, env.config.max_force, (batch_size,))
        state.info["disturbance"] = force
        return jax.vmap(env.step)(state, action), None

    def rollout(state, rng):
        return jax.lax.scan(one_step, state, jax.random.split(rng, unroll))[0]

    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), batch_size))
    compile_s, seconds = timed(rollout, state, repeats)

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


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 32, 128, 512])
    parser.add_argument("--unroll", type=int, default=50, help="env steps per timed call")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    env = AliengoEnv(AliengoConfig())
    print("| batch | env steps/s | physics steps/s | bare mjx.step steps/s | env / bare "
          "| compile (s) |")
    print("| ---: | ---: | ---: | ---: | ---: | ---: |")
    for b in args.batch_sizes:
        r = measure(env, b, args.unroll, args.repeats)
        ratio = r["physics_steps_per_s"] / r["bare_physics_steps_per_s"]
        print(f"| {r['batch']} | {r['env_steps_per_s']:,.0f} | {r['physics_steps_per_s']:,.0f} "
              f"| {r['bare_physics_steps_per_s']:,.0f} | {ratio:.2f} | {r['compile_s']:.1f} |",
              flush=True)


if __name__ == "__main__":
    main()
