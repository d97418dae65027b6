"""Markdown tables of training or attack runs, per block of iterations, from their
runs/NAME/metrics.jsonl: the mean of each metric over each block (missing values skipped).

    python tools/summarise_runs.py runs/ours_s1 runs/baseline_s1 --block 50 \\
        --keys task_reward episode_length_s fall_fraction force_N eta lam
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys

import numpy as np
import tyro


@dataclasses.dataclass
class Args:
    runs: tyro.conf.Positional[tuple[str, ...]]
    """run folders (each with a metrics.jsonl)"""
    keys: tuple[str, ...] = ("task_reward", "episode_length_s", "fall_fraction", "force_N",
                             "eta", "lam")
    """metrics to show, one column each"""
    block: int = 50
    """iterations per row"""


def read_log(run: str) -> list[dict]:
    path = os.path.join(run, "metrics.jsonl")
    if not os.path.isfile(path):
        raise SystemExit(f"error: {path}: no such file")
    with open(path) as f:
        return [json.loads(line) for line in f]


def block_means(log: list[dict], keys, block: int) -> list[tuple[str, list]]:
    rows = []
    for start in range(0, len(log), block):
        chunk = log[start:start + block]
        values = []
        for key in keys:
            found = [r[key] for r in chunk if r.get(key) is not None]
            values.append(float(np.mean(found)) if found else None)
        rows.append((f"{chunk[0]['iteration']}-{chunk[-1]['iteration']}", values))
    return rows


def table(args: Args) -> str:
    lines = ["| run | iterations | " + " | ".join(args.keys) + " |",
             "| --- | --- |" + " ---: |" * len(args.keys)]
    for run in args.runs:
        for span, values in block_means(read_log(run), args.keys, args.block):
            cells = ["-" if v is None else f"{v:.3f}" for v in values]
            lines.append(f"| {os.path.basename(os.path.normpath(run))} | {span} | "
                         + " | ".join(cells) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    print(table(tyro.cli(Args)))
    sys.exit(0)
