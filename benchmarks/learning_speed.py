"""Learning speed: this repo's plain PPO against Brax's own PPO, on the same env and env steps.

One run of this benchmark trains twice, one after the other, on the same Aliengo env (the
config hinf_ppo_aliengo.py builds for the chosen --terrain, flat by default: randomisation and
observation noise on, no pushes) with the same sizes and the same env-step budget:

  ours  `hinf_ppo_aliengo.py --disturber none --no-hinf-loss --no-velocity-estimator --terrain T
        --num-envs N --rollout-length T --num-minibatches M --update-epochs E --iterations I
        --seed S` in a process of its own (sys.executable), into {out}/runs/ours/
  brax  `brax.training.agents.ppo.train` (brax 0.14.2) in this process, N envs, unroll_length T,
        batch_size N / M, num_minibatches M, num_updates_per_batch E, num_timesteps I N T and
        num_evals I + 1, so that each of its I training epochs is one training step of N x T
        env steps (as one iteration of ours; benchmarks/brax_ppo.py explains the size match)

and writes {out}/learning_speed.json (both curves, the arguments, the versions) and
{out}/learning_speed.png (task reward against env steps, and against wall time).

    python benchmarks/learning_speed.py --num-envs 512 --rollout-length 24 --iterations 150
    python benchmarks/learning_speed.py --num-envs 8 --rollout-length 8 --num-minibatches 2 \\
        --iterations 3 --out runs/learning_speed_smoke          # a smoke run, minutes

The metric, the same quantity on both sides: the mean per-step task reward R_task over the
N x T training transitions of each iteration, R_task = tracking_lin_vel + 0.5 tracking_ang_vel
before dt scaling (the env's info["task_reward"] of the stepped state, before any reset; at
most R_task_max = 1.5).

  ours  charts/task_reward of runs/ours/metrics.jsonl: jnp.mean over the rollout's (T, N)
        stepped states' info["task_reward"] (hinf_ppo_aliengo.iteration_metrics).
  brax  Brax's training metrics cannot give it: progress_fn gets the SGD losses ('training/*')
        and, with log_training_metrics=True, EpisodeMetricsLogger's means over the last 100
        *finished* episodes (nothing until an episode ends: with 1000-step episodes, not for
        1000 / T iterations). So a small wrapper, TaskRewardTap, sits between brax's
        VmapWrapper and EpisodeWrapper (inside the auto-reset, so it sees each transition's
        info["task_reward"] before the reset puts it back to 0): it sums the task reward of
        every env over the T steps of an unroll and, at the unroll's last step, hands the
        sum and the number of transitions (N T) to the host with one jax.debug.callback
        per training step (as brax's own log_training_metrics does); progress_fn, after
        jax.effects_barrier(), divides the sum by that number. The tap also copies
        info["task_reward"] into state.metrics["task_reward_per_step"], so that with
        --brax-episode-log (log_training_metrics=True) brax's own logger reports its episode
        view of it too ("logger_task_reward_per_step" in the JSON: the mean over the last
        <= 100 finished episodes of each episode's mean R_task; None before any episode
        ended). That is for reference only, and off by default: brax's logger slowed its
        training step from 0.17 s to 0.83 s at 8 envs x 8 steps on the 2-core CPU, while the
        tap's one callback per training step cost nothing measurable (0.16-0.19 s).

Wall time. ours: the cumulative sum of charts/iteration_s (run_utils.train_loop: wall time of
each jitted iteration, blocked on its metrics; the first includes the compile of the train
step; env construction and the compile and run of the initial state's reset are not in it).
brax: time.perf_counter() from policy_params_fn's call just before the first epoch to each
progress_fn call after an epoch (after jax.effects_barrier()), so each interval is one training
step: the rollout through brax's wrappers, the normaliser update, the E x M SGD steps, and a few
host microseconds (brax's callbacks). Not in it: env construction, brax's reset of the N envs
(compiled and run before the first epoch) and the Evaluator brax builds even with run_evals=False
("setup_s"). The first epoch includes its compile and, with brax 0.14.2 and jax 0.9.2 on one CPU
device, the second compiles the pmapped epoch again (benchmarks/brax_ppo.py). So each curve has
"wall_s" (as measured, compiles included) and "wall_s_excluding_compiles" (the compiling
iterations, ours' first and brax's first two, counted at the median time of the others: hence
--iterations >= 3). "brax_reported_iteration_s" is N T / brax's own 'training/sps' per epoch.
Neither side uses JAX's persistent compilation cache. The two runs take turns, ours first, so
on a shared machine each gets its own share of noise; compare shapes, and repeat for numbers.

What is the same: the env and its config, N, T, M, E, the env steps (I N T), policy MLP
(512, 256, 128) ELU on obs["state"] and value MLP (512, 256, 128) ELU on obs["privileged_state"],
orthogonal init with gain sqrt(2) and 0.01 for the action mean's layer, a diagonal Gaussian with
a state-independent log std starting at 0.5 (no tanh; the env clips actions), running
normalisation of both observations (updated after the SGD), Adam at 1e-3 with the adaptive-KL
schedule (KL(old || new) per minibatch, target 0.01, /1.5 above 2x, x1.5 below 1/2, kept in
[1e-5, 1e-2]), gamma 0.99, GAE lambda 0.95, policy clip 0.2, clipped value loss with clip 0.2
and weight 1 on the squared error (brax: vf_loss_coefficient 2, as brax halves it), entropy
bonus 0.01 on the analytic entropy, advantages normalised, gradient-norm clip 1, the same reward
(the env's dt-scaled, clipped R_t), falls as terminal states (no bootstrap).

Known differences (what brax 0.14.2's ppo.train does not let us match):
- Minibatches: brax permutes whole trajectories, M minibatches of N / M envs x T steps; ours
  cuts each env's T steps, shuffled in time, into M slices, a minibatch holding one slice of
  every env (N T / M single transitions). Same number of samples per minibatch.
- GAE and value targets: brax recomputes GAE in every minibatch's loss with the current value
  network; ours computes advantages and targets once per rollout with the rollout's values.
  Advantages are normalised per minibatch in brax, over the whole rollout in ours.
- Time-outs: ours bootstraps a time-out from V of the episode's final state. brax counts the
  env's time-out as a termination (the env sets done itself, so EpisodeWrapper's truncation is
  0); bootstrap_on_timeout=True, with info["time_out"] set by the tap from the env's own
  info["truncation"] (time-out without a fall), adds gamma V(s_t) to the last reward: the value
  of the last step's *start*, not of its final state.
- Episode starts: ours restarts an ended episode from a fresh reset draw (new pose, command,
  per-episode randomisation) and starts every env's first episode at a random point of its
  clock (legged.spread_episode_starts). brax restarts each env from its own first state: the
  stock AutoResetWrapper restores only pipeline_state and obs, so benchmarks/brax_ppo.py's
  AutoResetWithInfo (its reset_env_info=True) is used, which also restores the env's info
  entries (episode clock, command, action and observation history, randomisation; not its rng,
  so later command resamples and noise differ). Every env thus replays the same initial state,
  command and randomisation in every episode, and all envs start their clocks together (their
  time-outs fall in the same step).
- Gradient clipping: one global norm over policy and value parameters together in brax; each
  network on its own in ours.
- Initialisation: brax's value MLP uses the hidden layers' initialiser (orthogonal, gain
  sqrt(2)) for its output layer too; ours uses gain 1 there.
- Observation normalisation: brax's running mean / std (Welford, std clipped to [1e-6, 1e6]),
  not clipped; ours clips the normalised observation to [-10, 10].
- The learning-rate adaptation: brax raises the rate only where the KL is > 0 (ours also at 0).
- Random streams differ (same --seed, different uses of it).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import statistics
import subprocess
import sys
import time
from typing import Optional

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

import run_utils  # noqa: E402
from run_utils import UserError, check_bounds  # noqa: E402

OURS_RUN_NAME = "ours"
OURS_COMPILING, BRAX_COMPILING = 1, 2  # iterations that compile: ours' first, brax's first two


@dataclasses.dataclass
class Args:
    """How fast plain PPO of hinf_ppo_aliengo.py learns against Brax's own PPO on the same env:
    task reward against env steps and wall time."""

    num_envs: int = 512
    """N, environments stepped together (both sides)"""
    rollout_length: int = 24
    """T, env steps of each env per iteration (brax's unroll_length)"""
    num_minibatches: int = 4
    """M, minibatches per pass; must divide --num-envs (brax's are of whole envs) and
    --rollout-length (ours' are of T / M steps of every env)"""
    update_epochs: int = 5
    """E, passes over each rollout (brax's num_updates_per_batch)"""
    iterations: int = 150
    """I, iterations of N x T env steps each; at least 3 (brax compiles in its first two)"""
    seed: int = 1
    """seed of both runs (each uses it its own way)"""
    terrain: str = "flat"
    """floor: flat or one tile type of envs/terrain.py (not the curriculum map)"""
    out: Optional[str] = None
    """new folder for the results; default runs/learning_speed_{unix time}"""
    brax_episode_log: bool = False
    """also turn on brax's log_training_metrics, for its episode view of the task reward
    (logger_task_reward_per_step in the JSON). Off by default: it slows brax's training step
    (0.83 s against 0.17 s at 8 envs x 8 steps on a 2-core CPU), which would count against
    brax's wall time"""


def validate(args: Args) -> Args:
    """Every bad flag as one readable error, before any work; the terrain's name last (it
    imports JAX)."""
    check_bounds(args, ("num_envs", "rollout_length", "num_minibatches", "update_epochs"), 1)
    if args.iterations < 3:
        raise UserError(f"--iterations: must be >= 3 (brax compiles in its first two, and the "
                        f"times without compiles need a third), got {args.iterations}")
    check_bounds(args, ("seed",), 0)
    if args.rollout_length % args.num_minibatches:
        raise UserError(f"--num-minibatches: {args.num_minibatches} does not divide "
                        f"--rollout-length {args.rollout_length} (ours' minibatches are T / M "
                        "steps of every env)")
    if args.num_envs % args.num_minibatches:
        raise UserError(f"--num-minibatches: {args.num_minibatches} does not divide "
                        f"--num-envs {args.num_envs} (brax's minibatches are of whole envs)")
    if args.out is None:
        args.out = os.path.join("runs", f"learning_speed_{int(time.time())}")
    problem = run_utils.output_problem(args.out, folder=True)
    if problem:
        raise UserError(f"--out: {problem}")
    if os.path.isdir(args.out) and os.listdir(args.out):
        raise UserError(f"--out: {args.out} is not empty; give a new folder (ours would append "
                        "to a metrics.jsonl already there)")
    from envs.terrain import TERRAIN_NAMES  # imports JAX (and initialises no device)

    if args.terrain == "curriculum":
        raise UserError("--terrain: curriculum moves robots between levels at their resets, "
                        "which brax's auto-reset does not do; choose flat or one tile type")
    run_utils.check_choice(args.terrain, TERRAIN_NAMES, "terrain", "terrain")
    return args


# ---------------------------------------------------------------------------------------------
# Curves (no JAX): a list of iteration times and rewards -> cumulative wall times
# ---------------------------------------------------------------------------------------------


def curve(env_steps, iteration_s, task_reward, compiling: int) -> dict:
    """One side's learning curve. wall_s: the cumulative iteration times; wall_s_excluding_
    compiles: the same with the first `compiling` iterations (those that compile) counted at
    the median time of the others."""
    iteration_s = [float(s) for s in iteration_s]
    if len(iteration_s) <= compiling:
        raise ValueError(f"need more than {compiling} iterations, got {len(iteration_s)}")
    typical = statistics.median(iteration_s[compiling:])
    excluding = [typical] * compiling + iteration_s[compiling:]
    return {
        "env_steps": [int(s) for s in env_steps],
        "task_reward": [None if r is None else float(r) for r in task_reward],
        "iteration_s": iteration_s,
        "wall_s": cumulative(iteration_s),
        "wall_s_excluding_compiles": cumulative(excluding),
        "compiling_iterations": compiling,
    }


def cumulative(values) -> list:
    total, out = 0.0, []
    for v in values:
        total += v
        out.append(total)
    return out


def read_ours_curve(metrics_path: str, iterations: int, steps_per_iteration: int) -> dict:
    """Ours' curve from its metrics.jsonl: env_steps, charts/iteration_s (cumulated to wall
    time) and charts/task_reward of each iteration, checked to be iterations 1..I."""
    with open(metrics_path) as f:
        records = [json.loads(line) for line in f if line.strip()]
    numbers = [r["iteration"] for r in records]
    if numbers != list(range(1, iterations + 1)):
        raise RuntimeError(f"{metrics_path}: expected iterations 1..{iterations}, "
                           f"found {numbers[:3]}...{numbers[-3:]} ({len(numbers)} lines)")
    env_steps = [r["env_steps"] for r in records]
    if env_steps != [steps_per_iteration * i for i in numbers]:
        raise RuntimeError(f"{metrics_path}: env_steps are not {steps_per_iteration} per "
                           f"iteration: {env_steps[:3]}...")
    return curve(env_steps, [r["charts/iteration_s"] for r in records],
                 [r["charts/task_reward"] for r in records], OURS_COMPILING)


def tail_mean(values, fraction: float = 0.1) -> Optional[float]:
    """Mean of the last max(1, fraction x len) values that are not None."""
    values = values[-max(1, int(len(values) * fraction)):]
    values = [v for v in values if v is not None]
    return sum(values) / len(values) if values else None


# ---------------------------------------------------------------------------------------------
# Ours: hinf_ppo_aliengo.py as a process
# ---------------------------------------------------------------------------------------------


def ours_command(args: Args) -> list:
    """The command line of ours' run (run in {out}, so that it writes {out}/runs/ours/)."""
    return [sys.executable, os.path.join(REPO, "hinf_ppo_aliengo.py"),
            "--disturber", "none", "--no-hinf-loss", "--no-velocity-estimator",
            "--terrain", args.terrain, "--num-envs", str(args.num_envs),
            "--rollout-length", str(args.rollout_length),
            "--num-minibatches", str(args.num_minibatches),
            "--update-epochs", str(args.update_epochs), "--iterations", str(args.iterations),
            "--seed", str(args.seed), "--run-name", OURS_RUN_NAME,
            "--save-every", str(args.iterations)]  # one checkpoint, at the end (not timed)


def run_ours(args: Args, report=print) -> dict:
    """Trains ours in its own process, its output relayed line by line (and kept in
    {out}/ours.log); returns its curve."""
    command = ours_command(args)
    env = {**os.environ, "TF_CPP_MIN_LOG_LEVEL": "3", "PYTHONUNBUFFERED": "1",
           "PYTHONPATH": os.pathsep.join([REPO] + [p for p in [os.environ.get("PYTHONPATH")]
                                                   if p])}
    env.pop("JAX_COMPILATION_CACHE_DIR", None)  # compile time is part of wall time: no cache
    log_path = os.path.join(args.out, "ours.log")
    lines = []
    with open(log_path, "w") as log, subprocess.Popen(
            command, cwd=args.out, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            text=True, bufsize=1) as proc:
        for line in proc.stdout:
            log.write(line)
            lines.append(line.rstrip("\n"))
            report(f"ours | {lines[-1]}", flush=True)
    if proc.returncode != 0:
        tail = "\n".join(lines[-20:])
        raise RuntimeError(f"ours' run failed (exit {proc.returncode}); its output is in "
                           f"{log_path}; last lines:\n{tail}")
    metrics_path = os.path.join(args.out, "runs", OURS_RUN_NAME, "metrics.jsonl")
    result = read_ours_curve(metrics_path, args.iterations, args.num_envs * args.rollout_length)
    result.update(command=command, run_dir=os.path.dirname(metrics_path))
    return result


def figure(path: str, ours: dict, brax: dict, title: str) -> None:
    """Two panels: task reward against env steps, and against wall time (solid: as measured;
    dashed: the compiling iterations at the median time of the others)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def rewards(c):
        return [math.nan if r is None else r for r in c["task_reward"]]

    fig, (by_steps, by_time) = plt.subplots(1, 2, figsize=(12, 4.5))
    for name, c, colour in (("ours (plain PPO)", ours, "C0"), ("brax ppo.train", brax, "C1")):
        by_steps.plot(c["env_steps"], rewards(c), color=colour, label=name)
        by_time.plot(c["wall_s"], rewards(c), color=colour, label=name)
        by_time.plot(c["wall_s_excluding_compiles"], rewards(c), color=colour, ls="--",
                     label=f"{name}, compiles excluded")
    by_steps.set_xlabel("env steps")
    by_time.set_xlabel("wall time, s")
    for ax in (by_steps, by_time):
        ax.set_ylabel("mean per-step task reward R_task (max 1.5)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def versions() -> dict:
    from importlib import metadata

    out = {"python": sys.version.split()[0]}
    for name in ("jax", "jaxlib", "brax", "mujoco", "mujoco-mjx", "flax", "optax"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


if __name__ == "__main__":  # a mistaken flag is answered before the heavy imports below
    if code := run_utils.run_cli(validate, Args):  # (cli() parses them again: milliseconds)
        sys.exit(code)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from brax.envs.base import Wrapper  # noqa: E402
from brax.envs.wrappers import training as brax_wrappers  # noqa: E402
from brax.training.agents.ppo import networks as ppo_networks  # noqa: E402
from brax.training.agents.ppo import train as ppo  # noqa: E402
from flax import linen  # noqa: E402

from benchmarks.brax_ppo import AutoResetWithInfo  # noqa: E402

# info entries of the tap: kept through auto-resets (never put back to their first values)
TIME_OUT, TAP_SUM, TAP_STEPS = "time_out", "tap_task_reward_sum", "tap_steps"
TAP_KEYS = (TIME_OUT, TAP_SUM, TAP_STEPS)


# ---------------------------------------------------------------------------------------------
# Brax: the task-reward tap, the wrappers, ppo.train
# ---------------------------------------------------------------------------------------------


class TaskRewardSink:
    """Host side of the tap: the sums of task reward and the transition counts it reported."""

    def __init__(self):
        self.total, self.count = 0.0, 0

    def add(self, total, count):
        self.total += float(total)
        self.count += int(count)

    def take(self):
        """(sum, count) reported since the last take."""
        out = (self.total, self.count)
        self.total, self.count = 0.0, 0
        return out


class TaskRewardTap(Wrapper):
    """On a batched env (inside brax's EpisodeWrapper and auto-reset): sums every env's
    info["task_reward"] over `unroll_length` steps and reports (sum, N x unroll_length) to
    sink.add once at the unroll's last step; sets info["time_out"] (the env's own truncation:
    a time-out without a fall) for bootstrap_on_timeout; copies the task reward into
    state.metrics["task_reward_per_step"] for brax's episode logger."""

    def __init__(self, env, sink: TaskRewardSink, unroll_length: int):
        super().__init__(env)
        self.sink = sink
        self.unroll_length = unroll_length

    def reset(self, rng):
        state = self.env.reset(rng)
        zeros = jnp.zeros_like(state.reward)
        info = {**state.info, TIME_OUT: zeros, TAP_SUM: zeros,
                TAP_STEPS: jnp.zeros(zeros.shape, jnp.int32)}
        return state.replace(info=info, metrics={**state.metrics, "task_reward_per_step": zeros})

    def step(self, state, action):
        state = self.env.step(state, action)
        task_reward = state.info["task_reward"]
        total = state.info[TAP_SUM] + task_reward
        steps = state.info[TAP_STEPS] + 1
        report = steps[0] >= self.unroll_length  # the same count in every env

        def send():
            jax.debug.callback(self.sink.add, jnp.sum(total), jnp.sum(steps))

        jax.lax.cond(report, send, lambda: None)
        info = {**state.info, TIME_OUT: state.info["truncation"],
                TAP_SUM: jnp.where(report, 0.0, total), TAP_STEPS: jnp.where(report, 0, steps)}
        return state.replace(info=info,
                             metrics={**state.metrics, "task_reward_per_step": task_reward})


class AutoResetKeepingTap(AutoResetWithInfo):
    """benchmarks/brax_ppo.py's info-resetting auto-reset, with the tap's entries left alone."""

    def reset(self, rng):
        state = super().reset(rng)
        for key in TAP_KEYS:
            state.info["first_info"].pop(key)
        return state


def make_wrap(sink: TaskRewardSink, unroll_length: int):
    """ppo.train's wrap_env_fn: brax.envs.training.wrap (no domain randomisation function) with
    the tap inside the episode bookkeeping and the info-resetting auto-reset around it."""
    def wrap(env, episode_length, action_repeat, randomization_fn=None):
        assert randomization_fn is None
        env = brax_wrappers.VmapWrapper(env)
        env = TaskRewardTap(env, sink, unroll_length)
        env = brax_wrappers.EpisodeWrapper(env, episode_length, action_repeat)
        return AutoResetKeepingTap(env)
    return wrap


def ours_args(args: Args):
    """hinf_ppo_aliengo.Args of ours' run: the source of the env config and the constants."""
    import hinf_ppo_aliengo as hp

    return hp.validate(hp.Args(
        num_envs=args.num_envs, rollout_length=args.rollout_length,
        num_minibatches=args.num_minibatches, update_epochs=args.update_epochs,
        iterations=args.iterations, seed=args.seed, terrain=args.terrain, disturber="none",
        hinf_loss=False, velocity_estimator=False, run_name=OURS_RUN_NAME, num_devices=1))


def brax_settings(args: Args) -> dict:
    """ppo.train's scalar settings, from ours' constants (see the module docstring)."""
    a = ours_args(args)
    return dict(
        num_timesteps=args.iterations * args.num_envs * args.rollout_length,
        num_evals=args.iterations + 1,  # I epochs of one training step each
        run_evals=False, num_eval_envs=1,  # the Evaluator is built (its reset run) regardless
        log_training_metrics=args.brax_episode_log,
        num_envs=args.num_envs, action_repeat=1, unroll_length=args.rollout_length,
        batch_size=args.num_envs // args.num_minibatches, num_minibatches=args.num_minibatches,
        num_updates_per_batch=args.update_epochs,
        normalize_observations=True, normalize_advantage=True, reward_scaling=1.0,
        learning_rate=a.learning_rate,
        learning_rate_schedule="ADAPTIVE_KL" if a.desired_kl > 0 else None,
        desired_kl=a.desired_kl if a.desired_kl > 0 else 0.01,
        learning_rate_schedule_min_lr=1e-5, learning_rate_schedule_max_lr=1e-2,
        entropy_cost=a.ent_coef, discounting=a.gamma, gae_lambda=a.gae_lambda,
        clipping_epsilon=a.clip_coef, clipping_epsilon_value=a.clip_coef,
        vf_loss_coefficient=2.0 * a.vf_coef,  # brax's value loss is 0.5 x coefficient x MSE
        max_grad_norm=a.max_grad_norm, bootstrap_on_timeout=True, seed=args.seed)


def network_factory(args: Args):
    a = ours_args(args)
    orthogonal = jax.nn.initializers.orthogonal
    return functools.partial(
        ppo_networks.make_ppo_networks,
        policy_hidden_layer_sizes=a.actor_hidden, value_hidden_layer_sizes=a.critic_hidden,
        activation=linen.elu, policy_obs_key="state", value_obs_key="privileged_state",
        distribution_type="normal", noise_std_type="log", init_noise_std=a.init_action_std,
        policy_network_kernel_init_fn=orthogonal,
        policy_network_kernel_init_kwargs={"scale": math.sqrt(2)},
        mean_kernel_init_fn=orthogonal, mean_kernel_init_kwargs={"scale": 0.01},
        value_network_kernel_init_fn=orthogonal,
        value_network_kernel_init_kwargs={"scale": math.sqrt(2)})


def run_brax(args: Args, report=print) -> dict:
    """Trains brax's PPO for I epochs of one training step each; returns its curve."""
    import hinf_ppo_aliengo as hp

    env = hp.make_training(ours_args(args))[0]  # the env ours builds
    sink = TaskRewardSink()
    steps_per_iteration = args.num_envs * args.rollout_length
    start, ends, env_steps, rewards, counts, brax_sps, logger = [], [], [], [], [], [], []
    latest_logger = {}

    def policy_params_fn(step, make_policy, params):  # just before the first epoch, and after each
        if not start:
            start.append(time.perf_counter())

    def progress_fn(step, metrics):
        if "training/sps" not in metrics:  # brax's EpisodeMetricsLogger, during the epoch
            latest_logger.update(metrics)
            return
        jax.effects_barrier()  # the tap's report of this epoch has arrived
        ends.append(time.perf_counter())
        total, count = sink.take()
        env_steps.append(int(step))
        counts.append(count)
        rewards.append(total / count if count else None)
        brax_sps.append(float(metrics["training/sps"]))
        value = latest_logger.pop("episode/task_reward_per_step", None)
        logger.append(None if value is None or not math.isfinite(value) else float(value))
        seconds = ends[-1] - (ends[-2] if len(ends) > 1 else start[0])
        report(f"brax | it {len(ends):5d} | steps {step:>10,d} | task "
               f"{fmt(rewards[-1])} | {seconds:7.2f} s"
               f"{' (compiles)' if len(ends) <= BRAX_COMPILING else ''}", flush=True)

    report(f"brax | compiling and running ppo.train ({args.iterations} epochs of "
           f"{steps_per_iteration} env steps)", flush=True)
    t_setup = time.perf_counter()
    ppo.train(environment=env, wrap_env_fn=make_wrap(sink, args.rollout_length),
              episode_length=env.episode_steps, network_factory=network_factory(args),
              progress_fn=progress_fn, policy_params_fn=policy_params_fn, **brax_settings(args))
    if env_steps != [steps_per_iteration * (i + 1) for i in range(args.iterations)]:
        raise RuntimeError(f"brax's epochs were not one training step each: {env_steps[:4]}")
    if counts != [steps_per_iteration] * args.iterations:
        raise RuntimeError(f"the tap counted {counts[:4]}... transitions per epoch, not "
                           f"{steps_per_iteration}")
    iteration_s = [b - a for a, b in zip(start + ends, ends)]
    result = curve(env_steps, iteration_s, rewards, BRAX_COMPILING)
    result.update(
        setup_s=start[0] - t_setup,  # env build excluded: the env, brax's resets, the Evaluator
        brax_reported_iteration_s=[steps_per_iteration / s for s in brax_sps],
        settings=brax_settings(args))
    if args.brax_episode_log:
        result["logger_task_reward_per_step"] = logger
    return result


def fmt(value) -> str:
    """A task reward for a progress line (None: nothing measured)."""
    return "  -  " if value is None else f"{value:.3f}"


def main(args: Args) -> dict:
    args = validate(args)
    os.makedirs(args.out, exist_ok=True)
    jax.config.update("jax_enable_compilation_cache", False)  # compiles count, as in ours' run
    steps = args.num_envs * args.rollout_length
    print(f"learning speed: {args.num_envs} envs x {args.rollout_length} steps = {steps} env "
          f"steps per iteration, {args.num_minibatches} minibatches x {args.update_epochs} "
          f"epochs, {args.iterations} iterations ({args.iterations * steps:,} env steps), "
          f"terrain {args.terrain}, seed {args.seed} -> {args.out}", flush=True)
    ours = run_ours(args)
    brax = run_brax(args)
    device = jax.devices()[0]
    kind = device.platform if device.device_kind == device.platform else (
        f"{device.platform} ({device.device_kind})")
    result = {
        "args": dataclasses.asdict(args),
        "versions": versions(),
        "device": f"{kind} x{jax.device_count()}",
        "metric": "mean per-step task reward R_task (info['task_reward'], tracking_lin_vel + "
                  "0.5 tracking_ang_vel before dt scaling, max 1.5) over each iteration's "
                  "N x T training transitions",
        "ours": ours,
        "brax": brax,
        "summary": {name: {"final_task_reward": c["task_reward"][-1],
                           "last_10pct_task_reward": tail_mean(c["task_reward"]),
                           "wall_s": c["wall_s"][-1],
                           "wall_s_excluding_compiles": c["wall_s_excluding_compiles"][-1]}
                    for name, c in (("ours", ours), ("brax", brax))},
    }
    json_path = os.path.join(args.out, "learning_speed.json")
    with open(json_path, "w") as f:
        json.dump(result, f, indent=1)
    png_path = os.path.join(args.out, "learning_speed.png")
    figure(png_path, ours, brax,
           f"Aliengo {args.terrain}, {args.num_envs} envs x {args.rollout_length} steps, "
           f"{args.num_minibatches} x {args.update_epochs} minibatch steps, seed {args.seed}; "
           f"{result['device']}; brax {result['versions']['brax']}, jax "
           f"{result['versions']['jax']}")
    for name, s in result["summary"].items():
        print(f"{name:4s}: final task reward {fmt(s['final_task_reward'])}, last 10% "
              f"{fmt(s['last_10pct_task_reward'])}, wall {s['wall_s']:.1f} s "
              f"({s['wall_s_excluding_compiles']:.1f} s without compiles)", flush=True)
    print(f"wrote {json_path} and {png_path}", flush=True)
    return result


def cli(argv: Optional[list[str]] = None) -> int:
    """The command line: argv (default sys.argv[1:]) -> exit code, 0, or 2 after one stderr
    line `error: ...` (tyro's own parse errors keep its format)."""
    return run_utils.run_cli(main, Args, argv)


if __name__ == "__main__":
    sys.exit(cli())
