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

On an unattended machine (benchmarks/gpu_check.sh): --child-timeout-s stops a measurement that
overruns, --keep-going reports a failed one and goes on with the rest, --json keeps every
measurement, and --impl warp steps the physics with MuJoCo Warp (env, ours and plain; Brax's PPO
builds its env itself, in JAX).
"""

from __future__ import annotations

import dataclasses
import json
import os
import resource
from statistics import median
import subprocess
import sys
import time
from typing import Optional

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

import run_utils  # noqa: E402
from run_utils import UserError, check_bounds  # noqa: E402

KINDS = ("env", "ours", "plain", "brax")
NUM_MINIBATCHES, UPDATE_EPOCHS = 4, 5


# ---------------------------------------------------------------------------------------------
# Args
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Args:
    """Training throughput against its references: the raw env, plain PPO and Brax's PPO."""

    num_envs: tuple[int, ...] = (128, 512)
    """numbers of envs stepped together (one table row each)"""
    rollout_length: int = 20
    """env steps of each env per iteration"""
    iterations: int = 3
    """timed iterations after the first (median taken)"""
    repeats: int = 3
    """rounds of all four kinds"""
    terrain: str = "flat"
    """AliengoConfig.terrain: flat, curriculum or one tile type"""
    kinds: tuple[str, ...] = KINDS
    """what to measure: env, ours, plain, brax (see the module docstring)"""
    breakdown: bool = False
    """time ours' rollout and update apart instead"""
    markdown: Optional[str] = None
    """also write the tables to this file"""
    json: Optional[str] = None
    """also write every measurement (and the sizes) to this JSON file"""
    impl: str = "jax"
    """MJX implementation: jax | warp (MuJoCo Warp, NVIDIA GPUs, needs warp-lang; not for brax)"""
    child_timeout_s: float = 0.0
    """seconds a measurement's process may run before it is stopped (0: no limit)"""
    keep_going: bool = False
    """report a measurement that fails or is stopped, and go on with the others"""


@dataclasses.dataclass
class ChildArgs:
    """One measurement, in the process the comparison started for it (--child KIND NUM_ENVS)."""

    child: tuple[str, int]
    """KIND NUM_ENVS: env, ours, plain, brax or breakdown, at NUM_ENVS envs"""
    rollout_length: int = 20
    """as Args'"""
    iterations: int = 3
    """as Args'"""
    terrain: str = "flat"
    """as Args'"""
    impl: str = "jax"
    """as Args'"""


def check_measurable(kinds, num_envs, rollout_length: int, iterations: int,
                     impl: str = "jax") -> None:
    """The sizes the measurements of kinds need (else they would fail in their processes)."""
    if set(kinds) & {"ours", "plain", "breakdown"} and rollout_length % NUM_MINIBATCHES:
        raise UserError(f"--rollout-length: must be a multiple of {NUM_MINIBATCHES} (ours and "
                        f"plain cut each env's rollout into {NUM_MINIBATCHES} minibatches), "
                        f"got {rollout_length}")
    if "brax" in kinds:
        if any(n % NUM_MINIBATCHES for n in num_envs):
            raise UserError(f"--num-envs: brax needs multiples of {NUM_MINIBATCHES} (its "
                            f"{NUM_MINIBATCHES} minibatches are of whole envs), got "
                            f"{' '.join(map(str, num_envs))}; or leave brax out of --kinds")
        if iterations < 2:  # measure_brax runs iterations + 1, and brax needs 3
            raise UserError(f"--iterations: brax needs at least 2 (it compiles in its first "
                            f"two iterations), got {iterations}; or leave brax out of --kinds")
        if impl == "warp":
            raise UserError(f"--impl {impl}: brax builds its env itself, in JAX; leave brax "
                            f"out of --kinds")


def check_impl(impl: str, terrain: str) -> None:
    """An implementation that exists, whose package is installed, on a terrain it runs."""
    from envs.legged import IMPLS  # imports JAX (and initialises no device)

    run_utils.check_choice(impl, IMPLS, "impl", "MJX implementation")
    if impl == "warp":
        run_utils.check_warp(terrain)


def check_terrain(terrain: str) -> None:
    from envs.terrain import TERRAIN_NAMES  # imports JAX (and initialises no device)

    run_utils.check_choice(terrain, TERRAIN_NAMES, "terrain", "terrain")


def validate(args: Args) -> Args:
    """Every bad flag as one readable error, before the first measurement starts; the terrain's
    name last (it imports JAX)."""
    if not args.num_envs or min(args.num_envs) < 1:
        raise UserError(f"--num-envs: give one or more sizes >= 1, got {args.num_envs}")
    if len(set(args.num_envs)) != len(args.num_envs):
        raise UserError(f"--num-envs: give each size once, got "
                        f"{' '.join(map(str, args.num_envs))}")
    check_bounds(args, ("rollout_length", "iterations", "repeats"), 1)
    if not args.kinds:
        raise UserError(f"--kinds: give one or more of {', '.join(KINDS)}")
    for kind in args.kinds:
        run_utils.check_choice(kind, KINDS, "kinds", "kind")
    if len(set(args.kinds)) != len(args.kinds):
        raise UserError(f"--kinds: give each kind once, got {' '.join(args.kinds)}")
    check_measurable(("breakdown",) if args.breakdown else args.kinds, args.num_envs,
                     args.rollout_length, args.iterations, args.impl)
    check_bounds(args, ("child_timeout_s",), 0.0)
    for flag in ("markdown", "json"):
        path = getattr(args, flag)
        problem = path is not None and run_utils.output_problem(path, folder=False)
        if problem:
            raise UserError(f"--{flag}: {problem}")
    check_impl(args.impl, args.terrain)
    check_terrain(args.terrain)
    return args


def validate_child(args: ChildArgs) -> ChildArgs:
    kind, num_envs = args.child
    run_utils.check_choice(kind, KINDS + ("breakdown",), "child", "kind")
    if num_envs < 1:
        raise UserError(f"--child: NUM_ENVS must be >= 1, got {num_envs}")
    check_bounds(args, ("rollout_length", "iterations"), 1)
    check_measurable((kind,), (num_envs,), args.rollout_length, args.iterations, args.impl)
    check_impl(args.impl, args.terrain)
    check_terrain(args.terrain)
    return args


# ---------------------------------------------------------------------------------------------
# One measurement (runs in its own process: --child KIND NUM_ENVS)
# ---------------------------------------------------------------------------------------------


def measure_env(num_envs: int, rollout_length: int, iterations: int, terrain: str,
                impl: str = "jax") -> dict:
    from benchmarks.env_throughput import timed_rollout
    from envs import AliengoConfig, AliengoEnv, legged

    env = AliengoEnv(AliengoConfig(terrain=terrain, impl=impl,
                                   naconmax=legged.WARP_CONTACTS_PER_ENV * num_envs))
    (compile_s, seconds), _ = timed_rollout(env, num_envs, rollout_length, iterations)
    return {"first_iteration_s": compile_s + seconds, "iteration_s": seconds}


def build_ours(num_envs: int, rollout_length: int, terrain: str, disturber: str = "learned",
               hinf_loss: bool = True, impl: str = "jax"):
    """hinf_ppo_aliengo.py's pieces at the benchmark's sizes, on one device: (args, batched
    env, networks, optimisers, initial train state, its sharding)."""
    import hinf_ppo_aliengo as hp
    import run_utils

    args = hp.validate(hp.Args(num_envs=num_envs, rollout_length=rollout_length,
                               num_minibatches=NUM_MINIBATCHES, update_epochs=UPDATE_EPOCHS,
                               terrain=terrain, disturber=disturber, hinf_loss=hinf_loss,
                               num_devices=1, run_name="benchmark", impl=impl))
    _, batched_env, networks, optimisers = hp.make_training(args)
    ts, sharding = hp.init_train_state(args, batched_env, networks, optimisers,
                                       run_utils.make_mesh(1, num_envs, impl))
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
                   variant: str, impl: str = "jax") -> dict:
    import jax

    import hinf_ppo_aliengo as hp

    disturber, hinf_loss = {"ours": ("learned", True), "plain": ("none", False)}[variant]
    args, batched_env, networks, optimisers, ts, sharding = build_ours(
        num_envs, rollout_length, terrain, disturber, hinf_loss, impl)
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


def measure_breakdown(num_envs: int, rollout_length: int, iterations: int, terrain: str,
                      impl: str = "jax") -> dict:
    """Ours, with its rollout and the rest of the iteration (advantages, the PPO epochs) jitted
    and timed apart."""
    import jax

    import hinf_ppo_aliengo as hp

    args, batched_env, networks, optimisers, ts, _ = build_ours(num_envs, rollout_length, terrain,
                                                                impl=impl)
    rollout = jax.jit(lambda ts: hp.rollout(args, batched_env, networks, ts)[:2])
    update = jax.jit(lambda ts, tr: hp.ppo_update(args, networks, optimisers, ts,
                                                  hp.training_batch(args, tr, ts.eta)[0])[0])
    ts, transitions = jax.block_until_ready(rollout(ts))
    jax.block_until_ready(update(ts, transitions))
    return {"rollout_s": median_seconds(lambda: rollout(ts), iterations),
            "update_s": median_seconds(lambda: update(ts, transitions), iterations)}


def child(kind: str, num_envs: int, rollout_length: int, iterations: int, terrain: str,
          impl: str = "jax"):
    if kind == "env":
        result = measure_env(num_envs, rollout_length, iterations, terrain, impl)
    elif kind == "brax":
        result = measure_brax(num_envs, rollout_length, iterations, terrain)
    elif kind == "breakdown":
        result = measure_breakdown(num_envs, rollout_length, iterations, terrain, impl)
    else:
        result = measure_script(num_envs, rollout_length, iterations, terrain, kind, impl)
    if "iteration_s" in result:
        result["env_steps_per_s"] = num_envs * rollout_length / result["iteration_s"]
    result["peak_rss_gib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    print("RESULT " + json.dumps(result), flush=True)


# ---------------------------------------------------------------------------------------------
# The comparison: every kind in its own process, repeated, then medians and ratios
# ---------------------------------------------------------------------------------------------


class MeasurementFailed(RuntimeError):
    """A measurement's process failed or overran --child-timeout-s."""


def run_child(kind: str, num_envs: int, args) -> dict:
    env = {**os.environ, "TF_CPP_MIN_LOG_LEVEL": "3",
           "PYTHONPATH": os.pathsep.join([REPO, *filter(None, [os.environ.get("PYTHONPATH")])])}
    env.pop("JAX_COMPILATION_CACHE_DIR", None)  # compile time is measured: no cache
    command = [sys.executable, os.path.abspath(__file__), "--child", kind, str(num_envs),
               "--rollout-length", str(args.rollout_length), "--iterations",
               str(args.iterations), "--terrain", args.terrain, "--impl", args.impl]
    try:
        done = subprocess.run(command, env=env, capture_output=True, text=True,
                              timeout=args.child_timeout_s or None)
    except subprocess.TimeoutExpired:
        raise MeasurementFailed(f"{kind} at {num_envs} envs: stopped after "
                                f"{args.child_timeout_s:g} s (--child-timeout-s)") from None
    lines = [x for x in done.stdout.splitlines() if x.startswith("RESULT ")]
    if done.returncode != 0 or not lines:
        raise MeasurementFailed(f"{kind} at {num_envs} envs failed:\n{done.stderr[-3000:]}")
    return json.loads(lines[-1][len("RESULT "):])


def child_main(args: ChildArgs):
    args = validate_child(args)
    child(args.child[0], args.child[1], args.rollout_length, args.iterations, args.terrain,
          args.impl)


def comparison_tables(args: Args, results: dict) -> list[str]:
    """Markdown lines: each kind's medians, then the ratios within each round. results:
    (kind, num_envs) -> one entry per repeat, a measurement or None where it failed."""
    def ok(kind, n):
        return [x for x in results.get((kind, n), []) if x is not None]

    lines = ["| envs | kind | env steps/s (median) | runs | first iteration, s (median) "
             "| peak RSS, GiB (max) |", "| ---: | --- | ---: | --- | ---: | ---: |"]
    for n in args.num_envs:
        for kind in args.kinds:
            rs, all_runs = ok(kind, n), results.get((kind, n), [])
            if not rs:
                lines.append(f"| {n} | {kind} | failed | {len(all_runs)} failed | - | - |")
                continue
            runs = ", ".join("failed" if x is None else f"{x['env_steps_per_s']:,.0f}"
                             for x in all_runs)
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
                      for x, y in zip(results.get((a, n), []), results.get((b, n), []))
                      if x is not None and y is not None]
            cells.append(f"**{median(ratios):.2f}** ({', '.join(f'{r:.2f}' for r in ratios)})"
                         if ratios else "-")
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    return lines


def main(args: Args, argv: Optional[list[str]] = None):
    """The comparison (argv: the command line, for the markdown file's first line). With
    --markdown or --json the files are rewritten after every measurement, so a run stopped
    from outside keeps what it measured."""
    args = validate(args)
    command = " ".join(sys.argv[1:] if argv is None else argv)
    header = (f"rollout {args.rollout_length} steps, {NUM_MINIBATCHES} minibatches x "
              f"{UPDATE_EPOCHS} epochs, MLPs (512, 256, 128), terrain {args.terrain}, "
              f"MJX impl {args.impl}, {args.repeats} repeats, median of {args.iterations} "
              f"timed iterations each")
    print(header, flush=True)
    results, failures = {}, []  # (kind, num_envs) -> per repeat, a measurement or None

    def save(lines: list[str]) -> None:
        for path in filter(None, (args.markdown, args.json)):
            os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        if args.markdown is not None:
            with open(args.markdown, "w") as f:
                f.write(f"`python benchmarks/training_throughput.py {command}`\n\n")
                f.write("\n".join([header, "", *lines, *failures]) + "\n")
        if args.json is not None:
            with open(args.json, "w") as f:
                json.dump({"command": command, "sizes": {
                    "rollout_length": args.rollout_length, "iterations": args.iterations,
                    "repeats": args.repeats, "terrain": args.terrain, "impl": args.impl,
                    "num_minibatches": NUM_MINIBATCHES, "update_epochs": UPDATE_EPOCHS},
                    "measurements": [{"kind": k, "num_envs": n, "repeat": i, "result": r}
                                     for (k, n), rs in results.items()
                                     for i, r in enumerate(rs)],
                    "failures": failures}, f, indent=1)

    def measure(kind: str, n: int) -> Optional[dict]:
        try:
            return run_child(kind, n, args)
        except MeasurementFailed as error:
            if not args.keep_going:
                raise
            failures.append(f"failed: {str(error).splitlines()[0]}")
            print(f"{failures[-1]} (--keep-going: the others go on)\n{error}", flush=True)
            return None

    if args.breakdown:
        lines = ["| envs | rollout (s) | update (s) | update share |",
                 "| ---: | ---: | ---: | ---: |"]
        for n in args.num_envs:
            rounds = [r for r in (measure("breakdown", n) for _ in range(args.repeats)) if r]
            results[("breakdown", n)] = rounds
            if rounds:
                r = median([x["rollout_s"] for x in rounds])
                u = median([x["update_s"] for x in rounds])
                lines.append(f"| {n} | {r:.2f} | {u:.2f} | {u / (r + u):.0%} |")
                print(lines[-1], flush=True)
            save(lines)
    else:
        for repeat in range(args.repeats):
            for n in args.num_envs:
                for kind in args.kinds:
                    r = measure(kind, n)
                    results.setdefault((kind, n), []).append(r)
                    save(comparison_tables(args, results))
                    if r is not None:
                        print(f"repeat {repeat + 1} | {n} envs | {kind:5s} | "
                              f"{r['env_steps_per_s']:8,.0f} env steps/s | first iteration "
                              f"{r['first_iteration_s']:6.1f} s | peak RSS "
                              f"{r['peak_rss_gib']:.2f} GiB", flush=True)
        lines = comparison_tables(args, results)
    print("\n".join(lines + failures), flush=True)
    save(lines)


def cli(argv: Optional[list[str]] = None) -> int:
    """The command line: argv (default sys.argv[1:]) -> exit code, 0, or 2 after one stderr
    line `error: ...` (tyro's own parse errors keep its format). With the hidden --child KIND
    NUM_ENVS (as run_child starts it), one measurement, printed as a RESULT line."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if "--child" in argv:
        return run_utils.run_cli(child_main, ChildArgs, argv)
    return run_utils.run_cli(lambda args: main(args, argv), Args, argv)


if __name__ == "__main__":
    sys.exit(cli())
