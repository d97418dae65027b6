"""Markdown tables of training or attack runs, per block of iterations, from their
runs/NAME/metrics.jsonl: the mean of each metric over each block (missing values skipped).

    python tools/summarise_runs.py runs/ours_s1 runs/baseline_s1 --block 50 \\
        --keys charts/task_reward charts/episode_length_s hinf/force_N --plot curves.png

Logs written before the metrics were grouped (charts/, losses/, hinf/; README, "Training") name
them without their group ("task_reward", "lam"); a key is looked up under both names.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
from typing import Optional

import numpy as np
import tyro


@dataclasses.dataclass
class Args:
    runs: tyro.conf.Positional[tuple[str, ...]]
    """run folders (each with a metrics.jsonl)"""
    keys: tuple[str, ...] = ("charts/task_reward", "charts/episode_length_s",
                             "charts/fall_fraction", "hinf/force_N", "hinf/eta", "hinf/lambda")
    """metrics to show, one column each"""
    block: int = 50
    """iterations per row"""
    plot: Optional[str] = None
    """also draw each metric against iterations, one panel per key, to this PNG"""
    smooth: int = 10
    """--plot: moving average over this many iterations"""
    x: str = "iteration"
    """--plot: the horizontal axis, iteration | env_steps (millions) | wall_min (minutes since
    the start, the sum of charts/iteration_s, compile included)"""


def old_name(key: str) -> str:
    """A grouped metric's name in logs from before the grouping: hinf/lambda -> lam."""
    name = key.split("/", 1)[-1] if key.split("/", 1)[0] in ("charts", "losses", "hinf") else key
    return {"lambda": "lam"}.get(name, name)


def value_of(record: dict, key: str):
    return record.get(key, record.get(old_name(key)))


def read_log(run: str) -> list[dict]:
    """The run's records in iteration order, one per iteration. A run stopped after its last
    checkpoint and resumed logs the iterations after that checkpoint twice (the appended
    lines are the resumed run's); the later record of an iteration is the one that led to
    the final policy, so it is kept."""
    path = os.path.join(run, "metrics.jsonl")
    if not os.path.isfile(path):
        raise SystemExit(f"error: {path}: no such file")
    with open(path) as f:
        records = [json.loads(line) for line in f]
    by_iteration = {record["iteration"]: record for record in records}  # the later wins
    return [by_iteration[i] for i in sorted(by_iteration)]


def wall_minutes(log: list[dict]) -> np.ndarray:
    """Minutes from the start of the run to the end of each iteration (0 where a log has no
    iteration times)."""
    return np.cumsum([value_of(r, "charts/iteration_s") or 0.0 for r in log]) / 60.0


def block_means(log: list[dict], keys, block: int) -> list[tuple[str, float, float, list]]:
    """(iterations, env steps (M) and wall minutes at the block's end, the keys' means)."""
    rows, wall = [], wall_minutes(log)
    for start in range(0, len(log), block):
        chunk = log[start:start + block]
        values = []
        for key in keys:
            found = [value_of(r, key) for r in chunk if value_of(r, key) is not None]
            values.append(float(np.mean(found)) if found else None)
        rows.append((f"{chunk[0]['iteration']}-{chunk[-1]['iteration']}",
                     chunk[-1].get("env_steps", 0) / 1e6, float(wall[start + len(chunk) - 1]),
                     values))
    return rows


def table(args: Args) -> str:
    lines = ["| run | iterations | env steps (M) | wall (min) | " + " | ".join(args.keys) + " |",
             "| --- | --- | ---: | ---: |" + " ---: |" * len(args.keys)]
    for run in args.runs:
        for span, steps, wall, values in block_means(read_log(run), args.keys, args.block):
            cells = ["-" if v is None else f"{v:.3f}" for v in values]
            lines.append(f"| {os.path.basename(os.path.normpath(run))} | {span} | {steps:.2f} | "
                         f"{wall:.1f} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot(args: Args) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    columns = min(3, len(args.keys))
    rows = -(-len(args.keys) // columns)
    fig, axes = plt.subplots(rows, columns, figsize=(4.2 * columns, 3.0 * rows), squeeze=False)
    for index, run in enumerate(args.runs):  # one colour per run in every panel
        log = read_log(run)
        horizontal = {"iteration": [r["iteration"] for r in log],
                      "env_steps": [r.get("env_steps", 0) / 1e6 for r in log],
                      "wall_min": wall_minutes(log)}[args.x]
        for ax, key in zip(axes.flat, args.keys):
            points = [(h, value_of(r, key)) for h, r in zip(horizontal, log)
                      if value_of(r, key) is not None]
            if not points:
                continue
            x, y = map(np.asarray, zip(*points))
            k = max(1, min(args.smooth, len(y)))
            y = np.convolve(y, np.ones(k) / k, mode="valid")
            ax.plot(x[k - 1:], y, color=f"C{index % 10}", label=os.path.basename(os.path.normpath(run)))
            ax.set_title(key, fontsize=10)
            ax.set_xlabel({"iteration": "iteration", "env_steps": "env steps (M)",
                           "wall_min": "wall time (min)"}[args.x], fontsize=8)
    for ax in axes.flat[len(args.keys):]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(args.plot, dpi=110)
    print(f"wrote {args.plot}")


if __name__ == "__main__":
    cli_args = tyro.cli(Args)
    if cli_args.x not in ("iteration", "env_steps", "wall_min"):
        sys.exit(f"error: --x: choose iteration, env_steps or wall_min, got {cli_args.x!r}")
    print(table(cli_args))
    if cli_args.plot:
        plot(cli_args)
    sys.exit(0)
