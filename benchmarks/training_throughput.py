"""Training throughput against its references: the raw env, plain PPO and Brax's PPO.

Per batch size and repeat, four measurements, each in a fresh process (so that compile time and
peak memory are its own) and interleaved, so that the machine's noise falls on all of them:

  env    jit(vmap(env.step)) over the rollout, random actions and 0-100 N forces; no learning
  ours   one jitted iteration of hinf_ppo_aliengo.py, variant ours (learned disturber, H-inf
         loss): rollout, GAE for reward and cost, epochs x minibatches, dual and eta updates
  plain  the same script with --disturber none --no-hinf-loss (PPO alone)
  brax   brax.training.agents.ppo.train on the same env at the same sizes (benchmarks/brax_ppo.py)

All four step the same env (default AliengoEnv: randomisation and noise on; --terrain flat by
default) with the same num_envs x rollout_length env steps per iteration; ours, plain and brax
use 4 minibatches x 5 epochs and MLPs (512, 256, 128). Prints env steps/s (medians over the
repeats), first-iteration time (compile + one run), peak RSS, and the ratios of each repeat's
round (ours / env, ours / brax, ours / plain) with their medians.

    python benchmarks/training_throughput.py --num-envs 128 512 --rollout-length 20 --repeats 3
    python benchmarks/training_throughput.py ... --markdown benchmarks/training_table.md
    python benchmarks/training_throughput.py --breakdown --num-envs 512   # where ours spends it
"""

from __future__ import annotations

import argparse
import json
import os
import resource
from statistics import median
import subprocess
import sys
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
KINDS = ("env", "ours", "plain", "brax")
NUM_MINIBATCHES, UPDATE_EPOCHS = 4, 5


# ---------------------------------------------------------------------------------------------
# One measurement (runs in its own process: --child KIND NUM_ENVS)
# ---------------------------------------------------------------------------------------------


def measure_env(num_envs: int, rollout_length: int, iterations: int, terrain: str) -> dict:
    from benchmarks.env_throughput import timed_rollout
    from envs import AliengoConfig, AliengoEnv

    env = AliengoEnv(AliengoConfig(terrain=terrain))
    (compile_s, seconds), _ = timed_rollout(env, num_envs, rollout_length, iterations)
    return {"first_iteration_s": compile_s + seconds, "iteration_s": seconds}


def build_ours(num_envs: int, rollout_length: int, terrain: str, disturber: str = "learned",
               hinf_loss: bool = True):
    """hinf_ppo_aliengo.py's pieces at the benchmark's sizes, on one device: (args, batched
    env, networks, optimisers, initial train state, its sharding)."""
    import hinf_ppo_aliengo as hp
    import run_utils

    args = hp.validate(hp.Args(num_envs=num_envs, rollout_length=rollout_length,
                               num_minibatches=NUM_MINIBATCHES, update_epochs=UPDATE_EPOCHS,
                               terrain=terrain, disturber=disturber, hinf_loss=hinf_loss,
                               num_devices=1, run_name="benchmark"))
    _, batched_env, networks, optimisers = hp.make_training(args)
    ts, sharding = hp.init_train_state(args, batched_env, networks, optimisers,
                                       run_utils.make_mesh(1, num_envs))
    return args, batched_env, networks, optimisers, ts, sharding


def median_seconds(fn, iterations: int) -> float:
    """Median wall time of `iterations` calls of fn, each waited for."""
    import jax

    times = []
    for _ in range(iterations):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return median(times)


def measure_script(num_envs: int, rollout_length: int, iterations: int, terrain: str,
                   variant: str) -> dict:
    import jax

    import hinf_ppo_aliengo as hp

    disturber, hinf_loss = {"ours": ("learned", True), "plain": ("none", False)}[variant]
    args, batched_env, networks, optimisers, ts, sharding = build_ours(
        num_envs, rollout_length, terrain, disturber, hinf_loss)
    train_step = hp.make_train_step(args, batched_env, networks, optimisers, sharding)
    t0 = time.perf_counter()
    ts, _ = jax.block_until_ready(train_step(ts))
    first_s = time.perf_counter() - t0

    def step():  # the state is donated: each call continues from the last one's
        nonlocal ts
        ts, _ = train_step(ts)
        return ts

    return {"first_iteration_s": first_s, "iteration_s": median_seconds(step, iterations)}


def measure_brax(num_envs: int, rollout_length: int, iterations: int, terrain: str) -> dict:
    from benchmarks.brax_ppo import measure_brax_ppo

    result = measure_brax_ppo(num_envs, rollout_length, NUM_MINIBATCHES, UPDATE_EPOCHS,
                              iterations + 1, terrain=terrain)
    return {"first_iteration_s": result["first_iteration_s"],
            "iteration_s": result["iteration_s"]}


def measure_breakdown(num_envs: int, rollout_length: int, iterations: int, terrain: str) -> dict:
    """Ours, with its rollout and the rest of the iteration (advantages, the PPO epochs) jitted
    and timed apart."""
    import jax

    import hinf_ppo_aliengo as hp

    args, batched_env, networks, optimisers, ts, _ = build_ours(num_envs, rollout_length, terrain)
    rollout = jax.jit(lambda ts: hp.rollout(args, batched_env, networks, ts)[:2])
    update = jax.jit(lambda ts, tr: hp.update(args, networks, optimisers, ts,
                                              hp.training_batch(args, tr, ts.eta)[0])[0])
    ts, transitions = jax.block_until_ready(rollout(ts))
    jax.block_until_ready(update(ts, transitions))
    return {"rollout_s": median_seconds(lambda: rollout(ts), iterations),
            "update_s": median_seconds(lambda: update(ts, transitions), iterations)}


def child(kind: str, num_envs: int, rollout_length: int, iterations: int, terrain: str):
    sys.path.insert(0, REPO)
    if kind == "env":
        result = measure_env(num_envs, rollout_length, iterations, terrain)
    elif kind == "brax":
        result = measure_brax(num_envs, rollout_length, iterations, terrain)
    elif kind == "breakdown":
        result = measure_breakdown(num_envs, rollout_length, iterations, terrain)
    else:
        result = measure_script(num_envs, rollout_length, iterations, terrain, kind)
    if "iteration_s" in result:
        result["env_steps_per_s"] = num_envs * rollout_length / result["iteration_s"]
    result["peak_rss_gib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    print("RESULT " + json.dumps(result), flush=True)


# ---------------------------------------------------------------------------------------------
# The comparison: every kind in its own process, repeated, then medians and ratios
# ---------------------------------------------------------------------------------------------


def run_child(kind: str, num_envs: int, args) -> dict:
    env = {**os.environ, "TF_CPP_MIN_LOG_LEVEL": "3", "PYTHONPATH": REPO}
    env.pop("JAX_COMPILATION_CACHE_DIR", None)  # compile time is measured: no cache
    done = subprocess.run(
        [sys.executable, os.path.abspath(__file__), "--child", kind, str(num_envs),
         "--rollout-length", str(args.rollout_length), "--iterations", str(args.iterations),
         "--terrain", args.terrain],
        env=env, capture_output=True, text=True)
    lines = [x for x in done.stdout.splitlines() if x.startswith("RESULT ")]
    if done.returncode != 0 or not lines:
        raise RuntimeError(f"{kind} at {num_envs} envs failed:\n{done.stderr[-3000:]}")
    return json.loads(lines[-1][len("RESULT "):])


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-envs", type=int, nargs="+", default=[128, 512])
    parser.add_argument("--rollout-length", type=int, default=20)
    parser.add_argument("--iterations", type=int, default=3,
                        help="timed iterations after the first (median taken)")
    parser.add_argument("--repeats", type=int, default=3, help="rounds of all four kinds")
    parser.add_argument("--terrain", default="flat")
    parser.add_argument("--kinds", nargs="+", default=list(KINDS), choices=KINDS)
    parser.add_argument("--breakdown", action="store_true",
                        help="time ours' rollout and update apart instead")
    parser.add_argument("--markdown", help="also write the tables to this file")
    parser.add_argument("--child", nargs=2, metavar=("KIND", "NUM_ENVS"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args.child[0], int(args.child[1]), args.rollout_length, args.iterations,
              args.terrain)
        return

    lines = [f"rollout {args.rollout_length} steps, {NUM_MINIBATCHES} minibatches x "
             f"{UPDATE_EPOCHS} epochs, MLPs (512, 256, 128), terrain {args.terrain}, "
             f"{args.repeats} repeats, median of {args.iterations} timed iterations each", ""]
    print(lines[0], flush=True)
    if args.breakdown:
        lines += ["| envs | rollout (s) | update (s) | update share |",
                  "| ---: | ---: | ---: | ---: |"]
        for n in args.num_envs:
            rounds = [run_child("breakdown", n, args) for _ in range(args.repeats)]
            r, u = median([x["rollout_s"] for x in rounds]), median([x["update_s"] for x in rounds])
            lines.append(f"| {n} | {r:.2f} | {u:.2f} | {u / (r + u):.0%} |")
            print(lines[-1], flush=True)
    else:
        results = {}  # (kind, num_envs) -> list over repeats
        for repeat in range(args.repeats):
            for n in args.num_envs:
                for kind in args.kinds:
                    r = run_child(kind, n, args)
                    results.setdefault((kind, n), []).append(r)
                    print(f"repeat {repeat + 1} | {n} envs | {kind:5s} | "
                          f"{r['env_steps_per_s']:8,.0f} env steps/s | first iteration "
                          f"{r['first_iteration_s']:6.1f} s | peak RSS {r['peak_rss_gib']:.2f} GiB",
                          flush=True)
        lines += ["| envs | kind | env steps/s (median) | runs | first iteration, s (median) "
                  "| peak RSS, GiB (max) |", "| ---: | --- | ---: | --- | ---: | ---: |"]
        for n in args.num_envs:
            for kind in args.kinds:
                rs = results[kind, n]
                runs = ", ".join(f"{x['env_steps_per_s']:,.0f}" for x in rs)
                lines.append(f"| {n} | {kind} | {median([x['env_steps_per_s'] for x in rs]):,.0f} "
                             f"| {runs} | {median([x['first_iteration_s'] for x in rs]):.1f} "
                             f"| {max(x['peak_rss_gib'] for x in rs):.2f} |")
        pairs = [(a, b) for a, b in (("ours", "env"), ("ours", "brax"), ("ours", "plain"),
                                     ("plain", "env"), ("brax", "env"))
                 if a in args.kinds and b in args.kinds]
        lines += ["", "Ratios of env steps/s within each repeat's round; median (and each round):",
                  "", "| envs | " + " | ".join(f"{a} / {b}" for a, b in pairs) + " |",
                  "| ---: |" + " ---: |" * len(pairs)]
        for n in args.num_envs:
            cells = []
            for a, b in pairs:
                ratios = [x["env_steps_per_s"] / y["env_steps_per_s"]
                          for x, y in zip(results[a, n], results[b, n])]
                cells.append(f"**{median(ratios):.2f}** ({', '.join(f'{r:.2f}' for r in ratios)})")
            lines.append(f"| {n} | " + " | ".join(cells) + " |")
    print("\n".join(lines[1:]), flush=True)
    if args.markdown:
        with open(args.markdown, "w") as f:
            f.write(f"`python benchmarks/training_throughput.py {' '.join(sys.argv[1:])}`\n\n")
            f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
