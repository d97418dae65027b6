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

Each step runs the repo's own script as a subprocess (its progress lines go to this terminal).
A step whose output already exists (a policy.npz of the asked iteration count, an
attacker.npz, a metrics.json) is skipped, so an interrupted run continues where it stopped;
--force reruns everything. Run names are reproduce_{budget}__...; training outputs go to runs/,
evaluation folders to runs/reproduce_{budget}/eval/, the figures to docs/reproduce_{budget}/.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import json
import os
import subprocess
import sys
import time
from typing import Optional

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


class UserError(Exception):
    """A bad flag: reported as one line, exit code 2."""


@dataclasses.dataclass
class Step:
    name: str
    command: list
    output: str  # the file whose existence means the step is done
    iterations: Optional[int] = None  # for policy files: the iteration the run must reach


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
            "--seed", str(args.seed), "--run-name", name], attacker))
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


def done(step: Step) -> bool:
    """The step's output exists; for a training step, a policy at its iterations or past them
    (a run continued longer is not trained again)."""
    path = os.path.join(REPO, step.output)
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
    """The checkpoint of a training step's run, if one was left by an earlier invocation."""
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
        path = os.path.join(out_dir, f"fig_{protocol}.png")
        fig.savefig(path, dpi=120, bbox_inches="tight")
        plt.close(fig)
        paths.append(path)
    gain = gain_points(where)
    if gain:
        fig, ax = plt.subplots(figsize=(5.6, 4.0))
        for k, (variant, points) in enumerate(gain.items()):
            colour = f"C{k}"
            force = [p["force_N"]["mean"] for p in points]
            ax.errorbar(force, [p["cost"]["mean"] for p in points],
                        xerr=[p["force_N"]["ci95"] or 0.0 for p in points],
                        yerr=[p["cost"]["ci95"] or 0.0 for p in points], color=colour,
                        marker="o", capsize=3, label=ALIENGO_VARIANTS[variant])
            eta = points[0]["eta"]
            if eta is not None:  # the eta-optimal bound C <= eta ||d||, ||d|| in units of 100 N
                top = max(force) * 1.1
                ax.plot([0, top], [0, eta * top / TRAINING_MAX_FORCE_N], color=colour, ls="--",
                        lw=1, label=f"eta ||d|| (eta {eta:.2f}, end of training)")
        ax.set_xlabel("mean attacker force ||d|| (N)")
        ax.set_ylabel("mean cost C per step")
        ax.set_title(f"Empirical H-infinity gain: attackers of {', '.join(map(str, where['gain']))}"
                     f" N on {args.terrains[0]}", fontsize=9)
        ax.legend(fontsize=7)
        path = os.path.join(out_dir, "fig_gain.png")
        evaluate.save_figure(fig, path)
        paths.append(path)
    biped = load_result(os.path.join(REPO, where["eval"].get(("biped-impulse", "flat"), "")),
                        BIPED_VARIANTS)
    if biped is not None:
        fig, ax = plt.subplots(figsize=(5, 3.6))
        evaluate.draw_fall_bars(ax, biped["runs"], f"A1 biped: 100-150 N for 0.2 s every 5 s "
                                                   f"({biped['seeds']} x {biped['episode_s']:g} s)")
        path = os.path.join(out_dir, "fig_biped_falls.png")
        evaluate.save_figure(fig, path)
        paths.append(path)
    return paths


TRAINING_MAX_FORCE_N = 100.0  # the Aliengo script's --max-force: the unit of ||d|| in eta ||d||


def final_eta(policy: str) -> Optional[float]:
    """The eta a policy's run ended training with (the last record of its metrics.jsonl)."""
    path = os.path.join(REPO, os.path.dirname(policy), "metrics.jsonl")
    if not os.path.isfile(path):
        return None
    with open(path) as f:
        lines = [line for line in f if line.strip()]
    if not lines:
        return None
    last = json.loads(lines[-1])
    return last.get("hinf/eta", last.get("eta"))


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
    previous = {}  # a step done by an earlier invocation keeps its recorded time
    record_path = os.path.join(out_dir, "reproduce.json")
    if os.path.isfile(record_path):
        with open(record_path) as f:
            previous = {s["step"]: s for s in json.load(f).get("steps", []) if "wall_s" in s}
    timings = []
    started = time.time()
    for i, step in enumerate(steps, 1):
        if not args.force and done(step):
            print(f"[{i}/{len(steps)}] {step.name}: done already ({step.output})", flush=True)
            timings.append(dict(previous.get(step.name, {"step": step.name}), skipped=True))
            continue
        checkpoint = resumable(step)
        if checkpoint and not args.force:  # a training run stopped before its last iteration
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
            write_record(args, out_dir, timings, time.time() - started, complete=False)
            print(f"error: step '{step.name}' failed (exit {code}); fix it and rerun: finished "
                  f"steps are skipped", file=sys.stderr)
            return 1
    figures = build_figures(args, where, out_dir)
    write_summary(args, where, out_dir)
    total = time.time() - started
    write_record(args, out_dir, timings, total, complete=True)
    print(f"done in {total / 60:.1f} min: " + ", ".join(figures + [
        os.path.join(out_dir, "summary.md"), os.path.join(out_dir, "reproduce.json")]), flush=True)
    return 0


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


def cli(argv: Optional[list[str]] = None) -> int:
    import tyro

    args = tyro.cli(Args, args=argv, description=__doc__.splitlines()[0])
    try:
        return main(args)
    except UserError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(cli())
