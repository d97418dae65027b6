"""Throughput of hinf_ppo_aliengo.py's jitted training iteration (rollout + update).

Prints, per batch size and variant, the compile time of the first iteration and the env steps
per second of the following ones (median of --repeats), including the PPO update.

    python benchmarks/train_throughput.py --num-envs 64 256 --variants ours plain
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402

import hinf_ppo_aliengo as hp  # noqa: E402

VARIANTS = {  # name -> Args overrides
    "ours": {"disturber": "learned", "hinf_loss": True},
    "plain": {"disturber": "none", "hinf_loss": False},  # PPO alone, same script
}


def measure(num_envs: int, variant: str, rollout_length: int, repeats: int) -> dict:
    args = hp.validate(hp.Args(num_envs=num_envs, rollout_length=rollout_length,
                               run_name="benchmark", **VARIANTS[variant]))
    _, batched_env, networks, optimiser, disturber_optimiser = hp.make_training(args)
    ts = hp.init_train_state(args, batched_env, networks, optimiser, disturber_optimiser)
    train_step = hp.make_train_step(args, batched_env, networks, optimiser, disturber_optimiser)
    t0 = time.perf_counter()
    ts, metrics = jax.block_until_ready(train_step(ts))
    first_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        ts, metrics = jax.block_until_ready(train_step(ts))
        times.append(time.perf_counter() - t0)
    steps = num_envs * rollout_length
    return {"num_envs": num_envs, "variant": variant, "first_iteration_s": first_s,
            "iteration_s": statistics.median(times),
            "env_steps_per_s": steps / statistics.median(times)}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-envs", type=int, nargs="+", default=[64, 256])
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--rollout-length", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    print(f"rollout {args.rollout_length} steps, 5 epochs x 4 minibatches, MLPs [512, 256, 128]")
    print("| envs | variant | first iteration (compile + run, s) | iteration (s) | env steps/s |")
    print("| ---: | --- | ---: | ---: | ---: |")
    for num_envs in args.num_envs:
        for variant in args.variants:
            r = measure(num_envs, variant, args.rollout_length, args.repeats)
            print(f"| {num_envs} | {variant} | {r['first_iteration_s']:.1f} | "
                  f"{r['iteration_s']:.2f} | {r['env_steps_per_s']:,.0f} |", flush=True)


if __name__ == "__main__":
    main()
