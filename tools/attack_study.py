"""Does the attacker win by direction and timing, not by strength? For each policy and seed:
train an attacker with attack_disturber.py (its defaults: the eta average, default learning
rates), then push the same policy with random directions at the attacker's own late mean force
(--disturber uniform-direction --force-magnitude), and compare the cost per step and the falls.

    python tools/attack_study.py --policy zero=runs/zero_policy.npz \\
        plain=docs/.../policy.npz --seeds 1 2 3 4 --out docs/attack_study

Each run is a fresh process, one after another (two runs on 2 cores halve each other's speed).
Runs already complete under runs/ are reused, so a killed study resumes where it stopped. The
summary (markdown table and JSON) goes to --out.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from typing import Optional

import numpy as np
import tyro

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@dataclasses.dataclass
class Args:
    policy: tuple[str, ...] = ()
    """NAME=PATH of each policy.npz to attack (one or more)"""
    seeds: tuple[int, ...] = (1, 2, 3, 4)
    """seeds of the attack and of its reference"""
    iterations: int = 100
    """attack iterations"""
    num_envs: int = 128
    """parallel environments of each run"""
    rollout_length: int = 24
    """control steps per environment per iteration"""
    late: int = 10
    """the last this many iterations are "late": the attacker's force and cost are averaged there"""
    out: str = "runs/attack_study"
    """folder for summary.md and summary.json"""
    prefix: str = "study"
    """first part of every run name"""
    extra: tuple[str, ...] = ()
    """more flags for the attacker's runs (and the reference's), each as one word, e.g.
    --extra=--critic-target=disturber-reward"""
    terrain: Optional[str] = None
    """--terrain for the runs (attack_disturber.py's default, flat, when not given)"""
    command: Optional[tuple[float, float, float]] = None
    """--command VX VY YAW for the runs (attack_disturber.py's default, the paper's 1.0 0 0, when
    not given)"""


def read_log(run_name: str) -> list[dict]:
    path = os.path.join(REPO, "runs", run_name, "metrics.jsonl")
    if not os.path.isfile(path):
        return []
    with open(path) as f:
        return [json.loads(line) for line in f]


def run(args: Args, run_name: str, flags: list[str]) -> list[dict]:
    log = read_log(run_name)
    if len(log) >= args.iterations:
        return log[:args.iterations]
    command = [sys.executable, os.path.join(REPO, "attack_disturber.py"), "--run-name", run_name,
               "--iterations", str(args.iterations), "--num-envs", str(args.num_envs),
               "--rollout-length", str(args.rollout_length), "--log-every", "10",
               *(["--terrain", args.terrain] if args.terrain else []),
               *(["--command", *map(str, args.command)] if args.command else []),
               *args.extra, *flags]
    checkpoint = os.path.join(REPO, "runs", run_name, "checkpoint.npz")
    if log and os.path.isfile(checkpoint):  # resume a killed run
        command = [sys.executable, os.path.join(REPO, "attack_disturber.py"), "--resume",
                   checkpoint, "--iterations", str(args.iterations)]
    print(" ".join(command), flush=True)
    subprocess.run(command, cwd=REPO, check=True)
    return read_log(run_name)[:args.iterations]


def late_mean(log: list[dict], key: str, late: int) -> float:
    return float(np.mean([r[key] for r in log[-late:]]))


# attack_disturber.py's metric names (README, "Attacking a policy")
FORCE, COST, ETA, FALLS = "hinf/force_N", "charts/cost", "hinf/eta", "charts/falls_per_s"


def main(args: Args) -> int:
    if not args.policy:
        print("error: --policy: give one or more NAME=PATH", file=sys.stderr)
        return 2
    rows = []
    for item in args.policy:
        name, _, path = item.partition("=")
        if not path or not os.path.isfile(os.path.join(REPO, path)):
            print(f"error: --policy: {item!r} is not NAME=PATH of an existing file",
                  file=sys.stderr)
            return 2
        for seed in args.seeds:
            attack = run(args, f"{args.prefix}_{name}_attack_s{seed}",
                         ["--policy", path, "--seed", str(seed)])
            force = late_mean(attack, FORCE, args.late)
            reference = run(args, f"{args.prefix}_{name}_reference_s{seed}",
                            ["--policy", path, "--seed", str(seed), "--disturber",
                             "uniform-direction", "--force-magnitude", f"{force:.1f}"])
            rows.append({
                "policy": name, "seed": seed,
                "force_first_N": float(np.mean([r[FORCE] for r in attack[:args.late]])),
                "force_late_N": force, "eta_late": late_mean(attack, ETA, args.late),
                "cost_attack": late_mean(attack, COST, args.late),
                "cost_reference": float(np.mean([r[COST] for r in reference])),
                "falls_per_s_attack": late_mean(attack, FALLS, args.late),
                "falls_per_s_reference": float(np.mean([r[FALLS] for r in reference])),
                "force_curve_N": [r[FORCE] for r in attack],
            })
    os.makedirs(args.out, exist_ok=True)
    lines = [f"Attack study: {args.iterations} iterations of {args.num_envs} envs x "
             f"{args.rollout_length} steps; late = the last {args.late} iterations; the "
             "reference pushes in random directions at the attacker's late mean force.", "",
             "| policy | seed | force, first / late (N) | eta, late | cost per step, attacker "
             "/ reference | falls per s, attacker / reference |", "| --- | ---: | ---: | ---: | "
             "---: | ---: |"]
    for r in rows:
        lines.append(f"| {r['policy']} | {r['seed']} | {r['force_first_N']:.1f} / "
                     f"{r['force_late_N']:.1f} | {r['eta_late']:.2f} | {r['cost_attack']:.3f} / "
                     f"{r['cost_reference']:.3f} | {r['falls_per_s_attack']:.3f} / "
                     f"{r['falls_per_s_reference']:.3f} |")
    with open(os.path.join(args.out, "summary.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    with open(os.path.join(args.out, "summary.json"), "w") as f:
        json.dump({"args": dataclasses.asdict(args), "rows": rows}, f, indent=1)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main(tyro.cli(Args)))
