"""Issue 32, item 3: the Aliengo variants at the cpu recipe over their training seeds.

Per variant and block of 100 iterations, the task reward's mean over training seeds with a 95%
t-interval over those seeds, and Welch's test of each variant against `ours`; the iteration
where each run's task reward (10-iteration moving mean) first reaches 0.9; the walking test of
each seed's final policy (evaluate.py --protocol none, command 1.0 m/s, 32 randomised robots x
20 s) and how many seeds pass it. The intervals are over training seeds; the +- of one policy's
walking test is over its 32 episodes and says nothing about the next seed.

    python docs/seeds_cpu/seeds.py --out docs/seeds_cpu/table.json \\
        --plot docs/seeds_cpu/fig_training.png > docs/seeds_cpu/table.md

A run enters with the folders that exist: its log (`metrics.jsonl` or `metrics.jsonl.gz`) and
its walking test (`eval/none.json`, or the file named in RUNS).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

import numpy as np
from scipy import stats

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "..", "tools"))
import summarise_runs  # noqa: E402
CPU = os.path.join(HERE, "..", "reproduce_cpu")
BLOCK = 100
ITERATIONS = 500
REACH = 0.9  # the task reward a run is timed to
SMOOTH = 10  # iterations in the moving mean that times it
# the walking test's pass band (README): vx in 0.8-1.2 m/s, error <= 0.25 m/s, <= 5% falls
PASS_VX, PASS_ERROR, PASS_FALLS = (0.8, 1.2), 0.25, 0.05

# variant: {seed: (run folder, its walking test relative to the folder)}. Seed 1 of `ours` and
# of `baseline` are earlier commits' runs of the same code path (docs/seeds_cpu/README.md).
RUNS = {
    "ours": {1: (f"{CPU}/hinf_gae_costlr", "eval/none_it500.json"),
             2: (f"{HERE}/ours_s2", "eval/none.json"),
             3: (f"{HERE}/ours_s3", "eval/none.json")},
    "ours-no-hinf": {s: (f"{HERE}/ours-no-hinf_s{s}", "eval/none.json") for s in (1, 2, 3)},
    "baseline": {1: (f"{CPU}/policies/aliengo_baseline", "eval/none_it500.json"),
                 2: (f"{HERE}/baseline_s2", "eval/none.json"),
                 3: (f"{HERE}/baseline_s3", "eval/none.json")},
    "ours-no-disturber": {s: (f"{HERE}/ours-no-disturber_s{s}", "eval/none.json")
                          for s in (1, 2, 3)},
}


def read_log(folder: str) -> list[dict] | None:
    """One record per iteration in order (tools/summarise_runs.py's reading); None if absent."""
    return summarise_runs.read_log(folder) if summarise_runs.log_path(folder) else None


def task_rewards(log: list[dict]) -> np.ndarray:
    """(iterations,) charts/task_reward of iterations 1 .. ITERATIONS (NaN where missing)."""
    rewards = np.full(ITERATIONS, np.nan)
    for record in log:
        if 1 <= record["iteration"] <= ITERATIONS and record.get("charts/task_reward") is not None:
            rewards[record["iteration"] - 1] = record["charts/task_reward"]
    return rewards


def first_reach(rewards: np.ndarray) -> int | None:
    """The first iteration whose SMOOTH-iteration moving mean reaches REACH, or None."""
    smoothed = np.convolve(rewards, np.ones(SMOOTH) / SMOOTH, mode="valid")
    hits = np.flatnonzero(smoothed >= REACH)
    return int(hits[0]) + SMOOTH if hits.size else None


def walking_test(path: str) -> dict | None:
    if not os.path.isfile(path):
        return None
    with open(path) as f:
        aggregate = json.load(f)["runs"][0]["aggregate"]
    vx, error, fell = (aggregate[k]["mean"] for k in ("mean_vx", "tracking_error", "fell"))
    return {"vx": vx, "vx_ci95": aggregate["mean_vx"]["ci95"], "tracking_error": error,
            "fell": fell, "episodes": aggregate["fell"]["n"],
            "passes": bool(PASS_VX[0] <= vx <= PASS_VX[1] and error <= PASS_ERROR
                           and fell <= PASS_FALLS)}


def interval(values: list[float]) -> dict:
    """Mean and 95% t-interval half-width over training seeds (None with one seed)."""
    values = np.asarray(values, float)
    half = (float(stats.t.ppf(0.975, values.size - 1) * values.std(ddof=1) / np.sqrt(values.size))
            if values.size > 1 else None)
    return {"mean": float(values.mean()), "ci95": half, "n": int(values.size),
            "seeds": [float(v) for v in values]}


def welch_p(a: list[float], b: list[float]) -> float | None:
    if len(a) < 2 or len(b) < 2:
        return None
    return float(stats.ttest_ind(a, b, equal_var=False).pvalue)


def collect() -> dict:
    table = {}
    for variant, seeds in RUNS.items():
        runs = {}
        for seed, (folder, test) in seeds.items():
            log = read_log(folder)
            if log is None or len(log) < ITERATIONS:
                continue  # not trained yet, or not to the end
            rewards = task_rewards(log)
            runs[seed] = {
                "folder": os.path.relpath(folder, os.path.join(HERE, "..", "..")),
                "blocks": [float(np.nanmean(rewards[i:i + BLOCK]))
                           for i in range(0, ITERATIONS, BLOCK)],
                "reach_0.9": first_reach(rewards),
                "walking_test": walking_test(os.path.join(folder, test)),
                "rewards": rewards,
            }
        if runs:
            table[variant] = runs
    return table


def summary(table: dict) -> dict:
    ours = table.get("ours", {})
    out = {}
    for variant, runs in table.items():
        blocks = []
        for b in range(ITERATIONS // BLOCK):
            values = [run["blocks"][b] for run in runs.values()]
            entry = interval(values)
            if variant != "ours":
                entry["welch_p_vs_ours"] = welch_p(values, [r["blocks"][b] for r in ours.values()])
            blocks.append(entry)
        tests = [run["walking_test"] for run in runs.values() if run["walking_test"]]
        out[variant] = {
            "seeds": sorted(runs), "blocks": blocks,
            "reach_0.9": {str(s): run["reach_0.9"] for s, run in runs.items()},
            "walking_test": {str(s): run["walking_test"] for s, run in runs.items()},
            "walking_test_passes": f"{sum(t['passes'] for t in tests)}/{len(tests)}",
            "folders": {str(s): run["folder"] for s, run in runs.items()},
        }
    return out


def markdown(result: dict) -> str:
    def cell(entry):
        text = f"{entry['mean']:.3f}" + (f" ± {entry['ci95']:.3f}" if entry["ci95"] else "")
        p = entry.get("welch_p_vs_ours")
        return text + (f" (p {p:.2g})" if p is not None else "")

    lines = ["Task reward per block of 100 iterations: mean over training seeds ± 95% t-interval "
             "over those seeds (Welch's p against `ours`).", "",
             "| variant | seeds | " + " | ".join(f"{i + 1}-{i + BLOCK}" for i in
                                                 range(0, ITERATIONS, BLOCK)) + " |",
             "| --- | --- |" + " ---: |" * (ITERATIONS // BLOCK)]
    for variant, entry in result.items():
        lines.append(f"| {variant} | {', '.join(map(str, entry['seeds']))} | "
                     + " | ".join(cell(b) for b in entry["blocks"]) + " |")
    lines += ["", "Per seed: the iteration where the task reward's 10-iteration mean first "
              "reaches 0.9, and the walking test of the final policy (± over its 32 episodes).",
              "", "| variant | seed | reaches 0.9 at | vx at 1.0 m/s | tracking error | falls "
              "| walking test |", "| --- | ---: | ---: | ---: | ---: | ---: | :---: |"]
    for variant, entry in result.items():
        for seed in entry["seeds"]:
            test, reach = entry["walking_test"][str(seed)], entry["reach_0.9"][str(seed)]
            row = f"| {variant} | {seed} | {reach if reach else '-'} | "
            row += (f"{test['vx']:.2f} ± {test['vx_ci95']:.2f} | {test['tracking_error']:.3f} | "
                    f"{round(test['fell'] * test['episodes'])}/{test['episodes']} | "
                    f"{'pass' if test['passes'] else 'fail'} |" if test else "- | - | - | - |")
            lines.append(row)
        lines.append(f"| {variant} | all | | | | | {entry['walking_test_passes']} pass |")
    return "\n".join(lines) + "\n"


def plot(table: dict, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    steps = np.arange(1, ITERATIONS + 1) * 512 * 24 / 1e6  # env steps, millions
    for (variant, runs), colour in zip(table.items(), ("C3", "C0", "C2", "C1")):
        # trailing moving mean: the point at iteration i averages iterations i - SMOOTH + 1 .. i
        curves = np.array([np.convolve(r["rewards"], np.ones(SMOOTH) / SMOOTH, mode="valid")
                           for r in runs.values()])
        for curve in curves:
            ax.plot(steps[SMOOTH - 1:], curve, color=colour, alpha=0.3, linewidth=0.8)
        seeds = sorted(runs)
        ax.plot(steps[SMOOTH - 1:], curves.mean(0), color=colour, linewidth=2,
                label=(f"{variant} (mean of seeds {', '.join(map(str, seeds))})"
                       if len(seeds) > 1 else f"{variant} (seed {seeds[0]})"))
    ax.set_xlabel("env steps (millions; 512 envs x 24 steps per iteration)")
    ax.set_ylabel("task reward per step (at most 1.5)")
    ax.set_title("Aliengo at the cpu recipe: task reward over training seeds")
    ax.legend(loc="lower right")
    ax.grid(alpha=0.3)
    head = subprocess.run(["git", "log", "-1", "--format=%h %cs"], capture_output=True,
                          text=True, cwd=HERE).stdout.strip()
    fig.text(0.01, 0.01, f"thin: each seed, thick: their mean; trailing {SMOOTH}-iteration moving mean; "
             f"drawn at {head or 'an uncommitted tree'} by docs/seeds_cpu/seeds.py",
             fontsize=7, color="0.4")
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    fig.savefig(path, dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", help="table.json to write")
    parser.add_argument("--plot", help="figure to write")
    args = parser.parse_args()
    table = collect()
    result = summary(table)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)
    if args.plot:
        plot(table, args.plot)
    print(markdown(result), end="")


if __name__ == "__main__":
    main()
