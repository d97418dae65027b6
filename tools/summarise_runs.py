"""Markdown tables of training or attack runs, per block of iterations, from their
runs/NAME/metrics.jsonl (or the metrics.jsonl.gz a committed run keeps): the mean of each metric
over each block (missing values skipped).

    python tools/summarise_runs.py runs/ours_s1 runs/baseline_s1 --block 50 \\
        --keys charts/task_reward charts/episode_length_s hinf/force_N --plot curves.png \\
        --labels ours baseline --title "ours and baseline, seed 1"

--plot draws one panel per key, titled by what the metric is and with its unit on the vertical
axis (PANELS), one colour per run named by --labels, and a footer with the smoothing, the
commit and date of the data's last change (git) and the commit the figure was drawn at. A run
is left out of a panel where its args.json says the quantity plays no part (eta without a
learned disturber, lambda without the H-infinity loss).

Logs written before the metrics were grouped (charts/, losses/, hinf/; docs/reference.md,
"Training the Aliengo") name them without their group ("task_reward", "lam"); a key is looked
up under both names.
"""

from __future__ import annotations

import dataclasses
import gzip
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
    labels: tuple[str, ...] = ()
    """--plot: the legend's name for each run, in the order of the runs (default: the folder
    names)"""
    title: Optional[str] = None
    """--plot: a title over the panels"""
    footer: Optional[str] = None
    """--plot: a line of text added to the footer (which always says the smoothing, the data's
    commit and date where git knows them, and the commit the figure was drawn at)"""


def old_name(key: str) -> str:
    """A grouped metric's name in logs from before the grouping: hinf/lambda -> lam."""
    name = key.split("/", 1)[-1] if key.split("/", 1)[0] in ("charts", "losses", "hinf") else key
    return {"lambda": "lam"}.get(name, name)


def value_of(record: dict, key: str):
    return record.get(key, record.get(old_name(key)))


def log_path(run: str) -> Optional[str]:
    """The run's metrics.jsonl, or its gzipped copy, or None."""
    for name in ("metrics.jsonl", "metrics.jsonl.gz"):
        if os.path.isfile(os.path.join(run, name)):
            return os.path.join(run, name)
    return None


def read_log(run: str) -> list[dict]:
    """The run's records in iteration order, one per iteration. A run stopped after its last
    checkpoint and resumed logs the iterations after that checkpoint twice (the appended
    lines are the resumed run's); the later record of an iteration is the one that led to
    the final policy, so it is kept."""
    path = log_path(run)
    if path is None:
        raise SystemExit(f"error: {os.path.join(run, 'metrics.jsonl')}: no such file")
    with (gzip.open(path, "rt") if path.endswith(".gz") else open(path)) as f:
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


# What each metric is and its unit, for a panel's title and vertical axis.
PANELS = {
    "charts/task_reward": ("task reward (tracking terms)", "per step, max 1.5"),
    "charts/velocity_error": ("velocity error |v_xy - v_cmd|", "m/s"),
    "charts/fall_fraction": ("episodes ended by a fall", "fraction of ended episodes"),
    "charts/episode_length_s": ("episode length", "s (max 20)"),
    "charts/cost": ("cost C = 1.5 - task reward", "per step"),
    "charts/episode_return": ("episode return", "sum of rewards"),
    "charts/r_ori": ("orientation term r_ori", "0 to 1 (0.36 on four legs)"),
    "charts/stood_up": ("time stood up on the hind legs", "fraction of env steps"),
    "charts/episode_stood_up": ("episodes that stood up at all", "fraction of ended episodes"),
    "charts/steps_per_s": ("throughput", "env steps/s"),
    "hinf/force_N": ("mean applied push", "N"),
    "hinf/push_N": ("learned disturber's deliberate push", "N (norm of its mean)"),
    "hinf/push_noise_N": ("learned disturber's exploration noise", "N (std per axis)"),
    "hinf/eta": ("eta, the price of force", "cost per unit of max force"),
    "hinf/lambda": ("lambda, the H-infinity multiplier", "dimensionless"),
    "hinf/l_hinf": ("L_Hinf (mean of h_t)", "cost units"),
    "losses/estimator_loss": ("velocity estimator's loss", "squared error (obs. scale)"),
    "losses/grad_norm_actor": ("actor's gradient norm, before clipping", "global L2 norm (clip 1)"),
    "losses/entropy": ("action entropy of the policy (12 joints)", "nats; std = exp(H/12 - 1.419)"),
    "charts/learning_rate": ("learning rate (adaptive-KL schedule)", "Adam step size"),
    "reward_terms/tracking_lin_vel": ("velocity tracking term exp(-|v_xy - v_cmd|^2 / sigma)",
                                      "per step, x dt (max 0.02)"),
}
# Metrics that are logged but do nothing in a run with these settings (args.json): such a run
# is left out of that panel rather than drawn as a flat line.
LEARNED_DISTURBER_ONLY = ("hinf/push_N", "hinf/push_noise_N")
HINF_LOSS_ONLY = ("hinf/lambda", "hinf/l_hinf", "hinf/l_hinf_surrogate")
# eta prices the learned disturber's force and enters the H-infinity term's h_t
ETA_KEYS = ("hinf/eta", "hinf/eta_update_skipped")


def acts_in(run: str, key: str) -> bool:
    """False where the run's args.json says the metric plays no part (eta with neither a learned
    disturber nor the H-infinity loss, lambda without the loss); True without an args.json."""
    path = os.path.join(run, "args.json")
    if not os.path.isfile(path):
        return True
    with open(path) as f:
        run_args = json.load(f)
    learned = run_args.get("disturber", "learned") == "learned"
    hinf_loss = run_args.get("hinf_loss", True) is not False
    if key in LEARNED_DISTURBER_ONLY and not learned:
        return False
    if key in HINF_LOSS_ONLY and not hinf_loss:
        return False
    if key in ETA_KEYS and not (learned or hinf_loss):
        return False
    return True


def git(*command: str) -> str:
    """git's output, or "" where git or the repository is not there."""
    import subprocess

    try:
        return subprocess.run(("git",) + command, capture_output=True, text=True, timeout=10,
                              cwd=os.path.dirname(os.path.abspath(__file__))).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def footer_text(args: Args) -> str:
    """Smoothing, the data's last commit (or that it is not committed) and the drawing commit."""
    logs = [os.path.abspath(log_path(run) or os.path.join(run, "metrics.jsonl"))
            for run in args.runs]
    data = git("log", "-1", "--format=%h %cs", "--", *logs)
    head = git("log", "-1", "--format=%h %cs")
    if head and git("status", "--porcelain", "--", os.path.abspath(__file__)):
        head += " (this tool with uncommitted changes)"
    parts = [f"curves: moving average over {args.smooth} iterations",
             f"data: committed at {data}" if data else "data: not committed",
             f"drawn by tools/summarise_runs.py at {head}" if head else
             "drawn by tools/summarise_runs.py"]
    if args.footer:
        parts.insert(0, args.footer)
    return "; ".join(parts)


def plot(args: Args) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if args.labels and len(args.labels) != len(args.runs):
        raise SystemExit(f"error: --labels: {len(args.labels)} names for {len(args.runs)} runs")
    names = args.labels or tuple(os.path.basename(os.path.normpath(run)) for run in args.runs)
    columns = min(3, len(args.keys))
    rows = -(-len(args.keys) // columns)
    height = 3.1 * rows + 1.0  # inches: the panels, the legend above them, the footer below
    fig, axes = plt.subplots(rows, columns, figsize=(4.4 * columns, height), squeeze=False)
    title_in = 0.35 if args.title else 0.0
    x_label = {"iteration": "iteration", "env_steps": "env steps (millions)",
               "wall_min": "wall time (min, compile included)"}[args.x]
    left_out = set()
    for index, (run, name) in enumerate(zip(args.runs, names)):  # one colour per run
        log = read_log(run)
        horizontal = {"iteration": [r["iteration"] for r in log],
                      "env_steps": [r.get("env_steps", 0) / 1e6 for r in log],
                      "wall_min": wall_minutes(log)}[args.x]
        for ax, key in zip(axes.flat, args.keys):
            if not acts_in(run, key):
                left_out.add(key)
                continue
            points = [(h, value_of(r, key)) for h, r in zip(horizontal, log)
                      if value_of(r, key) is not None]
            if not points:
                continue
            x, y = map(np.asarray, zip(*points))
            k = max(1, min(args.smooth, len(y)))
            y = np.convolve(y, np.ones(k) / k, mode="valid")
            ax.plot(x[k - 1:], y, color=f"C{index % 10}", label=name, linewidth=1.3)
    for ax, key in zip(axes.flat, args.keys):
        title, unit = PANELS.get(key, (key, ""))
        ax.set_title(title + (" *" if key in left_out else ""), fontsize=10)
        ax.set_ylabel(unit, fontsize=8)
        ax.set_xlabel(x_label, fontsize=8)
        ax.tick_params(labelsize=8)
        ax.grid(alpha=0.3)
    for ax in axes.flat[len(args.keys):]:
        ax.axis("off")
    handles = {}
    for ax in axes.flat:
        for handle, label in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(label, handle)
    ordered = [name for name in names if name in handles]
    legend_rows = -(-len(ordered) // 4)
    fig.legend([handles[name] for name in ordered], ordered, loc="upper center",
               ncol=min(len(ordered), 4), fontsize=9, frameon=False,
               bbox_to_anchor=(0.5, 1.0 - title_in / height))
    if args.title:
        fig.suptitle(args.title, fontsize=12, y=1.0 - 0.05 / height, va="top")
    note = footer_text(args)
    if left_out:
        note += "\n* a run is left out of this panel where the quantity plays no part in it"
    fig.text(0.01, 0.05 / height, note, fontsize=7, color="0.3", ha="left", va="bottom")
    top_in = title_in + 0.22 * legend_rows
    bottom_in = 0.3 + (0.15 if left_out else 0.0)
    fig.tight_layout(rect=(0, bottom_in / height, 1, 1 - top_in / height))
    fig.savefig(args.plot, dpi=110)
    plt.close(fig)
    print(f"wrote {args.plot}")


if __name__ == "__main__":
    cli_args = tyro.cli(Args)
    if cli_args.x not in ("iteration", "env_steps", "wall_min"):
        sys.exit(f"error: --x: choose iteration, env_steps or wall_min, got {cli_args.x!r}")
    if cli_args.labels and len(cli_args.labels) != len(cli_args.runs):
        sys.exit(f"error: --labels: {len(cli_args.labels)} names for {len(cli_args.runs)} runs")
    print(table(cli_args))
    if cli_args.plot:
        plot(cli_args)
    sys.exit(0)
