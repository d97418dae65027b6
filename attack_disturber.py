"""Deliberate attack: a new disturber trained from scratch against a frozen policy.

Section 5.3 of *Learning H-Infinity Locomotion Control* (Long et al., CoRL 2024): "we freeze the
parameters of four well-trained policies and use the same disturber training process in our
method to train a disturber from scratch for each policy", for 500 epochs. This script loads a
`policy.npz` written by `hinf_ppo_aliengo.py` or `hinf_ppo_a1_biped.py` (the robot is read from
the file), holds it fixed, and trains a disturber with the training scripts' objective and
update: Eq. 8's discounted sum of C_t - eta ||d_t|| (GAE with gamma_2 and a value function, a
fall an absorbing state of maximum cost), a PPO-clip surrogate, the eta average of Algorithm 1.
The trained attacker goes to `attacker.npz`, which `evaluate.py` applies as a
disturbance (`envs/policy.py`: `load_attacker`, `attacker_force`).

    python attack_disturber.py --policy runs/NAME/policy.npz                  # 500 iterations
    python attack_disturber.py --policy runs/NAME/policy.npz --terrain stairs_up
    python attack_disturber.py --policy runs/NAME/policy.npz --num-envs 64 --rollout-length 50 \\
        --iterations 50                                                       # a CPU-sized run

The whole iteration (rollout of the frozen policy against the disturber, epochs x minibatches of
the disturber's PPO, eta average) is one jitted function; the Python loop only logs and saves.
Checkpoint files, signals and the CLI's error convention are plumbing, in run_utils.py.
README.md ("Attacking a policy") describes the outputs, the metric names and the choices made
here.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from typing import NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import optax
from flax import linen as nn
from flax import struct

import run_utils
from envs import (A1BipedConfig, A1BipedEnv, AliengoConfig, AliengoEnv, a1_biped, aliengo,
                  disturbance, legged, terrain)
from envs.policy import MLPFile, PolicyFileError, RunningStats, load_policy, save_attacker
from run_utils import UserError, check_bounds

# === Args =====================================================================================
DEFAULT_MAX_FORCE = {"aliengo": 100.0, "a1_biped": 50.0}  # N, each task's training bound
# Section 5.1: "We command the robot to move forward with a velocity of 1.0 m/s."
ALIENGO_COMMAND = (1.0, 0.0, 0.0)
DISTURBERS = ("learned", "uniform", "uniform-direction")
CRITIC_TARGETS = ("cost", "disturber-reward")


@dataclasses.dataclass
class Args:
    # --- experiment
    policy: Optional[str] = None
    """the frozen policy to attack: a policy.npz written by hinf_ppo_aliengo.py or
    hinf_ppo_a1_biped.py (required unless --resume)"""
    exp_name: str = "attack_disturber"
    """name of this experiment (the first part of the run name)"""
    seed: int = 1
    """seed of the attack: disturber network, environments, disturbances"""
    run_name: Optional[str] = None
    """folder under runs/ for the outputs; default
    {exp_name}__{policy's run folder}__{seed}__{time}"""
    track: bool = False
    """log to Weights & Biases (needs network and an API key)"""
    wandb_project_name: str = "hinf-loco"
    """the wandb project"""
    wandb_entity: Optional[str] = None
    """the wandb entity (team or user)"""
    log_every: int = 1
    """print one progress line every this many iterations"""
    save_every: int = 50
    """write the checkpoint and attacker.npz every this many iterations (and always at the end
    and on Ctrl-C / SIGTERM)"""
    resume: Optional[str] = None
    """path of an attack checkpoint (.npz) to continue from, in its own folder; its run's
    arguments are used: a flag not given keeps the checkpoint's value, and only --iterations and
    the logging and saving flags may be given another"""
    start_over: bool = False  # reuse runs/{run_name}, moving an earlier run aside (.old-*)

    # --- environment
    terrain: str = "flat"
    """floor, Aliengo only (the biped task is flat): flat | curriculum | one tile type at
    --terrain-difficulty (slope_up, slope_down, rough_slope_up, rough_slope_down, stairs_up,
    stairs_down, discrete)"""
    terrain_difficulty: float = 0.5
    """difficulty in [0, 1] of a single-tile-type terrain"""
    command: Optional[tuple[float, float, float]] = None
    """velocity command (vx m/s, vy m/s, yaw rate rad/s) held for every episode. Default: the
    paper's evaluation command (1.0, 0.0, 0.0) for the Aliengo; the env's own random commands
    for the A1 biped"""
    num_envs: int = 4096
    """parallel environments"""
    episode_length_s: float = 20.0
    """episode time-out, s"""

    # --- the disturber and its PPO update (the training scripts' values)
    iterations: int = 500
    """attack iterations, each a rollout plus an update (Section 5.3: "500 epochs")"""
    rollout_length: int = 100
    """control steps per environment per iteration"""
    update_epochs: int = 5
    """passes over each rollout"""
    num_minibatches: int = 4
    """minibatches per pass"""
    disturber: str = "learned"
    """learned (the attack) | uniform (no learning: random direction, magnitude uniform in
    [0, max force] every step) | uniform-direction (no learning: random direction every step,
    magnitude held at --force-magnitude; the reference for an attacker of that mean force)"""
    force_magnitude: Optional[float] = None
    """--disturber uniform-direction: the force's magnitude, N (required there)"""
    max_force: Optional[float] = None
    """force bound, N; default 100 for the Aliengo, 50 for the A1 biped (their training bounds)"""
    eta: float = 1.0
    """initial eta, cost per unit of ||d|| (||d|| = force / max force, C before dt scaling)"""
    fixed_eta: bool = False
    """hold eta at --eta instead of following Algorithm 1's average of sum C / sum ||d||"""
    disturber_learning_rate: float = 1e-3
    """learning rate of the disturber (Adam)"""
    disturber_init_std: float = 0.2
    """initial std of the disturber's Gaussian, in units of max force"""
    disturber_ent_coef: float = 0.0
    """entropy bonus of the disturber"""
    clip_coef: float = 0.2
    """PPO clip range of the disturber's surrogate"""
    max_grad_norm: float = 1.0
    """gradient-norm clip, for the disturber and its value function each on its own"""
    hidden: tuple[int, ...] = (512, 256, 128)
    """hidden layers of the disturber (ELU), as the training scripts' --critic-hidden"""
    eta_min_force_norm: float = 0.05
    """skip the eta update when the mean ||d|| of a rollout is below this (the training
    scripts' value)"""
    cost_gamma: float = 0.99
    """gamma_2 of the paper: discount of the disturber's return (Eq. 8) and of its value function"""
    gae_lambda: float = 0.95
    """GAE lambda of the disturber's advantage"""
    critic_target: str = "cost"
    """what the disturber's value function learns: cost (V_cost, the discounted sum of C, as in
    the training scripts, where V_cost also serves the H-infinity term) | disturber-reward (the
    discounted sum of the disturber's own reward C - eta ||d||)"""
    critic_learning_rate: float = 1e-3
    """learning rate of the disturber's value function (Adam; the training scripts' initial
    learning rate)"""


def validate(args: Args) -> Args:
    """Turn every bad flag into one readable error before anything is loaded or compiled. The
    defaults that depend on the robot are filled in by resolve_for_robot."""
    if args.policy is None and args.resume is None:
        raise UserError("--policy: required, the policy.npz of the policy to attack")
    run_utils.check_finite(args)
    run_utils.check_seed(args.seed)
    run_utils.check_run_name(args.exp_name, "--exp-name")
    if args.command is not None and not all(math.isfinite(x) for x in args.command):
        raise UserError(f"--command: must be finite numbers, got {args.command}")
    run_utils.check_choice(args.disturber, DISTURBERS, "disturber", "disturber")
    run_utils.check_choice(args.critic_target, CRITIC_TARGETS, "critic_target", "target")
    run_utils.check_choice(args.terrain, terrain.TERRAIN_NAMES, "terrain", "terrain")
    if args.disturber == "uniform-direction" and args.force_magnitude is None:
        raise UserError("--force-magnitude: required with --disturber uniform-direction (N)")
    if args.force_magnitude is not None and args.disturber != "uniform-direction":
        raise UserError("--force-magnitude: only with --disturber uniform-direction")
    # the absorbing fall's value is C_max / (1 - gamma_2)
    check_bounds(args, ("cost_gamma",), 0.0, 1.0, high_open=True)
    check_bounds(args, ("gae_lambda", "terrain_difficulty"), 0.0, 1.0)
    check_bounds(args, ("disturber_ent_coef", "eta_min_force_norm"), 0.0)
    check_bounds(args, ("eta", "force_magnitude", "max_force", "disturber_learning_rate",
                        "critic_learning_rate", "clip_coef", "disturber_init_std",
                        "episode_length_s", "max_grad_norm"), 0.0, low_open=True)
    check_bounds(args, ("num_envs", "rollout_length", "iterations", "update_epochs",
                        "num_minibatches", "log_every", "save_every"), 1)
    if (args.num_envs * args.rollout_length) % args.num_minibatches:
        raise UserError(f"--num-minibatches: {args.num_minibatches} does not divide the batch of "
                        f"num_envs x rollout_length = {args.num_envs * args.rollout_length}")
    run_utils.check_layers(args, ("hidden",))
    if args.run_name is not None:
        run_utils.check_run_name(args.run_name)
    return args


def resolve_for_robot(args: Args, robot: str) -> Args:
    """The robot's defaults (max force, command, run name) and the biped's flat-only check."""
    if robot == "a1_biped" and args.terrain != "flat":
        raise UserError(f"--terrain: the A1 biped task has flat ground only, got {args.terrain!r}")
    if args.max_force is None:
        args.max_force = DEFAULT_MAX_FORCE[robot]
    if args.force_magnitude is not None and args.force_magnitude > args.max_force:
        raise UserError(f"--force-magnitude: {args.force_magnitude:g} N is above --max-force "
                        f"{args.max_force:g} N")
    if args.command is None and robot == "aliengo":
        args.command = ALIENGO_COMMAND
    if args.run_name is None:
        policy_run = os.path.basename(os.path.dirname(os.path.abspath(args.policy)))
        args.run_name = f"{args.exp_name}__{policy_run}__{args.seed}__{int(time.time())}"
    run_utils.check_run_name(args.run_name)
    return args


# === The frozen policy and the environment: batching, auto-reset, the disturbance field =======
def read_policy(path: str) -> MLPFile:
    try:
        return load_policy(path)
    except PolicyFileError as error:
        raise UserError(f"--policy: {error}") from None


def make_env(args: Args, robot: str):
    """The task's env at the attack's command, floor and force bound (observation noise and
    Table 3 randomisation as in training)."""
    command = None if args.command is None else tuple(args.command)
    try:
        if robot == "aliengo":
            return AliengoEnv(AliengoConfig(terrain=args.terrain,
                                            terrain_difficulty=args.terrain_difficulty,
                                            fixed_command=command, max_force=args.max_force,
                                            episode_length_s=args.episode_length_s))
        return A1BipedEnv(A1BipedConfig(fixed_command=command, max_force=args.max_force,
                                        episode_length_s=args.episode_length_s))
    except ValueError as error:  # a setting the env's config refuses
        raise UserError(str(error)) from None


def check_policy_fits(policy: MLPFile, env, path: str):
    """The file's network must read the env's actor observation and drive its joints."""
    obs_size = env.observation_size["state"][0]
    if policy.input_size != obs_size:
        raise UserError(f"--policy: {path} takes observations of size {policy.input_size}, the "
                        f"{policy.meta['robot']} env gives {obs_size}")
    if policy.output_size != env.action_size:
        raise UserError(f"--policy: {path} outputs {policy.output_size} actions, the "
                        f"{policy.meta['robot']} env takes {env.action_size}")
    scale = policy.meta.get("action_scale")
    if scale is not None and not math.isclose(scale, env.config.action_scale):
        raise UserError(f"--policy: {path} was trained with action scale {scale}, the env uses "
                        f"{env.config.action_scale}")


def policy_arrays(policy: MLPFile) -> dict:
    """The frozen policy's arrays, passed to the jitted step as an argument (not baked into the
    compiled program as constants)."""
    return {"layers": jax.tree.map(jnp.asarray, policy.layers),
            "estimator": jax.tree.map(jnp.asarray, policy.estimator),
            "obs_mean": jnp.asarray(policy.obs_mean), "obs_var": jnp.asarray(policy.obs_var)}


def policy_action(policy: MLPFile, arrays: dict, obs):
    """The frozen policy's deterministic action: its Gaussian's mean (no exploration noise)."""
    return dataclasses.replace(policy, **arrays).mean(obs)


def tree_where(mask, on_true, on_false):
    """Per-environment select between two batched pytrees; mask (num_envs,). Leaves without
    the env axis (MuJoCo Warp's shared contact buffer, empty arrays) are on_false's."""
    def select(a, b):
        if a.ndim == 0 or a.shape[0] != mask.shape[0]:
            return b
        return jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - 1)), a, b)
    return jax.tree.map(select, on_true, on_false)


class BatchedEnv:
    """num_envs copies of the env stepped together. As in the training scripts, the rollout
    restarts an ended episode from a pool of reset states drawn once per rollout (reset_pool,
    restart_states; on the Aliengo's terrain curriculum one draw per level the episode can
    earn), as a reset of every env at every step would cost a physics step (docs/design.md,
    "Resets")."""

    def __init__(self, env, num_envs: int):
        self.env = env
        self.num_envs = num_envs

    def reset(self, rng):
        return jax.vmap(self.env.reset)(jax.random.split(rng, self.num_envs))

    def step(self, state, action, force):
        """The stepped state, before any reset; force (num_envs, 3) N, world frame, norm-clipped."""
        state = state.replace(info={**state.info, "disturbance": force})
        return jax.vmap(self.env.step)(state, action)


# === Networks: the disturber d (a Gaussian over a 3-D force in units of max force), its V =====
class MLP(nn.Module):
    hidden: Sequence[int]
    out: int
    out_scale: float = 1.0

    @nn.compact
    def __call__(self, x):
        for width in self.hidden:
            x = nn.elu(nn.Dense(width, kernel_init=nn.initializers.orthogonal(math.sqrt(2)))(x))
        return nn.Dense(self.out, kernel_init=nn.initializers.orthogonal(self.out_scale))(x)


class GaussianPolicy(nn.Module):
    """Diagonal Gaussian with a state-independent log std: the disturber d(s), whose output is a
    3-D force in units of max force (the training scripts' network)."""

    hidden: Sequence[int]
    size: int
    init_std: float

    @nn.compact
    def __call__(self, obs):
        mean = MLP(self.hidden, self.size, out_scale=0.01)(obs)
        log_std = self.param("log_std", nn.initializers.constant(math.log(self.init_std)),
                             (self.size,))
        return mean, log_std


class ValueFunction(nn.Module):
    """The disturber's value function (V_cost with --critic-target cost), in units of
    worst_cost_to_go."""

    hidden: Sequence[int]

    @nn.compact
    def __call__(self, obs):
        return MLP(self.hidden, 1)(obs)[..., 0]


class Networks(NamedTuple):
    disturber: GaussianPolicy  # d(s), a force in units of max force
    critic: ValueFunction  # its value function, in units of worst_cost_to_go


def make_networks(args: Args) -> Networks:
    """The disturber and its value function, both of --hidden."""
    return Networks(disturber=GaussianPolicy(args.hidden, 3, args.disturber_init_std),
                    critic=ValueFunction(args.hidden))


def make_optimisers(args: Args):
    """Adam for the disturber and for its value function, each at its own fixed rate (the
    attack has no actor, so no KL schedule)."""
    return optax.adam(args.disturber_learning_rate), optax.adam(args.critic_learning_rate)


def gaussian_log_prob(x, mean, log_std):
    return jnp.sum(-0.5 * jnp.square((x - mean) / jnp.exp(log_std)) - log_std
                   - 0.5 * math.log(2 * math.pi), axis=-1)


def gaussian_entropy(log_std):
    return jnp.sum(log_std + 0.5 * math.log(2 * math.pi * math.e), axis=-1)


# === Algorithm 1, "roll out pi_old and d_old": the frozen policy against d_old ================
class Transition(NamedTuple):
    """One control step of every environment, (num_envs, ...) each."""
    privileged_obs: jnp.ndarray  # (N, P) the disturber's observation, raw
    cost: jnp.ndarray  # (N,) C_t = R_task_max - R_task_t (before dt scaling)
    force_norm: jnp.ndarray  # (N,) ||d_t|| = |force| / max_force, in [0, 1]
    done: jnp.ndarray  # (N,) the episode ended at this step (fall or time-out)
    value: jnp.ndarray  # (N,) the value function's V_old(s_t)
    next_value: jnp.ndarray  # (N,) V_old(s_t+1); C_max / (1 - gamma_2) after a fall
    disturber_sample: jnp.ndarray  # (N, 3) the disturber's Gaussian sample (units of max force)
    disturber_log_prob: jnp.ndarray  # (N,) log d_old(sample|s)


@struct.dataclass
class AttackState:
    disturber_params: dict
    disturber_opt_state: optax.OptState
    critic_params: dict  # the disturber's value function
    critic_opt_state: optax.OptState
    privileged_stats: RunningStats
    eta: jnp.ndarray  # cost per unit ||d||
    env_state: object  # batched brax State
    episode_return: jnp.ndarray  # (N,) the frozen policy's running return, for logging
    episode_length: jnp.ndarray  # (N,)
    iteration: jnp.ndarray
    rng: jax.Array


def worst_cost_to_go(args: Args, env) -> float:
    """The value of the absorbing state a fall leads to: maximum cost C_max = R_task_max at every
    step and no force from then on, C_max / (1 - gamma_2). The value function predicts in units
    of it. Of the env, not a constant as in the training scripts: the attack serves both
    robots."""
    return env.R_task_max / (1.0 - args.cost_gamma)


def disturbance_force(args, disturber, disturber_params, privileged_obs_norm, rng):
    """The force for the coming step. Returns (force (N, 3) N, the disturber's sample, its log
    prob); the last two are zeros for the random references. Not the training scripts' (no
    force curriculum to follow, and the references of --disturber instead)."""
    if args.disturber == "learned":
        mean, log_std = disturber.apply(disturber_params, privileged_obs_norm)
        sample = mean + jnp.exp(log_std) * jax.random.normal(rng, mean.shape)
        log_prob = gaussian_log_prob(sample, mean, log_std)
        force = disturbance.clip_force_norm(sample, 1.0) * args.max_force
        return force, sample, log_prob
    num_envs = privileged_obs_norm.shape[0]
    if args.disturber == "uniform":
        force = disturbance.uniform_force(rng, args.max_force, (num_envs,))
    else:  # uniform-direction: the magnitude held at --force-magnitude
        force = args.force_magnitude * disturbance.random_direction(rng, (num_envs,))
    return force, jnp.zeros((num_envs, 3)), jnp.zeros(num_envs)


def rollout(args, batched_env, policy, policy_params, networks, attack_state: AttackState):
    """Runs the frozen policy against d_old for rollout_length steps. Returns (new attack_state,
    transitions (T, N), per-step statistics for logging)."""
    env = batched_env.env
    rng, reset_rng = jax.random.split(attack_state.rng)
    pool = env.reset_pool(attack_state.env_state, reset_rng)  # swapped in at episode ends
    value_after_fall = worst_cost_to_go(args, env)

    def value_of(privileged_obs):
        if args.disturber != "learned":  # the random references learn nothing
            return jnp.zeros(privileged_obs.shape[0])
        privileged_obs_norm = attack_state.privileged_stats.normalise(privileged_obs)
        return value_after_fall * networks.critic.apply(attack_state.critic_params,
                                                     privileged_obs_norm)

    def step(carry, _):
        env_state, episode_return, episode_length, rng = carry
        rng, k_force = jax.random.split(rng)
        action = policy_action(policy, policy_params, env_state.obs["state"])
        privileged_obs_norm = attack_state.privileged_stats.normalise(
            env_state.obs["privileged_state"])
        force, d_sample, d_log_prob = disturbance_force(
            args, networks.disturber, attack_state.disturber_params, privileged_obs_norm,
            k_force)

        stepped = batched_env.step(env_state, action, force)  # s_t+1, before any reset
        # a fall is an absorbing state of maximum cost; a time-out bootstraps the final state
        next_value = jnp.where(stepped.info["fell"] > 0, value_after_fall,
                               value_of(stepped.obs["privileged_state"]))
        # continue from s_t+1, or from a fresh draw where the episode ended
        next_state = tree_where(stepped.done > 0, env.restart_states(stepped, pool), stepped)

        transition = Transition(
            privileged_obs=env_state.obs["privileged_state"],
            cost=stepped.info["cost"],
            force_norm=jnp.linalg.norm(stepped.info["disturbance"], axis=-1) / args.max_force,
            done=stepped.done,
            value=value_of(env_state.obs["privileged_state"]),
            next_value=next_value,
            disturber_sample=d_sample,
            disturber_log_prob=d_log_prob,
        )
        episode_return = episode_return + stepped.reward
        episode_length = episode_length + 1
        stats = {"done": stepped.done, "episode_return": episode_return,
                 "episode_length": episode_length, "fell": stepped.info["fell"],
                 "task_reward": stepped.info["task_reward"], "reward": stepped.reward}
        if "stood_up" in stepped.info:  # the biped: up on its hind legs
            stats["stood_up"] = stepped.info["stood_up"]
        episode_return = episode_return * (1.0 - stepped.done)
        episode_length = episode_length * (1.0 - stepped.done)
        return (next_state, episode_return, episode_length, rng), (transition, stats)

    carry = (attack_state.env_state, attack_state.episode_return, attack_state.episode_length, rng)
    (env_state, episode_return, episode_length, rng), (transitions, stats) = jax.lax.scan(
        step, carry, None, length=args.rollout_length)
    attack_state = attack_state.replace(env_state=env_state, episode_return=episode_return,
                                        episode_length=episode_length, rng=rng)
    return attack_state, transitions, stats


# === Algorithm 1, "compute advantage estimation": the disturber's return (Eq. 8), gathered ====
# === into the update's one typed batch ========================================================
def gae(rewards, values, next_values, dones, gamma, gae_lambda):
    """Generalised advantage estimation over a rollout; all arrays (T, N). next_values[t]
    is what step t bootstraps from (the absorbing state's value after a fall, the final
    state's at a time-out); the recursion stops at every episode end. Returns (advantages,
    value targets)."""
    deltas = rewards + gamma * next_values - values

    def backward(next_advantage, x):
        delta, done = x
        advantage = delta + gamma * gae_lambda * (1.0 - done) * next_advantage
        return advantage, advantage

    _, advantages = jax.lax.scan(backward, jnp.zeros_like(deltas[0]), (deltas, dones),
                                 reverse=True)
    return advantages, advantages + values


def standardise(x):
    """Zero mean, unit standard deviation over the rollout, as PPO does with its advantage."""
    return (x - x.mean()) / (x.std() + 1e-8)


def disturber_advantage_and_targets(transitions: Transition, eta, args: Args):
    """(The disturber's advantage; its value function's targets), (T, N) each.

    Eq. 8: the disturber maximises E[sum_t gamma_2^t (C_t - eta ||d_t||)], so its advantage is
    GAE with gamma_2 over its reward C_t - eta ||d_t||, as in the training scripts. A push's
    effect on C arrives over many steps; the one-step C_t - eta ||d_t|| sees the penalty at once
    and almost none of the cost, and taught the attacker to stop pushing (README, "Attacking a
    policy"). The value function learns the discounted sum of C (--critic-target cost, V_cost as
    in the training scripts) or of C - eta ||d|| (disturber-reward). Not the training scripts'
    disturber_advantage: their V_cost is one of several critics, and always learns C.
    """
    advantage, returns = gae(transitions.cost - eta * transitions.force_norm, transitions.value,
                             transitions.next_value, transitions.done, args.cost_gamma,
                             args.gae_lambda)
    if args.critic_target == "cost":
        _, returns = gae(transitions.cost, transitions.value, transitions.next_value,
                         transitions.done, args.cost_gamma, args.gae_lambda)
    return advantage, returns


class Batch(NamedTuple):
    """Every array the losses read, built once by training_batch: (T, N, ...) each, a
    minibatch's (B, ...)."""

    privileged_obs: jnp.ndarray  # (T, N, P) the disturber's observation, raw
    disturber_sample: jnp.ndarray  # (T, N, 3) d_old's Gaussian sample
    disturber_log_prob: jnp.ndarray  # (T, N) log d_old(sample|s)
    disturber_advantage: jnp.ndarray  # (T, N) standardised
    value: jnp.ndarray  # (T, N) V_old(s_t), the value function's
    returns: jnp.ndarray  # (T, N) its targets


def training_batch(args: Args, transitions: Transition, eta) -> Batch:
    """Algorithm 1's "compute advantage estimation", for the disturber alone (the policy is
    frozen), at the eta of the rollout."""
    tr = transitions
    advantage, returns = disturber_advantage_and_targets(tr, eta, args)
    return Batch(privileged_obs=tr.privileged_obs, disturber_sample=tr.disturber_sample,
                 disturber_log_prob=tr.disturber_log_prob,
                 disturber_advantage=standardise(advantage), value=tr.value, returns=returns)


# === Algorithm 1, "update d": the losses ======================================================
def clipped_surrogate(ratio, advantage, clip_coef):
    """E[min(r A, clip(r, 1 - eps, 1 + eps) A)], PPO's objective (to maximise)."""
    return jnp.mean(jnp.minimum(ratio * advantage,
                                jnp.clip(ratio, 1.0 - clip_coef, 1.0 + clip_coef) * advantage))


def clipped_value_loss(value, old_value, target, clip_coef):
    clipped = old_value + jnp.clip(value - old_value, -clip_coef, clip_coef)
    return jnp.mean(jnp.maximum(jnp.square(value - target), jnp.square(clipped - target)))


def attack_loss(disturber_params, batch: Batch, disturber, privileged_stats, args):
    """-L_disturber: the disturber's PPO-clip surrogate (Eq. 10's form, with the advantage of
    disturber_advantage_and_targets). The training scripts' disturber_loss, and the fraction
    of clipped ratios, which the attack logs as losses/clip_fraction (where the training
    scripts log the actor's)."""
    privileged_obs_norm = privileged_stats.normalise(batch.privileged_obs)
    mean, log_std = disturber.apply(disturber_params, privileged_obs_norm)
    log_prob = gaussian_log_prob(batch.disturber_sample, mean, log_std)
    ratio = jnp.exp(log_prob - batch.disturber_log_prob)
    objective = clipped_surrogate(ratio, batch.disturber_advantage, args.clip_coef)
    entropy = jnp.mean(gaussian_entropy(log_std))
    loss = -objective - args.disturber_ent_coef * entropy
    return loss, {"disturber_objective": objective, "disturber_entropy": entropy,
                  "clip_fraction": jnp.mean(jnp.abs(ratio - 1.0) > args.clip_coef)}


def critic_loss(critic_params, batch: Batch, critic, privileged_stats, args, scale):
    """The value function's PPO-clipped squared error, in units of worst_cost_to_go (scale)."""
    value = critic.apply(critic_params, privileged_stats.normalise(batch.privileged_obs))
    return clipped_value_loss(value, batch.value / scale, batch.returns / scale, args.clip_coef)


# === Algorithm 1, "update d": PPO epochs x minibatches ========================================
def clip_grad_norm(grads, max_norm: float):
    """(grads scaled down to a global norm of at most max_norm, their norm before)."""
    norm = optax.global_norm(grads)
    return jax.tree.map(lambda g: g * jnp.minimum(1.0, max_norm / (norm + 1e-6)), grads), norm


def ppo_update(args, networks: Networks, optimisers, scale, attack_state: AttackState,
               batch: Batch):
    """update_epochs passes over the rollout, each in num_minibatches minibatches: a gradient
    step of the disturber and one of its value function, each clipped on its own as the
    training scripts clip each network, so that the disturber's step does not follow the
    critic's error. scale: worst_cost_to_go, the value function's unit. Returns (attack state
    with the new networks, the losses' means); the random references learn nothing."""
    disturber_optimiser, critic_optimiser = optimisers
    rng, epoch_rng = jax.random.split(attack_state.rng)
    if args.disturber != "learned":
        return attack_state.replace(rng=rng), {}
    privileged_stats = attack_state.privileged_stats
    batch_size = args.num_envs * args.rollout_length
    minibatch_size = batch_size // args.num_minibatches
    # (T, N, ...) -> (T x N, ...): a minibatch is a random draw from the whole rollout (not
    # the training scripts' slices of every env's time steps, which each device shuffles on
    # its own: the attack runs on one)
    batch = jax.tree.map(lambda x: x.reshape((batch_size,) + x.shape[2:]), batch)

    def minibatch_step(carry, minibatch):
        d_params, d_opt_state, v_params, v_opt_state = carry
        d_grads, metrics = jax.grad(attack_loss, has_aux=True)(
            d_params, minibatch, networks.disturber, privileged_stats, args)
        d_grads, metrics["grad_norm_disturber"] = clip_grad_norm(d_grads, args.max_grad_norm)
        updates, d_opt_state = disturber_optimiser.update(d_grads, d_opt_state, d_params)
        d_params = optax.apply_updates(d_params, updates)
        metrics["value_loss"], v_grads = jax.value_and_grad(critic_loss)(
            v_params, minibatch, networks.critic, privileged_stats, args, scale)
        v_grads, metrics["grad_norm_critic"] = clip_grad_norm(v_grads, args.max_grad_norm)
        updates, v_opt_state = critic_optimiser.update(v_grads, v_opt_state, v_params)
        v_params = optax.apply_updates(v_params, updates)
        return (d_params, d_opt_state, v_params, v_opt_state), metrics

    def epoch(carry, rng):
        permutation = jax.random.permutation(rng, batch_size)  # (T x N,)
        minibatches = jax.tree.map(
            lambda x: x[permutation].reshape((args.num_minibatches, minibatch_size)
                                             + x.shape[1:]), batch)
        return jax.lax.scan(minibatch_step, carry, minibatches)

    carry = (attack_state.disturber_params, attack_state.disturber_opt_state,
             attack_state.critic_params, attack_state.critic_opt_state)
    carry, metrics = jax.lax.scan(epoch, carry, jax.random.split(epoch_rng, args.update_epochs))
    d_params, d_opt_state, v_params, v_opt_state = carry
    attack_state = attack_state.replace(
        disturber_params=d_params, disturber_opt_state=d_opt_state, critic_params=v_params,
        critic_opt_state=v_opt_state, rng=rng)
    return attack_state, jax.tree.map(jnp.mean, metrics)


# === Algorithm 1, the last line: the eta average; one iteration ===============================
def eta_update(eta, cost_sum, force_norm_sum, num_steps, min_mean_force_norm):
    """eta <- 0.9 eta + 0.1 sum(C) / sum(||d_old||) (Algorithm 1), skipped when the mean ||d||
    is below min_mean_force_norm (no disturbance to divide by). Returns (eta, skipped)."""
    skipped = force_norm_sum < min_mean_force_norm * num_steps
    ratio = cost_sum / jnp.maximum(force_norm_sum, 1e-9)
    return jnp.where(skipped, eta, 0.9 * eta + 0.1 * ratio), skipped


def attack_step(args, batched_env, policy, networks: Networks, optimisers,
                attack_state: AttackState, policy_params: dict):
    """One iteration of Algorithm 1 with pi frozen (policy_params: policy_arrays). Returns (the
    next attack state, the iteration's metrics)."""
    # Roll out pi (frozen, its mean action) and d_old: transitions (s, d, C, s')
    disturber_log_std_old = attack_state.disturber_params["params"]["log_std"]
    attack_state, transitions, stats = rollout(args, batched_env, policy, policy_params,
                                               networks, attack_state)

    # Compute advantage estimation: the disturber's on C - eta ||d||, its value function's targets
    batch = training_batch(args, transitions, attack_state.eta)

    # Update the disturber (PPO on C - eta ||d||) and its value function
    eta_old = attack_state.eta
    attack_state, losses = ppo_update(args, networks, optimisers,
                                      worst_cost_to_go(args, batched_env.env), attack_state,
                                      batch)

    # eta <- 0.9 eta + 0.1 sum(C) / sum(||d_old||) (held with --fixed-eta; meaningless for the
    # random references)
    eta, eta_skipped = eta_update(attack_state.eta, jnp.sum(transitions.cost),
                                  jnp.sum(transitions.force_norm), transitions.cost.size,
                                  args.eta_min_force_norm)
    if args.fixed_eta or args.disturber != "learned":
        eta, eta_skipped = attack_state.eta, jnp.array(True)

    attack_state = attack_state.replace(
        eta=eta, iteration=attack_state.iteration + 1,
        privileged_stats=attack_state.privileged_stats.update(transitions.privileged_obs))
    metrics = iteration_metrics(args, batched_env, attack_state, transitions, stats, losses,
                                eta_old, eta_skipped, disturber_log_std_old)
    return attack_state, metrics


# === Logging: the metrics, the progress line, the attacker file ===============================
def iteration_metrics(args, batched_env, attack_state, transitions, stats, losses, eta_old,
                      eta_skipped, disturber_log_std_old):
    """The logged metrics, grouped as cleanRL does (charts/, losses/, hinf/), and "finite":
    False when a network or eta is NaN or inf (the loop stops). eta_old: the eta of this
    iteration's advantage."""
    dt = batched_env.env.dt
    done = stats["done"]
    episodes = jnp.sum(done)

    def per_episode(x):  # mean over the episodes that ended in this rollout, else NaN
        return jnp.where(episodes > 0, jnp.sum(x * done) / jnp.maximum(episodes, 1.0), jnp.nan)

    charts = {
        "cost": jnp.mean(transitions.cost),  # what the attack maximises (minus eta ||d||)
        "episodes": episodes,
        "episode_return": per_episode(stats["episode_return"]),
        "episode_length_s": per_episode(stats["episode_length"]) * dt,
        "fall_fraction": per_episode(stats["fell"]),
        "falls_per_s": jnp.sum(stats["fell"]) / (done.size * dt),
        "reward": jnp.mean(stats["reward"]),
        "task_reward": jnp.mean(stats["task_reward"]),
    }
    if "stood_up" in stats:
        charts["stood_up"] = jnp.mean(stats["stood_up"])
    if isinstance(batched_env.env, AliengoEnv) and batched_env.env.curriculum:
        charts["terrain_level"] = jnp.mean(
            attack_state.env_state.info["terrain_level"].astype(jnp.float32))
    hinf = {
        "eta": attack_state.eta,
        "force_N": jnp.mean(transitions.force_norm) * args.max_force,
        "cost_per_force": jnp.sum(transitions.cost) / jnp.maximum(
            jnp.sum(transitions.force_norm), 1e-9),  # sum C / sum ||d||, what eta follows
        "attack_reward": jnp.mean(transitions.cost - eta_old * transitions.force_norm),
        "disturber_std": jnp.mean(jnp.exp(attack_state.disturber_params["params"]["log_std"])),
        "eta_update_skipped": eta_skipped.astype(jnp.float32),
    }
    if args.disturber == "learned":
        hinf["push_N"], hinf["push_noise_N"] = disturbance.push_and_noise(
            transitions.disturber_sample, disturber_log_std_old, args.max_force)
    metrics = run_utils.flatten_groups({"charts": charts, "losses": losses, "hinf": hinf})
    finite = jnp.isfinite(attack_state.eta)
    for leaf in jax.tree.leaves((attack_state.disturber_params, attack_state.critic_params)):
        finite &= jnp.all(jnp.isfinite(leaf))
    metrics["finite"] = finite
    return metrics


class Logger:
    """One line to stdout every log_every iterations, every iteration to
    runs/{run_name}/metrics.jsonl, and to wandb with --track, under the same keys."""

    def __init__(self, args: Args, run_dir: str, start_iteration: int = 0):
        self.args = args  # the log is cut back to start_iteration: each iteration is one line
        self.compiled = start_iteration + 1  # its time is mostly the compile's: no throughput
        self.file = run_utils.open_log(run_dir, start_iteration)
        self.wandb = None
        if args.track:
            import wandb

            self.wandb = wandb.init(project=args.wandb_project_name, entity=args.wandb_entity,
                                    name=args.run_name, config=dataclasses.asdict(args),
                                    dir=run_dir, resume="allow")

    def log(self, iteration: int, metrics: dict):
        record = {"iteration": iteration, **metrics}
        self.file.write(json.dumps(record) + "\n")
        self.file.flush()
        if self.wandb is not None:
            self.wandb.log(metrics, step=iteration)
        if iteration % self.args.log_every == 0 or iteration == self.args.iterations:
            def v(key, spec):  # "-" where nothing was measured
                value = metrics.get(key)
                return format(value, spec) if value is not None else "-".center(
                    len(format(0.0, spec)))

            sps = v("charts/steps_per_s" if iteration != self.compiled else "-", "7,.0f")
            print(f"it {iteration:4d} | steps {metrics['env_steps']:>10,d} | "
                  f"{sps} sps | cost {v('charts/cost', '.3f')} | |d| "
                  f"{v('hinf/force_N', '5.1f')} N"
                  + (f" (push {v('hinf/push_N', '4.1f')})" if "hinf/push_N" in metrics else "")
                  + f" | eta {v('hinf/eta', '.3f')} | policy return "
                  f"{v('charts/episode_return', '6.2f')} | len "
                  f"{v('charts/episode_length_s', '5.1f')} s | falls/s "
                  f"{v('charts/falls_per_s', '.3f')} | task {v('charts/task_reward', '.3f')}"
                  + (f" | up {v('charts/stood_up', '.2f')}" if "charts/stood_up" in metrics
                     else "")
                  + (f" | level {v('charts/terrain_level', '.2f')}"
                     if "charts/terrain_level" in metrics else ""), flush=True)

    def close(self):
        self.file.close()
        if self.wandb is not None:
            self.wandb.finish()


def save_attacker_file(path: str, attack_state: AttackState, args: Args, robot: str):
    """attacker.npz for evaluate.py: the disturber and the normaliser it acts with."""
    meta = {"script": os.path.basename(__file__), "robot": robot, "max_force": args.max_force,
            "policy": args.policy, "eta": float(attack_state.eta),
            "iteration": int(attack_state.iteration),
            "hidden": list(args.hidden), "activation": "elu", "output": "force / max_force, "
            "norm clipped to 1, world frame", "terrain": args.terrain,
            "command": None if args.command is None else list(args.command),
            "fixed_eta": args.fixed_eta, "disturber": args.disturber}
    stats = attack_state.privileged_stats
    save_attacker(path, attack_state.disturber_params, stats.mean, stats.var, meta)


# === Setup: the initial state, the jitted step ================================================
def init_attack_state(args, batched_env, networks, optimisers) -> AttackState:
    disturber_optimiser, critic_optimiser = optimisers
    privileged_size = batched_env.env.observation_size["privileged_state"][0]
    rng = jax.random.PRNGKey(args.seed)
    rng, k_env, k_dist, k_critic, k_clock = jax.random.split(rng, 5)
    disturber_params = networks.disturber.init(k_dist, jnp.zeros((1, privileged_size)))
    critic_params = networks.critic.init(k_critic, jnp.zeros((1, privileged_size)))
    # each env's first episode at a random point of its clock, as legged_gym starts
    env_state = legged.spread_episode_starts(jax.jit(batched_env.reset)(k_env), k_clock,
                                             batched_env.env.episode_steps)
    return AttackState(
        disturber_params=disturber_params,
        disturber_opt_state=disturber_optimiser.init(disturber_params),
        critic_params=critic_params,
        critic_opt_state=critic_optimiser.init(critic_params),
        privileged_stats=RunningStats.create(privileged_size),
        eta=jnp.float32(args.eta),
        env_state=env_state,
        episode_return=jnp.zeros(args.num_envs),
        episode_length=jnp.zeros(args.num_envs),
        iteration=jnp.int32(0),
        rng=rng,
    )


def make_attack_step(args, batched_env, policy, networks: Networks, optimisers):
    """attack_step, jitted once, its state donated; the frozen policy's arrays are an argument
    (policy_arrays), not constants of the compiled program."""
    def step(attack_state, policy_params):
        return attack_step(args, batched_env, policy, networks, optimisers, attack_state,
                           policy_params)
    return jax.jit(step, donate_argnums=0)


# === main =====================================================================================
# What --resume may change: how long the attack goes on and how it logs; the rest is the
# checkpoint's (run_utils.resumed_args refuses a different value).
RESUME_CHANGEABLE = ("iterations", "log_every", "save_every", "track")
# the CPU recipe (README.md), which a run on a machine without a GPU is pointed to
CPU_FLAGS = ("--num-envs", "128", "--rollout-length", "24", "--iterations", "100", "--terrain",
             "flat")


def main(args: Args) -> dict:
    """Trains the attacker; returns the last iteration's metrics. Raises UserError for bad
    input."""
    run_utils.use_compile_cache()
    if args.resume:  # a resumed run may run longer
        args = run_utils.resumed_args(args, Args, RESUME_CHANGEABLE)
    args = validate(args)
    policy = read_policy(args.policy)
    robot = policy.meta["robot"]
    args = resolve_for_robot(args, robot)
    config = AliengoConfig() if robot == "aliengo" else A1BipedConfig()
    run_utils.check_episode_length(args, "episode_length_s", config.dt)
    if args.command is not None:
        run_utils.check_command(args.command, config, "--command")
    privileged = sum(size for _, size in (aliengo if robot == "aliengo" else a1_biped
                                          ).PRIVILEGED_LAYOUT)
    run_utils.check_memory(jax.devices()[:1], args.num_envs, args.rollout_length,
                           policy.input_size + privileged + 2 * 3 + 8)
    env = make_env(args, robot)
    check_policy_fits(policy, env, args.policy)
    with run_utils.run_folder(args, args.resume, args.start_over) as run_dir:
        batched_env = BatchedEnv(env, args.num_envs)
        networks, optimisers = make_networks(args), make_optimisers(args)
        attack_state = init_attack_state(args, batched_env, networks, optimisers)
        if args.resume:
            attack_state = jax.tree.map(jnp.asarray,
                                        run_utils.load_checkpoint(args.resume, attack_state))
            print(f"resumed from {args.resume} at iteration {int(attack_state.iteration)} of "
                  f"{args.iterations}", flush=True)
        attack_step = make_attack_step(args, batched_env, policy, networks, optimisers)
        frozen = policy_arrays(policy)

        checkpoint_path = os.path.join(run_dir, "checkpoint.npz")
        attacker_path = os.path.join(run_dir, "attacker.npz")

        def save(attack_state):
            run_utils.save_checkpoint(checkpoint_path, attack_state, args)
            save_attacker_file(attacker_path, attack_state, args, robot)

        print(f"run {args.run_name}: attacking {args.policy} ({robot}), disturber="
              f"{args.disturber} max_force={args.max_force:g} N eta={args.eta:g}"
              f"{' (fixed)' if args.fixed_eta else ''} command={args.command} terrain="
              f"{args.terrain if robot == 'aliengo' else 'flat'} num_envs={args.num_envs} "
              f"rollout={args.rollout_length} -> {run_dir}", flush=True)
        print(f"compiling the attack step and running iteration {int(attack_state.iteration) + 1}"
              " (about a minute on a 2-core CPU at CPU sizes); Ctrl-C or SIGTERM stops at once "
              "until it is done", flush=True)
        logger = Logger(args, run_dir, int(attack_state.iteration))
        try:
            attack_state, metrics, stopped = run_utils.train_loop(
                lambda state: attack_step(state, frozen), attack_state,
                iterations=args.iterations,
                steps_per_iteration=args.num_envs * args.rollout_length, save=save,
                log=logger.log, save_every=args.save_every, checkpoint_path=checkpoint_path,
                cpu_command=run_utils.shlex.join(["python", "attack_disturber.py", "--policy",
                                                  args.policy, *CPU_FLAGS]))
        finally:
            logger.close()
        if not stopped:
            print(f"done: {int(attack_state.iteration)} iterations; checkpoint {checkpoint_path}, "
                  f"attacker {attacker_path}; " + run_utils.next_steps(
                      checkpoint_path, args.iterations, "--policy", args.policy, "--protocol",
                      "attack", "--attacker", attacker_path), flush=True)
    if metrics:
        print(f"last iteration: cost {metrics['charts/cost']:.3f}, mean force "
              f"{metrics['hinf/force_N']:.1f} N, eta {metrics['hinf/eta']:.3f}, task reward "
              f"{metrics['charts/task_reward']:.3f}", flush=True)
    return metrics


def cli(argv: Optional[list[str]] = None) -> int:
    return run_utils.run_cli(main, Args, argv)


if __name__ == "__main__":
    sys.exit(cli())
