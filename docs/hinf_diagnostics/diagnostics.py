"""The diagnostic table of issue 32: per candidate fix of the H-infinity variant's slow
learning, over its training seeds, per block of iterations: the task reward, V_cost's error,
the actor's H-infinity term (its std and its correlation with the reward's advantage), the
share of iterations whose KL-adapted learning rate sits at its 1e-5 floor, and the mean KL.

    python docs/hinf_diagnostics/diagnostics.py --iterations 200 --block 50 \\
        --out docs/hinf_diagnostics/table.json > docs/hinf_diagnostics/table.md

Each run's log is `metrics.jsonl` or `metrics.jsonl.gz` in its folder. The committed full-budget
runs (500 iterations) enter with their first --iterations: the action-std bound starts falling
at iteration 250 and a learned disturber's run does not depend on --iterations before that, so
their first 200 iterations are those of a 200-iteration run with --action-std-schedule 250 350
(checked: the rollout metrics of iteration 1 are equal, docs/hinf_diagnostics/README.md).

Three logs were never committed (gae095_s2, costlr1e-3_s1, costlr1e-3_s2: the repo's .gitignore
pattern `runs/` caught their old folder); --keep FILE takes a missing run's numbers from an
earlier table.json instead, and the markdown marks those seeds with *.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "..", "tools"))
import summarise_runs  # noqa: E402
CPU = os.path.join(HERE, "..", "reproduce_cpu")
WORST_COST_TO_GO = 150.0  # V_cost's unit in its loss: C_max / (1 - gamma_2)
LR_FLOOR = 1e-5

# candidate: {seed: run folder}
CANDIDATES = {
    "ours (paper's h_t)": {1: f"{CPU}/policies/aliengo_ours",
                           2: f"{CPU}/policies/aliengo_ours_seed2"},
    "ours, GAE form (--hinf-gae-lambda 0.95)": {1: f"{CPU}/hinf_gae",
                                                2: f"{HERE}/logs/gae095_s2"},
    "ours, V_cost at a fixed 1e-3 (--cost-critic-learning-rate 1e-3)": {
        1: f"{HERE}/logs/costlr1e-3_s1", 2: f"{HERE}/logs/costlr1e-3_s2"},
    "ours, GAE form and V_cost at a fixed 1e-3": {
        1: f"{CPU}/hinf_gae_costlr", 2: f"{HERE}/logs/gae095_costlr1e-3_s2"},
    "ours-no-hinf": {1: f"{CPU}/policies/aliengo_ours-no-hinf"},
    "baseline": {1: f"{CPU}/policies/aliengo_baseline",
                 2: f"{CPU}/policies/aliengo_baseline_seed2"},
}


def read_log(folder: str) -> list[dict] | None:
    """One record per iteration in order (tools/summarise_runs.py's reading); None if absent."""
    return summarise_runs.read_log(folder) if summarise_runs.log_path(folder) else None


def block_statistics(log: list[dict], start: int, stop: int) -> dict:
    """Means over iterations start+1 .. stop of one run (None where the run lacks the key)."""
    chunk = [r for r in log if start < r["iteration"] <= stop]

    def mean(key, transform=lambda v: v):
        values = [transform(r[key]) for r in chunk if r.get(key) is not None]
        return float(np.mean(values)) if values else None

    return {
        "iterations": len(chunk),
        "task_reward": mean("charts/task_reward"),
        "fall_fraction": mean("charts/fall_fraction"),
        "cost_value_rmse": mean("hinf/cost_value_rmse"),
        # the update's V_cost loss (clipped, in units of WORST_COST_TO_GO) as an RMS in cost
        # units: logged by every run, an upper bound of the fit's error at the update
        "cost_value_loss_rms": mean("losses/cost_value_loss",
                                    lambda v: math.sqrt(v) * WORST_COST_TO_GO),
        "h_actor_std": mean("hinf/h_actor_std"),
        "h_advantage_corr": mean("hinf/h_advantage_corr"),
        "lr_at_floor": mean("charts/learning_rate", lambda v: float(v <= LR_FLOOR * 1.0001)),
        "log10_learning_rate": mean("charts/learning_rate", math.log10),
        "kl": mean("losses/kl"),
        "lambda": mean("hinf/lambda"),
    }


def table(iterations: int, block: int, kept: dict) -> tuple[dict, set]:
    """The statistics of every run with a log, and of the runs without one that kept (an
    earlier table.json's candidates) holds; returns them and the (candidate, seed) kept."""
    result, from_kept = {}, set()
    for candidate, runs in CANDIDATES.items():
        seeds = {}
        for seed, folder in runs.items():
            log = read_log(folder)
            if log is not None and log[-1]["iteration"] >= iterations:
                seeds[seed] = {f"{a + 1}-{a + block}": block_statistics(log, a, a + block)
                               for a in range(0, iterations, block)}
            elif str(seed) in kept.get(candidate, {}):
                seeds[seed] = kept[candidate][str(seed)]
                from_kept.add((candidate, seed))
        result[candidate] = seeds
    return result, from_kept


def show(value, spec=".3f") -> str:
    return "-" if value is None else format(value, spec)


def markdown(result: dict, iterations: int, block: int, from_kept: set) -> str:
    blocks = [f"{a + 1}-{a + block}" for a in range(0, iterations, block)]
    lines = ["Task reward by block: the mean over training seeds, then each seed's.", "",
             "| candidate | seeds | " + " | ".join(blocks) + " |",
             "| --- | --- |" + " ---: |" * len(blocks)]
    for candidate, seeds in result.items():
        if not seeds:
            continue
        cells = []
        for b in blocks:
            per_seed = [seeds[s][b]["task_reward"] for s in sorted(seeds)]
            cells.append(f"{np.mean(per_seed):.3f} ({' / '.join(f'{v:.3f}' for v in per_seed)})")
        names = [f"{s}*" if (candidate, s) in from_kept else str(s) for s in sorted(seeds)]
        lines.append(f"| {candidate} | {', '.join(names)} | " + " | ".join(cells) + " |")
    last = blocks[-1]
    keys = [("cost_value_rmse", "V_cost RMS error before the update"),
            ("cost_value_loss_rms", "sqrt(V_cost loss) x 150"),
            ("h_actor_std", "std(h), actor's term"), ("h_advantage_corr", "corr(h, A)"),
            ("lr_at_floor", "iterations at the 1e-5 floor"),
            ("log10_learning_rate", "log10 learning rate"), ("kl", "KL"),
            ("lambda", "lambda"), ("fall_fraction", "fall fraction")]
    lines += ["", f"Diagnostics over iterations 1-{iterations} (and {last}), mean over seeds"
              " (each seed's in brackets):", "",
              "| candidate | " + " | ".join(name for _, name in keys) + " |",
              "| --- |" + " ---: |" * len(keys)]
    for candidate, seeds in result.items():
        if not seeds:
            continue
        cells = []
        for key, _ in keys:
            whole = [np.mean([seeds[s][b][key] for b in blocks]) if seeds[s][blocks[0]][key]
                     is not None else None for s in sorted(seeds)]
            if any(v is None for v in whole):
                cells.append("-")
                continue
            late = [seeds[s][last][key] for s in sorted(seeds)]
            cells.append(f"{np.mean(whole):.3g} ({np.mean(late):.3g}) ["
                         + " / ".join(f"{v:.3g}" for v in whole) + "]")
        lines.append(f"| {candidate} | " + " | ".join(cells) + " |")
    if from_kept:
        lines += ["", "\\* this seed's numbers come from an earlier table.json (its log was not "
                  "committed; docs/hinf_diagnostics/README.md)."]
    return "\n".join(lines)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--iterations", type=int, default=200)
    parser.add_argument("--block", type=int, default=50)
    parser.add_argument("--out", help="also write the numbers as JSON here")
    parser.add_argument("--keep", help="an earlier table.json: the numbers of runs with no log")
    cli = parser.parse_args()
    kept = {}
    if cli.keep:
        with open(cli.keep) as f:
            kept = json.load(f)["candidates"]
    numbers, from_kept = table(cli.iterations, cli.block, kept)
    print(markdown(numbers, cli.iterations, cli.block, from_kept))
    if cli.out:
        with open(cli.out, "w") as f:
            json.dump({"iterations": cli.iterations, "block": cli.block, "candidates": numbers,
                       "seeds_without_log": sorted(f"{c}: seed {s}" for c, s in from_kept)},
                      f, indent=1)
