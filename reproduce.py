"""Reproducing the paper's evaluation end to end (Section 5, Figures 4 to 7).

Trains the four Aliengo variants (ours, ours without H-inf loss, ours without learnable
disturber, baseline) and the two A1 biped variants (ours, baseline), trains an attacker against
each Aliengo policy (Section 5.3), evaluates every Aliengo policy under every protocol (none,
continuous, sudden, attack) on every terrain (flat, rough slope, stairs, discrete), the biped
policies under the x and y impulses, and builds the paper-style figures, a summary table and a
timing record into one folder.

    python reproduce.py --budget cpu               # flat ground, 512 x 24 x 500 (hours)
    python reproduce.py --budget small             # this 2-core CPU, under an hour
    python reproduce.py --budget paper             # the paper's sizes (a GPU, days)
    python reproduce.py --budget tiny              # minutes: only proves the pipeline runs
    python reproduce.py --budget small --dry-run   # print the commands, run nothing
    python reproduce.py robustness --policy ours=a/policy.npz ours=b/policy.npz \
        baseline=c/policy.npz                      # the robustness protocol of issue 32

`reproduce.py robustness` (docs/robustness_protocol.md) compares given policies grouped by
variant, over their training seeds: learned attackers with eta held fixed (equally priced for
every policy), sudden pushes at a sweep of magnitudes and the paper's continuous forces, into
robustness.json, robustness.md and robustness.png.

Each step runs the repo's own script as a subprocess (its progress lines go to this terminal).
A step whose output already exists (a policy.npz of the asked iteration count, an
attacker.npz, a metrics.json) is skipped, so an interrupted run continues where it stopped;
--force reruns everything. Run names are reproduce_{budget}__...; training outputs go to runs/,
evaluation folders to runs/reproduce_{budget}/eval/, the figures to docs/reproduce_{budget}/.
"""

from __future__ import annotations

import contextlib
import dataclasses
import gzip
import importlib
import json
import os
import subprocess
import sys
import time
from typing import Optional

from run_utils import UserError  # a bad flag: one line, exit code 2 (every program's)
from run_utils import commit_and_date

REPO = os.path.dirname(os.path.abspath(__file__))

# Variants: the training scripts' --variant names, with the paper's names for the legends.
ALIENGO_VARIANTS = {
    "ours": "ours",
    "ours-no-hinf": "ours w/o H-inf loss",
    "ours-no-disturber": "ours w/o learnable disturber",
    "baseline": "baseline",
}
BIPED_VARIANTS = {"ours": "ours", "baseline": "baseline"}
ALIENGO_PROTOCOLS = ("none", "continuous", "sudden", "attack")
# The paper's figures use rough slopes, stairs and discrete height fields; flat for reference.
TERRAINS = ("flat", "rough_slope_up", "stairs_up", "discrete")
# The cpu budget's Aliengo recipe (docs/walking_cpu/combined_floor/, where plain PPO passes
# the walking test from iteration 400 on): 500 iterations, the action std bounded from 0.5
# down to 0.2 over iterations 250-350 (without the bound the mean action overshot its 1.0 m/s
# command: 1.3-1.5 m/s, docs/walking_cpu/noise_schedule/).
CPU_ITERATIONS = 500
CPU_ALIENGO_FLAGS = ("--final-action-std", "0.2")
TERRAIN_TITLES = {"flat": "flat", "rough_slope_up": "rough slopes", "stairs_up": "stairs",
                  "discrete": "discrete height field"}

# Sizes per budget. train / biped_train / attack: (num_envs, rollout_length, iterations);
# train_flags: more flags of the Aliengo training runs.
# train_terrain: the Aliengo's training floor (None: the script's default, the curriculum map);
# attack_terrain: the attackers'; terrains: the evaluation floors unless --terrains says;
# gain_forces: the attackers' force bounds (N) of the empirical H-infinity gain (fig_gain.png).
BUDGETS = {
    # The paper: 4096 envs x 100 steps, 5000 iterations (biped 10000), attackers 500 (Sec. 5).
    "paper": {"train": (4096, 100, 5000), "biped_train": (4096, 100, 10000),
              "attack": (4096, 100, 500), "seeds": 32, "episode_s": 20.0,
              "biped_episode_s": 20.0, "train_terrain": None, "attack_terrain": "curriculum",
              "terrains": TERRAINS, "gain_forces": (25, 50, 100)},
    # This 2-core CPU, on flat ground: CPU_ITERATIONS of 512 x 24 steps per policy
    # (docs/walking_cpu/), attackers of 128 x 24 x 100 steps, the
    # paper's evaluation (32 seeds of 20 s at 1.0 m/s). Hours per policy: run it over
    # sessions; finished steps are skipped and a stopped training resumes.
    "cpu": {"train": (512, 24, CPU_ITERATIONS), "biped_train": (512, 24, CPU_ITERATIONS),
            "attack": (128, 24, 100), "seeds": 32, "episode_s": 20.0, "biped_episode_s": 20.0,
            "train_terrain": "flat", "attack_terrain": "flat", "terrains": ("flat",),
            "gain_forces": (25, 50, 100), "train_flags": CPU_ALIENGO_FLAGS},
    # A 2-core CPU in under an hour: each process compiles for about a minute, so the runs are
    # short (training: 64 x 24 x 30 = 46k env steps per policy, about 1/45000 of the paper's).
    "small": {"train": (64, 24, 30), "biped_train": (64, 24, 30), "attack": (64, 24, 20),
              "seeds": 8, "episode_s": 10.0, "biped_episode_s": 20.0, "train_terrain": None,
              "attack_terrain": "curriculum", "terrains": TERRAINS, "gain_forces": ()},
    # Proves the pipeline, nothing else: 2 iterations, 3 seeds, episodes with one push.
    "tiny": {"train": (16, 8, 2), "biped_train": (16, 8, 2), "attack": (16, 8, 2),
             "seeds": 3, "episode_s": 4.6, "biped_episode_s": 5.4, "train_terrain": None,
             "attack_terrain": "curriculum", "terrains": TERRAINS, "gain_forces": (25, 100)},
}


@dataclasses.dataclass
class Args:
    budget: str = "small"
    """tiny (minutes: the pipeline only) | small (this CPU, under an hour) | paper (a GPU)"""
    out_dir: Optional[str] = None
    """figures, summary and timings; default docs/reproduce_{budget}"""
    terrains: Optional[tuple[str, ...]] = None
    """evaluation terrains (flat or tile types of envs/terrain.py); default the budget's (flat
    for cpu, flat and the paper's three for the others)"""
    difficulty: float = 0.5
    """difficulty of the evaluation terrains"""
    seed: int = 1
    """training seed of every policy and attacker"""
    eval_seed: int = 0
    """evaluate.py --seed"""
    dry_run: bool = False
    """print the commands and exit"""
    force: bool = False
    """rerun steps whose outputs exist"""
    skip_biped: bool = False
    """leave out the A1 biped (training and Figure 7)"""
    figures_only: bool = False
    """only rebuild the figures and summary.md from the evaluations there are"""


@dataclasses.dataclass
class Step:
    name: str
    command: list
    output: str  # the file whose existence means the step is done
    iterations: Optional[int] = None  # for policy files: the iteration the run must reach
    # for a metrics.json: the values its fields must hold to count as this step's (an
    # evaluation of other policies or attackers into the same folder is run again)
    expect: Optional[dict] = None
    # for an attacker: the evaluation it is trained for; once that is done, so is this step
    # (runs/ need not outlive the session that filled it for a later one to go on)
    needed_by: Optional["Step"] = None


def run_name(budget: str, robot: str, variant: str) -> str:
    return f"reproduce_{budget}__{robot}__{variant}"


def plan(args: Args) -> tuple[list, dict]:
    """The steps in order and where their results are."""
    b = BUDGETS[args.budget]
    py = sys.executable
    steps, where = [], {"aliengo": {}, "attackers": {}, "biped": {}, "eval": {}}

    def train(script: str, robot: str, variant: str, sizes: tuple, flags=()) -> str:
        envs, rollout, iterations = sizes
        name = run_name(args.budget, robot, variant)
        policy = os.path.join("runs", name, "policy.npz")
        steps.append(Step(f"train {robot} {variant}", [
            py, script, "--variant", variant, "--num-envs", str(envs),
            "--rollout-length", str(rollout), "--iterations", str(iterations),
            "--seed", str(args.seed), "--run-name", name, *flags,
            "--save-every", str(min(iterations, 50))], policy, iterations))
        return policy

    aliengo_flags = (("--terrain", b["train_terrain"]) if b["train_terrain"] else ()) + b.get(
        "train_flags", ())
    for variant in ALIENGO_VARIANTS:
        where["aliengo"][variant] = train("hinf_ppo_aliengo.py", "aliengo", variant, b["train"],
                                          aliengo_flags)
    if not args.skip_biped:
        for variant in BIPED_VARIANTS:
            where["biped"][variant] = train("hinf_ppo_a1_biped.py", "a1_biped", variant,
                                            b["biped_train"])
    have_attack = os.path.isfile(os.path.join(REPO, "attack_disturber.py"))
    where["attack_available"] = have_attack
    where["gain"] = {}  # force bound (N) -> {variant: attacker file}

    def attack(variant: str, policy: str, max_force: int) -> str:
        envs, rollout, iterations = b["attack"]
        suffix = "" if max_force == 100 else f"_{max_force}N"
        name = run_name(args.budget, "aliengo", variant) + "__attacker" + suffix
        attacker = os.path.join("runs", name, "attacker.npz")
        # one attacker per policy and force bound, on the budget's attack floor (the
        # curriculum map holds every terrain type)
        steps.append(Step(f"attack aliengo {variant}{suffix.replace('_', ' ')}", [
            py, "attack_disturber.py", "--policy", policy, "--iterations", str(iterations),
            "--max-force", str(max_force), "--num-envs", str(envs),
            "--rollout-length", str(rollout), "--terrain", b["attack_terrain"],
            "--seed", str(args.seed), "--run-name", name], attacker, iterations))
        return attacker

    if have_attack:
        for variant, policy in where["aliengo"].items():
            where["attackers"][variant] = attack(variant, policy, 100)
        for max_force in b["gain_forces"]:
            where["gain"][max_force] = {
                variant: where["attackers"][variant] if max_force == 100
                else attack(variant, policy, max_force)
                for variant, policy in where["aliengo"].items()}
    eval_root = os.path.join("runs", f"reproduce_{args.budget}", "eval")
    policies = list(where["aliengo"].values())
    labels = list(where["aliengo"])
    for terrain_name in args.terrains:
        for protocol in ALIENGO_PROTOCOLS:
            if protocol == "attack" and not have_attack:
                continue
            out = os.path.join(eval_root, f"{protocol}__{terrain_name}")
            where["eval"][(protocol, terrain_name)] = os.path.join(out, "metrics.json")
            command = [py, "evaluate.py", "--policy", *policies, "--labels", *labels,
                       "--protocol", protocol, "--terrain", terrain_name,
                       "--difficulty", str(args.difficulty), "--seeds", str(b["seeds"]),
                       "--episode-s", str(b["episode_s"]), "--seed", str(args.eval_seed),
                       "--out-dir", out]
            if protocol == "attack":
                command[command.index("--protocol"):command.index("--protocol")] = [
                    "--attacker", *where["attackers"].values()]
            steps.append(Step(f"evaluate {protocol} on {terrain_name}", command,
                              os.path.join(out, "metrics.json")))
    # The empirical H-infinity gain: each policy against its attackers of growing force bound,
    # on the first evaluation floor (the 100 N point is the attack protocol's evaluation there).
    where["gain_eval"], where["gain_terrain"] = {}, args.terrains[0]
    for max_force, attackers in where["gain"].items():
        if max_force == 100:
            where["gain_eval"][max_force] = where["eval"][("attack", args.terrains[0])]
            continue
        out = os.path.join(eval_root, f"attack_{max_force}N__{args.terrains[0]}")
        where["gain_eval"][max_force] = os.path.join(out, "metrics.json")
        steps.append(Step(f"evaluate attack {max_force} N on {args.terrains[0]}", [
            py, "evaluate.py", "--policy", *policies, "--labels", *labels,
            "--attacker", *attackers.values(), "--protocol", "attack",
            "--terrain", args.terrains[0], "--difficulty", str(args.difficulty),
            "--seeds", str(b["seeds"]), "--episode-s", str(b["episode_s"]),
            "--seed", str(args.eval_seed), "--out-dir", out], os.path.join(out, "metrics.json")))
    if not args.skip_biped:
        out = os.path.join(eval_root, "biped-impulse__flat")
        where["eval"][("biped-impulse", "flat")] = os.path.join(out, "metrics.json")
        steps.append(Step("evaluate biped impulses", [
            py, "evaluate.py", "--policy", *where["biped"].values(), "--labels",
            *where["biped"], "--protocol", "biped-impulse", "--axis", "both",
            "--seeds", str(b["seeds"]), "--episode-s", str(b["biped_episode_s"]),
            "--seed", str(args.eval_seed), "--out-dir", out], os.path.join(out, "metrics.json")))
    return steps, where


def has_run_folder(step: Step) -> bool:
    """The step trains into runs/NAME (--run-name NAME) and that folder exists already."""
    if "--run-name" not in step.command:
        return False
    name = step.command[step.command.index("--run-name") + 1]
    return os.path.isdir(os.path.join(REPO, "runs", name))


def read_json(path: str) -> Optional[dict]:
    """The JSON file at path, or its gzipped copy at path + ".gz" (as docs/ keeps large
    evaluations); None if neither exists."""
    if os.path.isfile(path):
        with open(path) as f:
            return json.load(f)
    if os.path.isfile(path + ".gz"):
        with gzip.open(path + ".gz", "rt") as f:
            return json.load(f)
    return None


def done(step: Step) -> bool:
    """The step's output exists; for a training or attack step, a policy or attacker at its
    iterations or past them (a run continued longer is not trained again); for an evaluation
    with expect, a metrics.json (or metrics.json.gz) of those policies, attackers and sizes;
    for a step needed_by an evaluation, that evaluation done."""
    if step.needed_by is not None and done(step.needed_by):
        return True
    path = os.path.join(REPO, step.output)
    if step.expect is not None:
        try:
            recorded = read_json(path)
        except (OSError, ValueError, EOFError):
            return False
        return recorded is not None and all(recorded.get(key) == value
                                            for key, value in step.expect.items())
    if not os.path.isfile(path):
        return False
    if step.iterations is None:
        return True
    import numpy as np

    try:
        with np.load(path, allow_pickle=False) as data:
            return json.loads(str(data["__meta__"])).get("iteration", -1) >= step.iterations
    except Exception:
        return False


def resumable(step: Step) -> Optional[str]:
    """The checkpoint of a training (or attack) step's run, if one was left by an earlier
    invocation."""
    if step.iterations is None:
        return None
    checkpoint = os.path.join(os.path.dirname(step.output), "checkpoint.npz")
    return checkpoint if os.path.isfile(os.path.join(REPO, checkpoint)) else None


def shell_line(command: list) -> str:
    import shlex

    return " ".join("python" if c == sys.executable else shlex.quote(c) for c in command)


# ---------------------------------------------------------------------------------------------
# Figures and the summary
# ---------------------------------------------------------------------------------------------


def load_result(path: str, names: dict) -> Optional[dict]:
    if not os.path.isfile(path):
        return None
    with open(path) as f:
        result = json.load(f)
    for run in result["runs"]:
        run["label"] = names.get(run["label"], run["label"])
    return result


def build_figures(args: Args, where: dict, out_dir: str) -> list:
    import evaluate

    plt = evaluate._pyplot()
    paths = []
    for protocol in ALIENGO_PROTOCOLS:
        results = [(t, load_result(os.path.join(REPO, where["eval"].get((protocol, t), "")),
                                   ALIENGO_VARIANTS)) for t in args.terrains]
        results = [(t, r) for t, r in results if r is not None]
        if not results:
            continue
        columns = 2 if len(results) == 4 else len(results)
        rows = -(-len(results) // columns)
        fig, axes = plt.subplots(rows, columns, figsize=(5.2 * columns, 3.0 * rows + 0.6),
                                 squeeze=False, sharey=True)
        for k, ax in enumerate(axes.flat):
            if k >= len(results):
                ax.set_visible(False)
                continue
            terrain_name, result = results[k]
            evaluate.draw_tracking(ax, result, result["runs"],
                                   TERRAIN_TITLES.get(terrain_name, terrain_name),
                                   show_force=False)
            if k % columns:
                ax.set_ylabel("")
        handles, labels = axes[0][0].get_legend_handles_labels()
        # about three entries fit the width of one panel: one terrain (the cpu budget) wraps
        # the legend and the title instead of cutting them off at the figure's edges
        legend_columns = min(len(labels), 3 * columns)
        fig.legend(handles, labels, loc="lower center", ncol=legend_columns, fontsize=8,
                   frameon=False)
        first = results[0][1]
        separator = "\n" if columns == 1 else " "
        fig.suptitle(f"{PROTOCOL_TITLES[protocol]}{separator}({args.budget} budget: "
                     f"{first['seeds']} seeds, mean and 95% CI)", fontsize=10)
        fig.tight_layout(rect=(0, 0.12 if len(labels) > legend_columns else 0.06, 1, 1))
        fig.text(0.01, 0.005, evaluate.footer(first), fontsize=6, color="0.3")
        path = os.path.join(out_dir, f"fig_{protocol}.png")
        fig.savefig(path, dpi=120, bbox_inches="tight")
        plt.close(fig)
        paths.append(path)
    gain = gain_points(where)
    if gain:
        attackers = f"attackers of {', '.join(map(str, where['gain']))} N on {args.terrains[0]}"
        paths.append(gain_figure(gain, attackers, os.path.join(out_dir, "fig_gain.png")))
    biped = load_result(os.path.join(REPO, where["eval"].get(("biped-impulse", "flat"), "")),
                        BIPED_VARIANTS)
    if biped is not None:
        fig, ax = plt.subplots(figsize=(5, 3.6))
        evaluate.draw_fall_bars(ax, biped["runs"], f"A1 biped: 100-150 N for 0.2 s every 5 s "
                                                   f"({biped['seeds']} x {biped['episode_s']:g} s)")
        path = os.path.join(out_dir, "fig_biped_falls.png")
        evaluate.save_figure(fig, path, evaluate.footer(biped))
        paths.append(path)
    return paths


TRAINING_MAX_FORCE_N = 100.0  # the Aliengo script's --max-force: the unit of ||d|| in eta ||d||


def final_eta(policy: str) -> Optional[float]:
    """The eta a policy's run ended training with (the last record of its metrics.jsonl, or of
    the metrics.jsonl.gz a committed run keeps)."""
    path = os.path.join(REPO, os.path.dirname(policy), "metrics.jsonl")
    if not os.path.isfile(path):
        path += ".gz"
        if not os.path.isfile(path):
            return None
    with (gzip.open(path, "rt") if path.endswith(".gz") else open(path)) as f:
        lines = [line for line in f if line.strip()]
    if not lines:
        return None
    last = json.loads(lines[-1])
    return last.get("hinf/eta", last.get("eta"))


def gain_figure(gain: dict, attackers: str, path: str) -> str:
    """Mean cost against mean attacker force per policy (gain_points' points), each with its
    eta-optimal bound C = eta ||d|| dashed in its colour; a footer says when it was drawn."""
    import evaluate

    plt = evaluate._pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 5.6))
    for k, (variant, points) in enumerate(gain.items()):
        colour, name = f"C{k}", ALIENGO_VARIANTS.get(variant, variant)
        force = [p["force_N"]["mean"] for p in points]
        ax.errorbar(force, [p["cost"]["mean"] for p in points],
                    xerr=[p["force_N"]["ci95"] or 0.0 for p in points],
                    yerr=[p["cost"]["ci95"] or 0.0 for p in points], color=colour,
                    marker="o", capsize=3, label=f"{name}: mean, 95% CI over episodes")
        eta = points[0]["eta"]
        if eta is not None:  # the eta-optimal bound C <= eta ||d||, ||d|| in units of 100 N
            top = max(force) * 1.1
            ax.plot([0, top], [0, eta * top / TRAINING_MAX_FORCE_N], color=colour, ls="--",
                    lw=1, label=f"{name}: eta ||d||, its final eta {eta:.2f}")
    ax.set_xlabel("mean attacker force ||d|| (N)")
    ax.set_ylabel("mean cost C per step (R_task_max - R_task)")
    ax.set_title(f"Empirical H-infinity gain: {attackers}", fontsize=9)
    handles, labels = ax.get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=2, fontsize=7, frameon=False,
               bbox_to_anchor=(0.5, 0.03))
    commit, date = commit_and_date()
    fig.text(0.01, 0.005, f"drawn by reproduce.py at {commit}, {date}", fontsize=6, color="0.3")
    fig.tight_layout(rect=(0, 0.07 + 0.035 * -(-len(labels) // 2), 1, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def gain_points(where: dict) -> dict:
    """{variant: [{max_force, force_N, cost, eta, cost_none}, ...]} from the gain evaluations
    there are, force_N and cost each {"mean", "ci95"} over seeds; cost_none is the policy's
    mean cost without force on the same floor (None before that evaluation)."""
    unpushed = load_result(os.path.join(REPO, where["eval"].get(
        ("none", where.get("gain_terrain")), "")), {})
    cost_none = {run["label"]: run["aggregate"]["mean_cost"]["mean"]
                 for run in (unpushed or {"runs": []})["runs"]}
    points = {}
    for max_force, path in sorted(where.get("gain_eval", {}).items()):
        result = load_result(os.path.join(REPO, path), {})
        if result is None:
            continue
        for run in result["runs"]:
            a = run["aggregate"]
            points.setdefault(run["label"], []).append({
                "max_force": max_force, "force_N": a["mean_force_N"], "cost": a["mean_cost"],
                "eta": final_eta(where["aliengo"][run["label"]]),
                "cost_none": cost_none.get(run["label"])})
    return points


PROTOCOL_TITLES = {
    "none": "No disturbance",
    "continuous": "Continuous random forces 0-100 N (Fig. 4)",
    "sudden": "Sudden 150 N pushes, 0.5 s every 4 s (Fig. 5)",
    "attack": "Trained attackers, up to 100 N (Fig. 6)",
}


def fmt(aggregate: dict, name: str, digits: int = 2) -> str:
    value = aggregate[name]
    if value["mean"] is None:
        return "-"
    ci = f" ± {value['ci95']:.{digits}f}" if value["ci95"] is not None else ""
    return f"{value['mean']:.{digits}f}{ci}"


def summary_table(args: Args, where: dict) -> str:
    lines = ["| protocol | terrain | policy | forward velocity (m/s) | tracking error (m/s) | "
             "fell | time to first fall (s) | cost C |",
             "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: |"]
    for protocol in ALIENGO_PROTOCOLS:
        for terrain_name in args.terrains:
            result = load_result(os.path.join(REPO, where["eval"].get((protocol, terrain_name),
                                                                        "")), ALIENGO_VARIANTS)
            if result is None:
                continue
            for run in result["runs"]:
                a = run["aggregate"]
                lines.append(f"| {protocol} | {terrain_name} | {run['label']} | "
                             f"{fmt(a, 'mean_vx')} | {fmt(a, 'tracking_error')} | "
                             f"{fmt(a, 'fell')} | {fmt(a, 'time_to_first_fall_s', 1)} | "
                             f"{fmt(a, 'mean_cost')} |")
    gain = gain_points(where)
    if gain:
        lines += ["", "Empirical H-infinity gain (attackers of growing force bound): C / ||d|| "
                      "with ||d|| in units of 100 N, against the eta the policy ended training "
                      "with (eta-optimal: C / ||d|| below eta). C_none is the policy's cost "
                      "without force on the same floor, so (C - C_none) / ||d|| is the cost the "
                      "attacker adds per unit of force, without the policy's own tracking "
                      "error.", "",
                  # (a table cell's "|" is escaped: "||d||" would split the cell)
                  "| policy | attacker bound (N) | mean force (N) | mean cost C | "
                  "C / \\|\\|d\\|\\| | (C - C_none) / \\|\\|d\\|\\| | "
                  "eta at the end of training |",
                  "| --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
        for variant, points in gain.items():
            for p in points:
                force_norm = max(p["force_N"]["mean"] / TRAINING_MAX_FORCE_N, 1e-9)
                added = ("-" if p["cost_none"] is None
                         else f"{(p['cost']['mean'] - p['cost_none']) / force_norm:.3f}")
                eta = "-" if p["eta"] is None else f"{p['eta']:.3f}"
                lines.append(f"| {ALIENGO_VARIANTS[variant]} | {p['max_force']} | "
                             f"{fmt(p, 'force_N', 1)} | {fmt(p, 'cost', 3)} | "
                             f"{p['cost']['mean'] / force_norm:.3f} | {added} | {eta} |")
    biped = load_result(os.path.join(REPO, where["eval"].get(("biped-impulse", "flat"), "")),
                        BIPED_VARIANTS)
    if biped is not None:
        lines += ["", "| biped push axis | policy | falls per episode | stood-up fraction | "
                      "cost C |", "| --- | --- | ---: | ---: | ---: |"]
        for run in biped["runs"]:
            a = run["aggregate"]
            lines.append(f"| {run['axis']} | {run['label']} | {fmt(a, 'falls')} | "
                         f"{fmt(a, 'stood_up_fraction')} | {fmt(a, 'mean_cost')} |")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------
# main
# ---------------------------------------------------------------------------------------------


# the programs the steps run, by file: each checks its own flags (validate) before any work
PROGRAMS = {"hinf_ppo_aliengo.py": "hinf_ppo_aliengo", "hinf_ppo_a1_biped.py": "hinf_ppo_a1_biped",
            "attack_disturber.py": "attack_disturber", "evaluate.py": "evaluate"}


def check_steps(steps: list) -> None:
    """Every step's flags through its own program's checks, before the first step runs: a
    mistake (an unknown terrain in --terrains, a budget that does not fit a script) is one line
    now, not a failure after hours of training."""
    import tyro

    with contextlib.chdir(REPO):  # the steps run there; their paths are relative to it
        for step in steps:
            module = importlib.import_module(PROGRAMS[os.path.basename(step.command[1])])
            try:
                with open(os.devnull, "w") as quiet, contextlib.redirect_stderr(quiet):
                    args = tyro.cli(module.Args, args=step.command[2:])  # (tyro's own message)
                module.validate(args)
            except SystemExit:
                raise UserError(f"step '{step.name}': its program does not accept "
                                f"{shell_line(step.command[2:])}") from None
            except module.UserError as error:
                raise UserError(f"step '{step.name}': {error}") from None


def main(args: Args) -> int:
    if args.budget not in BUDGETS:
        raise UserError(f"--budget: choose one of {', '.join(BUDGETS)}, got {args.budget!r}")
    if args.terrains is None:
        args.terrains = BUDGETS[args.budget]["terrains"]
    if not 0.0 <= args.difficulty <= 1.0:  # (nan fails this too)
        raise UserError(f"--difficulty: must be in [0, 1], got {args.difficulty}")
    if not args.terrains or len(set(args.terrains)) != len(args.terrains):
        raise UserError(f"--terrains: give one or more different terrains, got {args.terrains}")
    for name, value in (("seed", args.seed), ("eval_seed", args.eval_seed)):
        if not 0 <= value < 2**32:
            raise UserError(f"--{name.replace('_', '-')}: must be in [0, 2^32), got {value}")
    out_dir = args.out_dir or os.path.join("docs", f"reproduce_{args.budget}")
    if os.path.exists(out_dir) and not os.path.isdir(out_dir):
        raise UserError(f"--out-dir: {out_dir} is a file, not a folder")
    steps, where = plan(args)
    check_steps(steps)
    if not where["attack_available"]:
        print("note: attack_disturber.py is not in this checkout: no attackers are trained and "
              "the attack protocol (Fig. 6) is left out", flush=True)
    if args.dry_run:
        for step in steps:
            print(f"# {step.name}{' (done)' if done(step) else ''}\n{shell_line(step.command)}")
        return 0
    os.makedirs(out_dir, exist_ok=True)
    if args.figures_only:
        figures = build_figures(args, where, out_dir)
        write_summary(args, where, out_dir)
        print("wrote " + ", ".join(figures + [os.path.join(out_dir, "summary.md")]), flush=True)
        return 0
    record_path = os.path.join(out_dir, "reproduce.json")
    started = time.time()
    timings, failed = run_steps(steps, args.force, previous_timings(record_path))
    if failed:
        write_record(args, out_dir, timings, time.time() - started, complete=False)
        return 1
    figures = build_figures(args, where, out_dir)
    write_summary(args, where, out_dir)
    total = time.time() - started
    write_record(args, out_dir, timings, total, complete=True)
    print(f"done in {total / 60:.1f} min: " + ", ".join(figures + [
        os.path.join(out_dir, "summary.md"), os.path.join(out_dir, "reproduce.json")]), flush=True)
    return 0


def previous_timings(record_path: str) -> dict:
    """{step name: its timing record} of the steps an earlier invocation ran (a step done then
    keeps its recorded time)."""
    if not os.path.isfile(record_path):
        return {}
    with open(record_path) as f:
        return {s["step"]: s for s in json.load(f).get("steps", []) if "wall_s" in s}


def run_steps(steps: list, force: bool, previous: dict) -> tuple[list, Optional[str]]:
    """Runs the steps in order, each its program as a subprocess, skipping those done (unless
    force); a stopped training or attack continues from its checkpoint. Prints a progress line
    per step. Returns (timings, the name of the step that failed or None); a failure stops."""
    timings = []
    started = time.time()
    for i, step in enumerate(steps, 1):
        if not force and done(step):
            print(f"[{i}/{len(steps)}] {step.name}: done already ({step.output})", flush=True)
            timings.append(dict(previous.get(step.name, {"step": step.name}), skipped=True))
            continue
        checkpoint = resumable(step)
        if checkpoint and not force:  # a training run stopped before its last iteration
            step = dataclasses.replace(step, command=step.command + ["--resume", checkpoint])
        elif has_run_folder(step):  # rerun or unfinished: the old folder is moved aside
            step = dataclasses.replace(step, command=step.command + ["--start-over"])
        print(f"[{i}/{len(steps)}] {step.name}: {shell_line(step.command)}", flush=True)
        t0 = time.time()
        code = subprocess.call(step.command, cwd=REPO)
        elapsed = time.time() - t0
        timings.append({"step": step.name, "command": shell_line(step.command),
                        "wall_s": round(elapsed, 1), "exit_code": code})
        print(f"[{i}/{len(steps)}] {step.name}: exit {code} after {elapsed:.0f} s "
              f"({(time.time() - started) / 60:.1f} min in all)", flush=True)
        if code != 0:
            print(f"error: step '{step.name}' failed (exit {code}); fix it and rerun: finished "
                  f"steps are skipped", file=sys.stderr)
            return timings, step.name
    return timings, None


def write_summary(args: Args, where: dict, out_dir: str):
    with open(os.path.join(out_dir, "summary.md"), "w") as f:
        f.write(f"# reproduce.py --budget {args.budget}\n\nMean and 95% CI (Student t) over "
                f"{BUDGETS[args.budget]['seeds']} seeds; terrain difficulty {args.difficulty}."
                f"\n\n" + summary_table(args, where))


def write_record(args: Args, out_dir: str, timings: list, total_s: float, complete: bool):
    record = {"budget": args.budget, "sizes": BUDGETS[args.budget], "terrains": args.terrains,
              "difficulty": args.difficulty, "seed": args.seed, "complete": complete,
              "this_invocation_wall_s": round(total_s, 1),
              "steps_wall_s": round(sum(s.get("wall_s", 0.0) for s in timings), 1),
              "steps": timings}
    with open(os.path.join(out_dir, "reproduce.json"), "w") as f:
        json.dump(record, f, indent=1)


# ---------------------------------------------------------------------------------------------
# The robustness protocol (issue 32): attackers of one fixed price, sudden pushes of growing
# magnitude, the paper's continuous forces; variants compared over their training seeds
# ---------------------------------------------------------------------------------------------

# The metrics the figure draws: (per-episode metric of evaluate.py, title, unit)
ROBUSTNESS_METRICS = (("fell", "episodes with a fall", "fraction of episodes"),
                      ("time_to_first_fall_s", "time to first fall", "s (no fall: episode length)"),
                      ("tracking_error", "tracking error", "|vx - command| (m/s)"),
                      ("mean_cost", "cost C", "mean cost per step"))
# also in the table and the JSON: the applied force (the attacker's choice under attack)
ROBUSTNESS_TABLE_METRICS = ROBUSTNESS_METRICS + (("mean_force_N", "applied force", "N"),)
INTERVALS = {
    "over_training_seeds": "variants: mean over the variant's policies (its training seeds, n = "
                           "policies) of each policy's mean over its evaluation episodes; "
                           "+- the 95% Student t half-width over those policies, "
                           "t_{0.975, n-1} s / sqrt(n) (none with one policy); p: Welch's "
                           "t-test of the policies' means against the reference variant's",
    "over_evaluation_episodes": "policies: mean and 95% Student t half-width over one policy's "
                                "evaluation episodes (under attack, its episodes against all "
                                "its attackers pooled): the spread of one policy's evaluation, "
                                "not a comparison between variants",
}
VARIANT_NAME = "letters, digits, _ . -"


@dataclasses.dataclass
class RobustnessArgs:
    policy: tuple[str, ...] = ()
    """the policies, each VARIANT=PATH (a variant's several policies are its training seeds),
    or PATH alone: the variant its policy.npz records (the Aliengo's only)"""
    eta: tuple[float, ...] = (0.5, 1.0, 2.0)
    """the attackers' fixed prices of force (attack_disturber.py --fixed-eta --eta): cost per
    unit of ||d|| = force / --attack-max-force, the same for every policy"""
    attacker_seeds: tuple[int, ...] = (1, 2)
    """attack_disturber.py --seed: one attacker per policy, eta and seed"""
    attack_sizes: tuple[int, int, int] = (128, 24, 100)
    """each attacker's num_envs, rollout_length and iterations: the cpu budget's (minutes each
    on this 2-core CPU, docs/robustness_protocol.md); the paper's are 4096 100 500"""
    attack_max_force: float = 100.0
    """the attackers' force bound, N"""
    push_force: tuple[float, ...] = (50.0, 75.0, 100.0, 125.0, 150.0)
    """the sudden pushes' magnitudes, N (0.5 s every 4 s; evaluate.py --push-force)"""
    seeds: int = 32
    """evaluation episodes per policy and condition (the paper: 32)"""
    episode_s: float = 20.0
    """evaluation episode length, s"""
    terrain: str = "flat"
    """the floor of the attackers' training and of every evaluation: flat or one tile type"""
    difficulty: float = 0.5
    """difficulty of a tile-type --terrain"""
    eval_seed: int = 0
    """evaluate.py --seed"""
    reference: str = "ours"
    """the variant every other is tested against (Welch's t-test)"""
    out_dir: str = os.path.join("runs", "robustness")
    """robustness.json, robustness.md, robustness.png and the evaluations (eval/); the
    attackers go to runs/robustness__{variant}__{hash}__eta{eta}__seed{seed}/"""
    dry_run: bool = False
    """print the commands (marking those done) and exit"""
    force: bool = False
    """rerun steps whose outputs exist"""
    report_only: bool = False
    """only rebuild robustness.json, .md and .png from the evaluations there are"""


def read_policy_meta(path: str) -> dict:
    """The __meta__ of the policy file at path (relative to the repository)."""
    import numpy as np

    try:
        with np.load(os.path.join(REPO, path), allow_pickle=False) as data:
            return json.loads(str(data["__meta__"]))
    except Exception:
        raise UserError(f"--policy: {path} is not a policy file (policy.npz of "
                        f"hinf_ppo_aliengo.py)") from None


def policy_variants(specs) -> list:
    """[(variant, path), ...] from --policy's VARIANT=PATH (or PATH: the file's variant)."""
    import re

    pairs, seen = [], {}
    for spec in specs:
        variant, equals, path = spec.partition("=")
        if not equals:
            variant, path = "", spec
        if not path:
            raise UserError(f"--policy: {spec!r} names no file (VARIANT=PATH or PATH)")
        if not os.path.isfile(os.path.join(REPO, path)):
            raise UserError(f"--policy: no policy file at {path}")
        meta = read_policy_meta(path)
        if meta.get("robot") != "aliengo":
            raise UserError(f"--policy: {path} is a {meta.get('robot')} policy; the protocol's "
                            f"attackers, pushes and forces are the Aliengo's")
        if not equals:
            variant = meta.get("variant") or ""
            if not variant:
                raise UserError(f"--policy: {path} records no variant; give VARIANT={path}")
        if not re.fullmatch(r"[A-Za-z0-9_.-]+", variant):
            raise UserError(f"--policy: a variant name is {VARIANT_NAME}, got {variant!r}")
        with open(os.path.join(REPO, path), "rb") as f:
            content = f.read()
        if content in seen:
            raise UserError(f"--policy: {path} is given twice (the same policy file)")
        seen[content] = path
        pairs.append((variant, path))
    return pairs


def policy_labels(pairs: list) -> list:
    """VARIANT.K for the K-th policy of each variant (from 1), in the order given."""
    counts, labels = {}, []
    for variant, _ in pairs:
        counts[variant] = counts.get(variant, 0) + 1
        labels.append(f"{variant}.{counts[variant]}")
    return labels


def attacker_run_name(variant: str, policy: str, eta: float, seed: int,
                      args: RobustnessArgs) -> str:
    """runs/ folder of one attacker: the hash covers the policy file's bytes and everything of
    the attack but eta, its seed and its iterations (a longer attack continues the shorter)."""
    import hashlib

    digest = hashlib.sha1()
    with open(os.path.join(REPO, policy), "rb") as f:
        digest.update(f.read())
    digest.update(json.dumps([args.attack_sizes[0], args.attack_sizes[1],
                              float(args.attack_max_force), args.terrain,
                              float(args.difficulty)]).encode())
    return f"robustness__{variant}__{digest.hexdigest()[:10]}__eta{eta:g}__seed{seed}"


def validate_robustness(args: RobustnessArgs) -> list:
    """The flags' own checks (each step's program checks the rest before the first step):
    [(variant, path), ...]."""
    import math

    from run_utils import check_seed, output_problem

    if not args.policy:
        raise UserError("--policy: give the policies, each VARIANT=PATH")
    for name in ("eta", "attacker_seeds", "push_force"):
        values = getattr(args, name)
        if not values or len(set(values)) != len(values):
            raise UserError(f"--{name.replace('_', '-')}: give one or more different values, "
                            f"got {' '.join(map(str, values)) or 'none'}")
    for eta in args.eta:
        if not (math.isfinite(eta) and eta > 0.0):
            raise UserError(f"--eta: must be positive and finite, got {eta}")
    for seed in args.attacker_seeds:
        check_seed(seed, "attacker_seeds")
    check_seed(args.eval_seed, "eval_seed")
    if min(args.attack_sizes) < 1:
        raise UserError(f"--attack-sizes: num_envs, rollout_length and iterations must be >= "
                        f"1, got {' '.join(map(str, args.attack_sizes))}")
    problem = output_problem(args.out_dir, folder=True)
    if problem:
        raise UserError(f"--out-dir: {problem}")
    pairs = policy_variants(args.policy)
    variants = {variant for variant, _ in pairs}
    if args.reference not in variants:
        raise UserError(f"--reference: no policy of variant {args.reference!r}; the variants "
                        f"are {', '.join(sorted(variants))}")
    return pairs


def robustness_plan(args: RobustnessArgs, pairs: list) -> tuple[list, dict]:
    """The steps in order and where their results are. Each variant's policies are evaluated
    together, apart from the other variants' (a policy's episodes do not depend on its
    company), so adding a variant runs only its own steps: per variant the pushes and the
    forces first, then per eta and attacker seed, per variant, its attackers and their
    evaluation."""
    py = sys.executable
    labels = policy_labels(pairs)
    variants = list(dict.fromkeys(variant for variant, _ in pairs))
    members = {variant: [(label, path) for label, (v, path) in zip(labels, pairs)
                         if v == variant] for variant in variants}
    envs, rollout, iterations = args.attack_sizes
    steps = []
    where = {"labels": labels, "variants": {label: v for label, (v, _) in zip(labels, pairs)},
             "policies": dict(zip(labels, (path for _, path in pairs))), "sudden": [],
             "continuous": [], "attack": {}, "attackers": {}}

    def evaluation(variant: str, name: str, protocol: str, flags: list,
                   attackers: tuple = ()) -> Step:
        out = os.path.join(args.out_dir, "eval", variant, name)
        paths = [path for _, path in members[variant]]
        names = [label for label, _ in members[variant]]
        command = [py, "evaluate.py", "--policy", *paths, "--labels", *names,
                   "--protocol", protocol, *flags, "--terrain", args.terrain,
                   "--difficulty", str(args.difficulty), "--seeds", str(args.seeds),
                   "--episode-s", str(args.episode_s), "--seed", str(args.eval_seed),
                   "--out-dir", out]
        # the recorded fields that make an existing metrics.json this step's
        expect = {"protocol": protocol, "policies": paths, "labels": names,
                  "attackers": list(attackers), "seeds": args.seeds,
                  "episode_s": float(args.episode_s), "terrain": args.terrain,
                  "difficulty": float(args.difficulty), "seed": args.eval_seed}
        if protocol == "sudden":
            expect["push_force_N"] = [float(f) for f in args.push_force]
        return Step(f"evaluate {variant} {name}", command, os.path.join(out, "metrics.json"),
                    expect=expect)

    for variant in variants:
        steps.append(evaluation(variant, "sudden_sweep", "sudden", [
            "--push-force", *(f"{f:g}" for f in args.push_force)]))
        where["sudden"].append(steps[-1].output)
        steps.append(evaluation(variant, "continuous", "continuous", []))
        where["continuous"].append(steps[-1].output)
    for eta in args.eta:
        for seed in args.attacker_seeds:
            for variant in variants:
                attacks = []
                for label, path in members[variant]:
                    name = attacker_run_name(variant, path, eta, seed, args)
                    attacker = os.path.join("runs", name, "attacker.npz")
                    attacks.append(Step(f"attack {label} (eta {eta:g}, seed {seed})", [
                        py, "attack_disturber.py", "--policy", path, "--fixed-eta", "--eta",
                        str(eta), "--seed", str(seed), "--max-force",
                        str(args.attack_max_force), "--num-envs", str(envs),
                        "--rollout-length", str(rollout), "--iterations", str(iterations),
                        "--terrain", args.terrain, "--terrain-difficulty",
                        str(args.difficulty), "--run-name", name], attacker, iterations))
                    where["attackers"][(label, eta, seed)] = attacker
                attackers = tuple(step.output for step in attacks)
                attack_evaluation = evaluation(variant, f"attack_eta{eta:g}_seed{seed}",
                                               "attack", ["--attacker", *attackers], attackers)
                steps += [dataclasses.replace(step, needed_by=attack_evaluation)
                          for step in attacks]
                steps.append(attack_evaluation)
                where["attack"].setdefault((eta, seed), []).append(attack_evaluation.output)
    return steps, where


def welch_p(a, b) -> Optional[float]:
    """Two-sided p-value of Welch's t-test (unequal variances) of the means of a and b; None
    with fewer than two values in either or no spread in both."""
    import warnings

    import numpy as np
    from scipy import stats

    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.size < 2 or b.size < 2 or a.var(ddof=1) + b.var(ddof=1) == 0.0:
        return None
    with warnings.catch_warnings():  # policies of one variant may agree exactly (all fell)
        warnings.simplefilter("ignore", RuntimeWarning)
        return float(stats.ttest_ind(a, b, equal_var=False).pvalue)


def compare_variants(values: dict, reference: str) -> dict:
    """{variant: [one value per policy (training seed)]} -> {variant: mean, ci95, low, high,
    std, n (over training seeds: evaluate.confidence_interval) and welch_p against the
    reference variant (None for the reference itself)}."""
    import evaluate

    out = {}
    for variant, per_policy in values.items():
        stats_ = evaluate.confidence_interval(per_policy)
        stats_["welch_p"] = (None if variant == reference or reference not in values
                             else welch_p(per_policy, values[reference]))
        out[variant] = stats_
    return out


def load_metrics(path: Optional[str]) -> Optional[dict]:
    return read_json(os.path.join(REPO, path)) if path else None


def robustness_conditions(where: dict) -> list:
    """[(protocol, x, {label: [runs]}), ...] of the evaluations there are: x the push magnitude
    (N) of the sudden sweep, None for the continuous forces, the eta of the attackers (the runs
    of a label: one per attacker seed)."""
    def runs_of(paths: list) -> list:  # the runs of the variants' evaluations there are
        results = [load_metrics(path) for path in paths]
        return [run for result in results if result is not None for run in result["runs"]]

    conditions = []
    sweep = runs_of(where["sudden"])
    for magnitude in dict.fromkeys(run["push_force_N"] for run in sweep):
        conditions.append(("sudden", magnitude, {
            run["label"]: [run] for run in sweep if run["push_force_N"] == magnitude}))
    continuous = runs_of(where["continuous"])
    if continuous:
        conditions.append(("continuous", None, {run["label"]: [run] for run in continuous}))
    by_eta = {}
    for (eta, _), paths in where["attack"].items():
        for run in runs_of(paths):
            by_eta.setdefault(eta, {}).setdefault(run["label"], []).append(run)
    conditions += [("attack", eta, runs) for eta, runs in by_eta.items()]
    return conditions


def summarise_condition(runs_by_label: dict, where: dict, reference: str) -> dict:
    """One condition's per-policy metrics (intervals over its evaluation episodes) and
    per-variant metrics (intervals over training seeds, Welch p against the reference)."""
    import numpy as np

    import evaluate

    policies = {}
    for label, runs in runs_by_label.items():
        entry = {"variant": where["variants"].get(label), "policy": runs[0]["policy"],
                 "attackers": [run["attacker"] for run in runs if run.get("attacker")],
                 "episodes": sum(len(run["per_seed"]["fell"]) for run in runs)}
        for name, _, _ in ROBUSTNESS_TABLE_METRICS:
            pooled = np.concatenate([np.asarray(run["per_seed"][name], np.float64)
                                     for run in runs])
            ci = evaluate.confidence_interval(pooled)
            entry[name] = {"mean": ci["mean"], "ci95_over_episodes": ci["ci95"], "n": ci["n"]}
        policies[label] = entry
    variants = {}
    for name, _, _ in ROBUSTNESS_TABLE_METRICS:
        values = {}
        for entry in policies.values():
            values.setdefault(entry["variant"], []).append(entry[name]["mean"])
        for variant, stats_ in compare_variants(values, reference).items():
            variants.setdefault(variant, {"n_policies": stats_["n"]})[name] = {
                "mean": stats_["mean"], "ci95_over_training_seeds": stats_["ci95"],
                "low": stats_["low"], "high": stats_["high"], "std": stats_["std"],
                "welch_p_vs_reference": stats_["welch_p"]}
    return {"variants": variants, "policies": policies}


def robustness_report(args: RobustnessArgs, where: dict, steps_timing: list) -> dict:
    commit, date = commit_and_date()
    conditions = []
    for protocol, x, runs in robustness_conditions(where):
        condition = {"protocol": protocol}
        if protocol == "sudden":
            condition["push_force_N"] = x
        elif protocol == "attack":
            condition["eta"] = x
            condition["attacker_max_force_N"] = args.attack_max_force
        conditions.append(condition | summarise_condition(runs, where, args.reference))
    return {
        "what": "The robustness protocol of issue 32: attackers of a fixed eta (equally priced "
                "for every policy), sudden pushes of growing magnitude for 0.5 s every 4 s, "
                "the paper's continuous 0-100 N forces (Section 5.1)",
        "commit": commit, "date": date, "reference": args.reference,
        "intervals": INTERVALS,
        "variants": {variant: [where["policies"][label] for label in where["labels"]
                               if where["variants"][label] == variant]
                     for variant in dict.fromkeys(where["variants"].values())},
        "labels": where["policies"],
        "sizes": {"eta": list(args.eta), "attacker_seeds": list(args.attacker_seeds),
                  "attack_num_envs": args.attack_sizes[0],
                  "attack_rollout_length": args.attack_sizes[1],
                  "attack_iterations": args.attack_sizes[2],
                  "attack_max_force_N": args.attack_max_force,
                  "push_force_N": list(args.push_force), "seeds": args.seeds,
                  "episode_s": args.episode_s, "terrain": args.terrain,
                  "difficulty": args.difficulty, "eval_seed": args.eval_seed},
        "conditions": conditions,
        "steps": steps_timing,
    }


def condition_name(condition: dict) -> str:
    if condition["protocol"] == "sudden":
        return f"sudden {condition['push_force_N']:g} N"
    if condition["protocol"] == "attack":
        return f"attack, eta {condition['eta']:g}"
    return "continuous 0-100 N"


def format_value(value: dict, interval: str, digits: int, with_p: bool = False) -> str:
    if value["mean"] is None:
        return "-"
    text = f"{value['mean']:.{digits}f}"
    if value[interval] is not None:
        text += f" ± {value[interval]:.{digits}f}"
    p = value.get("welch_p_vs_reference")
    if with_p and p is not None:
        text += f" (p {p:.2g})"
    return text


ROBUSTNESS_DIGITS = {"fell": 2, "time_to_first_fall_s": 1, "tracking_error": 3, "mean_cost": 3,
                     "mean_force_N": 1}
ROBUSTNESS_COLUMNS = {"fell": "fell (fraction of episodes)",
                      "time_to_first_fall_s": "time to first fall (s; no fall: the episode)",
                      "tracking_error": "tracking error (m/s)", "mean_cost": "cost C per step",
                      "mean_force_N": "applied force, mean over the episode (N)"}


def sentence(text: str) -> str:
    return text[:1].upper() + text[1:] + "."


def robustness_markdown(report: dict) -> str:
    header = ("| condition | {what} | n | " + " | ".join(
        ROBUSTNESS_COLUMNS[name] for name, _, _ in ROBUSTNESS_TABLE_METRICS) + " |")
    rule = "| --- | --- | ---: | " + " | ".join("---:" for _ in ROBUSTNESS_TABLE_METRICS) + " |"
    lines = [f"# Robustness protocol ({report['commit']}, {report['date']})", "",
             report["what"] + ". Each policy meets the same evaluation episodes (seeds) in "
             "every condition.", "",
             "Variants: " + "; ".join(f"{variant}: {', '.join(paths)}"
                                      for variant, paths in report["variants"].items()) + ".",
             "", f"Sizes: {json.dumps(report['sizes'])}", "",
             f"## Variants: mean ± 95% t-interval over training seeds (n policies); "
             f"p: Welch's t-test against {report['reference']}", "",
             sentence(INTERVALS["over_training_seeds"]), "",
             header.format(what="variant"), rule]
    for condition in report["conditions"]:
        for variant, values in condition["variants"].items():
            lines.append(f"| {condition_name(condition)} | {variant} | {values['n_policies']} | "
                         + " | ".join(format_value(values[name], "ci95_over_training_seeds",
                                                   ROBUSTNESS_DIGITS[name], with_p=True)
                                      for name, _, _ in ROBUSTNESS_TABLE_METRICS) + " |")
    lines += ["", "## Policies: mean ± 95% t-interval over one policy's evaluation episodes "
                  "(n episodes), not a comparison between variants", "",
              sentence(INTERVALS["over_evaluation_episodes"]), "",
              header.format(what="policy").replace("| n |", "| episodes |"), rule]
    for condition in report["conditions"]:
        for label, values in condition["policies"].items():
            lines.append(f"| {condition_name(condition)} | {label} ({values['policy']}) | "
                         f"{values['episodes']} | "
                         + " | ".join(format_value(values[name], "ci95_over_episodes",
                                                   ROBUSTNESS_DIGITS[name])
                                      for name, _, _ in ROBUSTNESS_TABLE_METRICS) + " |")
    return "\n".join(lines) + "\n"


def robustness_figure(report: dict, path: str) -> Optional[str]:
    """Rows: ROBUSTNESS_METRICS; columns: the attackers against eta, the sudden pushes against
    their magnitude, the continuous forces; one line per variant (mean over its policies, bars
    the 95% t-interval over training seeds)."""
    import numpy as np

    import evaluate

    columns = [p for p in ("attack", "sudden", "continuous")
               if any(c["protocol"] == p for c in report["conditions"])]
    if not columns:
        return None
    plt = evaluate._pyplot()
    variants = list(report["variants"])
    colours = {v: evaluate.COLOURS[k % len(evaluate.COLOURS)] for k, v in enumerate(variants)}
    fig, axes = plt.subplots(len(ROBUSTNESS_METRICS), len(columns), squeeze=False,
                             figsize=(4.2 * len(columns), 2.6 * len(ROBUSTNESS_METRICS) + 1.0))
    for j, protocol in enumerate(columns):
        conditions = [c for c in report["conditions"] if c["protocol"] == protocol]
        key = {"attack": "eta", "sudden": "push_force_N"}.get(protocol)
        if key:
            conditions.sort(key=lambda c: c[key])
        for i, (name, title, unit) in enumerate(ROBUSTNESS_METRICS):
            ax = axes[i][j]
            for k, variant in enumerate(variants):
                points = [(c[key] if key else 0.0, c["variants"][variant][name])
                          for c in conditions if variant in c["variants"]]
                if not points:
                    continue
                shift = k - (len(variants) - 1) / 2
                if protocol == "attack":  # a log axis: shifted by a factor
                    xs = [x * 2 ** (0.04 * shift) for x, _ in points]
                elif protocol == "sudden":
                    xs = [x + 1.5 * shift for x, _ in points]
                else:
                    xs = [k]
                ax.errorbar(xs, [v["mean"] for _, v in points],
                            yerr=[v["ci95_over_training_seeds"] or 0.0 for _, v in points],
                            color=colours[variant], marker="o", capsize=3, label=variant,
                            ls="-" if key else "none")
            if protocol == "attack":
                ax.set_xscale("log", base=2)
                etas = sorted({c["eta"] for c in conditions})
                ax.set_xticks(etas, [f"{eta:g}" for eta in etas])
                ax.minorticks_off()
                ax.set_xlabel(f"the attackers' fixed eta (price per unit ||d|| = "
                              f"|force| / {report['sizes']['attack_max_force_N']:g} N)",
                              fontsize=8)
            elif protocol == "sudden":
                ax.set_xlabel("push magnitude (N), 0.5 s every 4 s", fontsize=8)
            else:
                ax.set_xticks(range(len(variants)), variants, fontsize=8)
                ax.set_xlim(-0.7, len(variants) - 0.3)
                ax.set_xlabel("continuous forces, uniform 0-100 N every step", fontsize=8)
            if name == "fell":
                ax.set_ylim(-0.05, 1.05)
            elif name == "time_to_first_fall_s":
                ax.set_ylim(0.0, report["sizes"]["episode_s"] * 1.05)
            else:  # non-negative: an interval below 0 is cut at the axis
                ax.set_ylim(bottom=0.0)
            ax.set_ylabel(f"{title}\n{unit}", fontsize=8)
            ax.grid(alpha=0.3)
            if i == 0:
                ax.set_title({"attack": "learned attackers, eta held fixed",
                              "sudden": "sudden pushes",
                              "continuous": "continuous forces (Section 5.1)"}[protocol],
                             fontsize=10)
    handles, labels = [], []
    for ax in np.ravel(axes):
        for handle, label in zip(*ax.get_legend_handles_labels()):
            if label not in labels:
                handles.append(handle)
                labels.append(label)
    n = {v: report["conditions"][0]["variants"].get(v, {}).get("n_policies", "?")
         for v in variants}
    fig.legend(handles, [f"{label} ({n.get(label, '?')} "
                         f"{'policy' if n.get(label) == 1 else 'policies'})"
                         for label in labels],
               loc="upper center", ncol=min(len(labels), 4), fontsize=9, frameon=False)
    sizes = report["sizes"]
    fig.text(0.5, 0.005, f"mean over each variant's policies (training seeds); bars: 95% "
                         f"t-interval over training seeds (none with one policy). "
                         f"{sizes['seeds']} episodes x {sizes['episode_s']:g} s per policy and "
                         f"condition on {sizes['terrain']}; attackers "
                         f"{sizes['attack_num_envs']} envs x {sizes['attack_rollout_length']} "
                         f"steps x {sizes['attack_iterations']} iterations, seeds "
                         f"{', '.join(map(str, sizes['attacker_seeds']))}.\n"
                         f"commit {report['commit']}, {report['date']}",
             ha="center", va="bottom", fontsize=7)
    fig.tight_layout(rect=(0, 0.04, 1, 0.96))
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_robustness(args: RobustnessArgs, where: dict, steps_timing: list) -> list:
    """robustness.json, robustness.md and robustness.png in --out-dir from the evaluations
    there are; their paths."""
    import evaluate

    report = robustness_report(args, where, steps_timing)
    os.makedirs(os.path.join(REPO, args.out_dir), exist_ok=True)
    paths = [os.path.join(args.out_dir, name) for name in
             ("robustness.json", "robustness.md", "robustness.png")]
    with open(os.path.join(REPO, paths[0]), "w") as f:
        json.dump(evaluate.to_json(report), f, indent=1)
    with open(os.path.join(REPO, paths[1]), "w") as f:
        f.write(robustness_markdown(report))
    if robustness_figure(report, os.path.join(REPO, paths[2])) is None:
        paths.pop()
    return paths


def robustness_main(args: RobustnessArgs) -> int:
    pairs = validate_robustness(args)
    steps, where = robustness_plan(args, pairs)
    check_steps(steps)
    attack_steps = [s for s in steps if "attack_disturber.py" in s.command[1]]
    print(f"robustness: {len(pairs)} policies of {len(set(v for v, _ in pairs))} variants; "
          f"{len(attack_steps)} attackers ({len(args.eta)} eta x {len(args.attacker_seeds)} "
          f"seeds x {len(pairs)} policies) of {' x '.join(map(str, args.attack_sizes))}, "
          f"{len(steps) - len(attack_steps)} evaluations; "
          f"{sum(done(s) for s in steps)} of {len(steps)} steps done -> {args.out_dir}",
          flush=True)
    if args.dry_run:
        for step in steps:
            print(f"# {step.name}{' (done)' if done(step) else ''}\n{shell_line(step.command)}")
        return 0
    record = os.path.join(REPO, args.out_dir, "robustness.json")
    previous = previous_timings(record)
    failed = None
    if args.report_only:
        timings = list(previous.values())
    else:
        started = time.time()
        timings, failed = run_steps(steps, args.force, previous)
        if not failed:
            print(f"robustness: steps done in {(time.time() - started) / 60:.1f} min",
                  flush=True)
    # after a failure too: the report of the evaluations there are (a rerun goes on)
    print("wrote " + ", ".join(write_robustness(args, where, timings)), flush=True)
    return 1 if failed else 0


def robustness_cli(argv: list) -> int:
    """python reproduce.py robustness [flags]: the exit code (2 after one line for a mistake)."""
    import run_utils

    args = run_utils.parse_flags(RobustnessArgs, argv, prog="reproduce.py robustness",
                                 description="The robustness protocol of issue 32: attackers "
                                             "of fixed eta, a sweep of sudden pushes, the "
                                             "continuous forces; variants compared over their "
                                             "training seeds (docs/robustness_protocol.md).")
    try:
        return robustness_main(args)
    except UserError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2


def cli(argv: Optional[list[str]] = None) -> int:
    import tyro

    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["robustness"]:
        return robustness_cli(argv[1:])
    args = tyro.cli(Args, args=argv, description=__doc__.splitlines()[0])
    try:
        return main(args)
    except UserError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(cli())
