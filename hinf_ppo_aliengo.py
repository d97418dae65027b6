"""H-infinity PPO for Unitree Aliengo locomotion with a learnable disturber.

Trains a velocity-tracking policy with PPO while a disturber network pushes the robot's trunk,
as in *Learning H-Infinity Locomotion Control* (Long et al., CoRL 2024), Section 4 and
Algorithm 1. The disturber maximises the cost it causes minus eta times its force; the actor
maximises the PPO objective plus lambda times the H-infinity constraint term
L_Hinf = E[eta ||d|| - C + V_cost(s) - V_cost(s')], and lambda follows dual gradient descent.

    python hinf_ppo_aliengo.py --eta 1.0                       # the paper's method ("ours")
    python hinf_ppo_aliengo.py --variant baseline              # curriculum forces, no H-inf
    python hinf_ppo_aliengo.py --num-envs 64 --iterations 50   # a CPU-sized run

The whole iteration (rollout, advantages, epochs x minibatches, dual and eta updates) is one
jitted function; the Python loop only logs and checkpoints. README.md ("Training") describes
the outputs, the units of C and ||d||, and how this file maps to the paper's equations.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import sys
import time
from typing import NamedTuple, Optional, Sequence

# ---------------------------------------------------------------------------------------------
# Args
# ---------------------------------------------------------------------------------------------

VARIANTS = {  # the paper's four training settings (Section 5), as (disturber, hinf_loss)
    "ours": ("learned", True),
    "ours-no-hinf": ("learned", False),
    "ours-no-disturber": ("curriculum", True),
    "baseline": ("curriculum", False),
}
DISTURBERS = ("learned", "curriculum", "uniform", "none")


@dataclasses.dataclass
class Args:
    # --- experiment
    exp_name: str = "hinf_ppo_aliengo"
    """name of this experiment (the first part of the run name)"""
    seed: int = 1
    """seed of the whole run: networks, environments, disturbances"""
    run_name: Optional[str] = None
    """folder under runs/ for logs and checkpoints; default {exp_name}__{variant}__{seed}__{time}"""
    track: bool = False
    """log to Weights & Biases (needs network and an API key)"""
    wandb_project_name: str = "hinf-loco"
    """the wandb project"""
    wandb_entity: Optional[str] = None
    """the wandb entity (team or user)"""
    log_every: int = 1
    """print one progress line every this many iterations"""
    save_every: int = 100
    """write a checkpoint every this many iterations (and always at the end)"""
    resume: Optional[str] = None
    """path of a checkpoint (.npz) to continue from; its run's arguments are used"""

    # --- environment
    terrain: str = "curriculum"
    """floor of the training env: curriculum (the paper's map of slopes, stairs and discrete
    height fields, levels following each robot's progress) | flat | one tile type at
    --terrain-difficulty (slope_up, slope_down, rough_slope_up, rough_slope_down, stairs_up,
    stairs_down, discrete)"""
    terrain_difficulty: float = 0.5
    """difficulty in [0, 1] of a single-tile-type terrain"""
    num_envs: int = 4096
    """parallel environments (the paper: 4096)"""
    episode_length_s: float = 20.0
    """episode time-out, s"""
    impl: str = "jax"
    """MJX implementation: jax (default) | warp (MuJoCo Warp, for NVIDIA GPUs; needs pip install
    -r requirements-warp.txt)"""

    # --- devices (data parallel: the environments split over devices, parameters replicated)
    num_devices: int = 0
    """devices to split the environments over; 0 = all (every GPU of every process)"""
    coordinator_address: Optional[str] = None
    """multi-host: host:port of process 0, for jax.distributed (or $JAX_COORDINATOR_ADDRESS)"""
    num_processes: Optional[int] = None
    """multi-host: number of processes (one per host; or $JAX_NUM_PROCESSES)"""
    process_id: Optional[int] = None
    """multi-host: this process's index, 0 on the coordinator (or $JAX_PROCESS_ID)"""

    # --- PPO (the lab's locomotion defaults)
    rollout_length: int = 100
    """control steps per environment per iteration (the paper: 100)"""
    iterations: int = 5000
    """training iterations, each a rollout plus an update (the paper's "5000 epochs")"""
    update_epochs: int = 5
    """passes over each rollout"""
    num_minibatches: int = 4
    """minibatches per pass"""
    learning_rate: float = 1e-3
    """initial learning rate of the actor and both critics"""
    desired_kl: float = 0.01
    """adaptive learning rate: target KL per minibatch; 0 keeps the learning rate fixed"""
    gamma: float = 0.99
    """discount of the reward"""
    gae_lambda: float = 0.95
    """GAE lambda (for reward and cost alike)"""
    clip_coef: float = 0.2
    """PPO clip range, also used for the value, H-infinity and disturber surrogates"""
    ent_coef: float = 0.01
    """entropy bonus of the actor"""
    vf_coef: float = 1.0
    """weight of the value losses (V and V_cost)"""
    max_grad_norm: float = 1.0
    """gradient-norm clip, applied to each network on its own (actor, V, V_cost, disturber)"""
    init_action_std: float = 0.5
    """initial standard deviation of the actor's Gaussian. Not rsl_rl's 1.0: with the Aliengo's
    action scale 0.5 and Kp 40 that saturates a motor nearly every step, Table 2's torque-limit
    term then zeroes every clipped reward, and nothing is learned (measured: reward 0.0 for
    60 iterations at 64 envs)"""
    actor_hidden: tuple[int, ...] = (512, 256, 128)
    """hidden layers of the actor (ELU)"""
    critic_hidden: tuple[int, ...] = (512, 256, 128)
    """hidden layers of V, V_cost and the disturber (ELU)"""

    # --- disturber and H-infinity
    variant: Optional[str] = None
    """shortcut by the paper's names: ours | ours-no-hinf | ours-no-disturber | baseline
    (sets --disturber and --hinf-loss)"""
    disturber: str = "learned"
    """learned | curriculum (bound grows 0 -> max force over training) | uniform | none"""
    hinf_loss: bool = True
    """add lambda * L_Hinf to the actor objective and train V_cost"""
    max_force: float = 100.0
    """force bound, N: the learned disturber is clipped to it, the curriculum grows to it"""
    force_curriculum_iterations: Optional[int] = None
    """--disturber curriculum: iterations over which the bound grows from 0 to --max-force;
    default --iterations of the run's start (kept on --resume, so that raising --iterations
    does not shrink the bound mid-run)"""
    eta: float = 1.0
    """initial eta, cost per unit of ||d|| (||d|| = force / max force, C before dt scaling)"""
    fixed_eta: bool = False
    """hold eta at --eta (Eq. 7's sub-optimal problem "for a given eta") instead of Algorithm 1's
    average of sum C / sum ||d||"""
    lambda_init: float = 1.0
    """initial Lagrange multiplier lambda of the H-infinity constraint"""
    lambda_max: float = 10.0
    """upper bound of lambda (the H-infinity term's weight relative to the normalised PPO
    advantage); dual descent keeps it in [0, lambda_max]"""
    alpha: float = 0.05
    """step size of lambda's dual gradient descent"""
    cost_gamma: float = 0.99
    """gamma_2 of the paper: discount of the cost, for V_cost and the disturber's return (Eq. 8)"""
    disturber_learning_rate: float = 1e-3
    """learning rate of the disturber"""
    disturber_init_std: float = 0.2
    """initial std of the disturber's Gaussian, in units of max force"""
    disturber_ent_coef: float = 0.0
    """entropy bonus of the disturber"""
    eta_min_force_norm: float = 0.05
    """skip the eta update when the mean ||d|| of a rollout is below this (5 N of 100 N): with
    almost no force, sum C / sum ||d|| measures the cost the pushes do not cause (the curriculum's
    first non-skipped update at ||d|| ~ 1e-3 sent eta to ~110)"""


class UserError(Exception):
    """A bad flag or file: reported as one line, exit code 2, no traceback."""


def validate(args: Args) -> Args:
    """Resolve --variant and turn every bad combination into one readable error."""
    if args.variant is not None:
        if args.variant not in VARIANTS:
            raise UserError(f"--variant: unknown variant {args.variant!r}; "
                            f"choose one of {', '.join(VARIANTS)}")
        args.disturber, args.hinf_loss = VARIANTS[args.variant]
    for field in dataclasses.fields(args):  # nan and inf pass every comparison below
        value = getattr(args, field.name)
        if isinstance(value, float) and not math.isfinite(value):
            raise UserError(f"--{field.name.replace('_', '-')}: must be a finite number, got {value}")
    if args.disturber not in DISTURBERS:
        raise UserError(f"--disturber: unknown disturber {args.disturber!r}; "
                        f"choose one of {', '.join(DISTURBERS)}")
    if not args.eta > 0:
        raise UserError(f"--eta: must be > 0, got {args.eta}")
    if args.max_force < 0:
        raise UserError(f"--max-force: must be >= 0 N, got {args.max_force}")
    if args.disturber != "none" and args.max_force == 0:
        raise UserError(f"--max-force: is 0 with --disturber {args.disturber}; use --disturber none")
    if args.lambda_init < 0 or args.alpha < 0:
        raise UserError("--lambda-init and --alpha: must be >= 0")
    if not args.lambda_max >= args.lambda_init:
        raise UserError(f"--lambda-max: must be >= --lambda-init ({args.lambda_init}), "
                        f"got {args.lambda_max}")
    for name in ("gamma", "gae_lambda"):
        if not 0.0 <= getattr(args, name) <= 1.0:
            raise UserError(f"--{name.replace('_', '-')}: must be in [0, 1], got {getattr(args, name)}")
    if not 0.0 <= args.cost_gamma < 1.0:  # the absorbing fall's cost-to-go is C_max / (1 - gamma_2)
        raise UserError(f"--cost-gamma: must be in [0, 1), got {args.cost_gamma}")
    for name in ("ent_coef", "vf_coef", "disturber_ent_coef", "desired_kl", "eta_min_force_norm"):
        if getattr(args, name) < 0:
            raise UserError(f"--{name.replace('_', '-')}: must be >= 0, got {getattr(args, name)}")
    for name in ("actor_hidden", "critic_hidden"):
        if not getattr(args, name) or min(getattr(args, name)) < 1:
            raise UserError(f"--{name.replace('_', '-')}: needs one or more layer widths >= 1, "
                            f"got {getattr(args, name)}")
    if args.force_curriculum_iterations is None:
        args.force_curriculum_iterations = args.iterations
    for name in ("num_envs", "rollout_length", "iterations", "update_epochs", "num_minibatches",
                 "log_every", "save_every", "force_curriculum_iterations"):
        if getattr(args, name) < 1:
            raise UserError(f"--{name.replace('_', '-')}: must be >= 1, got {getattr(args, name)}")
    if args.rollout_length % args.num_minibatches:  # a minibatch = T / M steps of every env
        raise UserError(f"--num-minibatches: {args.num_minibatches} does not divide "
                        f"--rollout-length {args.rollout_length}")
    if args.num_devices < 0:
        raise UserError(f"--num-devices: must be >= 0 (0 = all), got {args.num_devices}")
    for name in ("learning_rate", "disturber_learning_rate", "clip_coef", "init_action_std",
                 "disturber_init_std", "episode_length_s", "max_grad_norm"):
        if not getattr(args, name) > 0:
            raise UserError(f"--{name.replace('_', '-')}: must be > 0, got {getattr(args, name)}")
    if args.terrain not in terrain.TERRAIN_NAMES:  # (the module is imported below Args)
        raise UserError(f"--terrain: unknown terrain {args.terrain!r}; "
                        f"choose one of {', '.join(terrain.TERRAIN_NAMES)}")
    if not 0.0 <= args.terrain_difficulty <= 1.0:
        raise UserError(f"--terrain-difficulty: must be in [0, 1], got {args.terrain_difficulty}")
    if args.impl not in legged.IMPLS:  # (the module is imported below Args)
        raise UserError(f"--impl: unknown MJX implementation {args.impl!r}; "
                        f"choose {' or '.join(legged.IMPLS)}")
    if args.impl == "warp":
        try:
            import warp  # noqa: F401
        except ImportError:
            raise UserError("--impl warp: needs warp-lang "
                            "(pip install -r requirements-warp.txt)") from None
        if args.terrain == "curriculum":  # select_fresh indexes every leaf of the fresh states
            raise UserError("--impl warp: does not run with --terrain curriculum yet (Warp's "
                            "contact buffer has no env axis); choose flat or one tile type")
    if args.run_name is None:
        variant = args.variant or f"{args.disturber}{'-hinf' if args.hinf_loss else ''}"
        args.run_name = f"{args.exp_name}__{variant}__{args.seed}__{int(time.time())}"
    return args


# Heavy imports after Args, so that `--help` and bad flags answer at once.
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402
from flax import linen as nn  # noqa: E402
from flax import struct  # noqa: E402
from jax.experimental import multihost_utils  # noqa: E402
from jax.sharding import Mesh, NamedSharding, PartitionSpec  # noqa: E402

from envs import AliengoConfig, AliengoEnv, disturbance, legged, terrain  # noqa: E402
from envs.aliengo import R_TASK_MAX  # noqa: E402

# ---------------------------------------------------------------------------------------------
# Environment wrapper: batching, auto-reset, the disturbance field
# ---------------------------------------------------------------------------------------------


def tree_where(mask, on_true, on_false):
    """Per-environment select between two batched pytrees; mask (num_envs,). Leaves without
    the env axis are on_false's: with --impl warp, MuJoCo Warp's contact buffer (shared by all
    environments and refilled by every physics step) and its empty arrays."""
    def select(a, b):
        if a.ndim == 0 or a.shape[0] != mask.shape[0]:
            return b
        return jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - 1)), a, b)
    return jax.tree.map(select, on_true, on_false)


class BatchedEnv:
    """num_envs copies of the env stepped together; the rollout restarts each where its
    episode ends.

    Resetting every environment at every step (and selecting) would cost about as much as
    a physics step; instead fresh reset states are drawn once per rollout and swapped in where
    an episode ends. With the terrain curriculum, each environment gets three, on its terrain
    column one level down, on the same level and one level up (a random level above the top),
    and the curriculum's verdict on the finished episode picks one. An environment that ends
    two episodes within one rollout (100 steps = 2 s) starts both from the same draws.
    """

    CURRICULUM_MOVES = (-1, 0, 1)  # the fresh states' levels relative to the current one

    def __init__(self, env: AliengoEnv, num_envs: int):
        self.env = env
        self.num_envs = num_envs

    def reset(self, rng):
        return jax.vmap(self.env.reset)(jax.random.split(rng, self.num_envs))

    def fresh_states(self, state, rng):
        """Reset states to swap in during the coming rollout: (num_envs, ...) without the
        curriculum, (3, num_envs, ...) with it (CURRICULUM_MOVES)."""
        if not self.env.curriculum:
            return self.reset(rng)
        level, column = state.info["terrain_level"], state.info["terrain_column"]  # (N,)
        k_level, k_reset = jax.random.split(rng)
        moves = jnp.array(self.CURRICULUM_MOVES)[:, None]  # (3, 1)
        levels = terrain.next_level(level[None], moves, self.env.terrain_map.num_levels,
                                    k_level)  # (3, N)
        columns = jnp.broadcast_to(column, levels.shape)
        keys = jax.random.split(k_reset, levels.shape)  # (3, N) keys
        return jax.vmap(jax.vmap(self.env.reset_on_tile))(keys, levels, columns)

    def step(self, state, action, force):
        """The finished step's state, before any reset. force: (num_envs, 3) N, world frame;
        the env clips its norm to its max_force."""
        state = state.replace(info={**state.info, "disturbance": force})
        return jax.vmap(self.env.step)(state, action)

    def select_fresh(self, finished, fresh):
        """Of the fresh draws, the one each environment restarts from if its episode ended:
        with the curriculum, the draw on the level that episode earned. fresh: any pytree with
        the draws' leading axes (the states, and the rollout's values of them)."""
        if not self.env.curriculum:
            return fresh
        pick = jax.vmap(self.env.curriculum_move)(finished) + 1  # (num_envs,) into the draws
        return jax.tree.map(lambda x: x[pick, jnp.arange(self.num_envs)], fresh)


# ---------------------------------------------------------------------------------------------
# Networks: actor pi, critic V, cost critic V_cost, disturber d
# ---------------------------------------------------------------------------------------------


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
    """Diagonal Gaussian with a state-independent log std: the actor pi(a|s) and the
    disturber d(s), which outputs a 3-D force in units of max force."""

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
    """V(s) for the reward, or V_cost(s) for the cost C."""

    hidden: Sequence[int]

    @nn.compact
    def __call__(self, obs):
        return MLP(self.hidden, 1)(obs)[..., 0]


def gaussian_log_prob(x, mean, log_std):
    return jnp.sum(-0.5 * jnp.square((x - mean) / jnp.exp(log_std)) - log_std
                   - 0.5 * math.log(2 * math.pi), axis=-1)


def gaussian_entropy(log_std):
    return jnp.sum(log_std + 0.5 * math.log(2 * math.pi * math.e), axis=-1)


def gaussian_kl(mean_old, log_std_old, mean, log_std):
    """KL(old || new) of diagonal Gaussians, summed over dimensions."""
    var_old, var = jnp.exp(2 * log_std_old), jnp.exp(2 * log_std)
    return jnp.sum(log_std - log_std_old + (var_old + jnp.square(mean_old - mean)) / (2 * var)
                   - 0.5, axis=-1)


# Observation normalisation with running statistics (Chan et al.'s parallel update).
@struct.dataclass
class RunningStats:
    mean: jnp.ndarray
    var: jnp.ndarray
    count: jnp.ndarray

    @classmethod
    def create(cls, size):
        return cls(jnp.zeros(size), jnp.ones(size), jnp.float32(1e-4))

    def update(self, x):
        """x (..., size): merge a batch into the statistics."""
        x = x.reshape(-1, x.shape[-1])
        n = x.shape[0]
        batch_mean, batch_var = jnp.mean(x, 0), jnp.var(x, 0)
        total = self.count + n
        delta = batch_mean - self.mean
        mean = self.mean + delta * n / total
        m2 = self.var * self.count + batch_var * n + jnp.square(delta) * self.count * n / total
        return RunningStats(mean, m2 / total, total)

    def normalise(self, x):
        return jnp.clip((x - self.mean) / jnp.sqrt(self.var + 1e-8), -10.0, 10.0)


# ---------------------------------------------------------------------------------------------
# Rollout
# ---------------------------------------------------------------------------------------------


class Transition(NamedTuple):
    """One control step of every environment, (num_envs, ...) each."""

    obs: jnp.ndarray  # (N, 270) actor observation, raw
    privileged_obs: jnp.ndarray  # (N, 260) critic / disturber observation, raw
    action: jnp.ndarray  # (N, 12)
    log_prob: jnp.ndarray  # (N,) log pi_old(a|s)
    action_mean: jnp.ndarray  # (N, 12) pi_old's mean, for the KL
    value: jnp.ndarray  # (N,) V_old(s_t)
    cost_value: jnp.ndarray  # (N,) V_cost_old(s_t)
    next_value: jnp.ndarray  # (N,) V_old(s_t+1); 0 after a fall, the final state's at time-out
    next_cost_value: jnp.ndarray  # (N,) V_cost_old(s_t+1); C_max / (1 - gamma_2) after a fall
    reward: jnp.ndarray  # (N,) R_t (all Table 2 terms, dt-scaled)
    cost: jnp.ndarray  # (N,) C_t = R_task_max - R_task_t (before dt scaling)
    done: jnp.ndarray  # (N,) the episode ended at this step (fall or time-out)
    force_norm: jnp.ndarray  # (N,) ||d_t|| = |force| / max_force, in [0, 1]
    disturber_sample: jnp.ndarray  # (N, 3) the disturber's Gaussian sample (units of max force)
    disturber_log_prob: jnp.ndarray  # (N,) log d_old(sample|s)


@struct.dataclass
class TrainState:
    params: dict  # {"actor", "critic", "cost_critic"}: one optimiser, adaptive learning rate
    opt_state: optax.OptState
    disturber_params: dict
    disturber_opt_state: optax.OptState
    obs_stats: RunningStats
    privileged_stats: RunningStats
    eta: jnp.ndarray  # H-infinity bound estimate, cost per unit ||d||
    lam: jnp.ndarray  # lambda, the Lagrange multiplier of the H-infinity constraint
    learning_rate: jnp.ndarray
    env_state: object  # batched brax State
    episode_return: jnp.ndarray  # (N,) running sums for logging
    episode_length: jnp.ndarray  # (N,)
    iteration: jnp.ndarray
    rng: jax.Array


def make_networks(args: Args, env: AliengoEnv):
    actor = GaussianPolicy(args.actor_hidden, env.action_size, args.init_action_std)
    critic = ValueFunction(args.critic_hidden)
    cost_critic = ValueFunction(args.critic_hidden)
    disturber_net = GaussianPolicy(args.critic_hidden, 3, args.disturber_init_std)
    return actor, critic, cost_critic, disturber_net


def make_optimiser():
    """Adam with the learning rate as state (for the KL schedule). Gradients reach it clipped
    network by network (clip_each_network)."""
    return optax.inject_hyperparams(optax.adam)


def clip_grad_norm(grads, max_norm: float):
    """(grads scaled down to a global norm of at most max_norm, their norm before)."""
    norm = optax.global_norm(grads)
    return jax.tree.map(lambda g: g * jnp.minimum(1.0, max_norm / (norm + 1e-6)), grads), norm


def clip_each_network(grads: dict, max_norm: float):
    """Each network's gradient (each top-level entry) clipped to max_norm on its own. Returns
    (clipped gradients, {name: norm before clipping}). One global clip made the actor's gradient
    depend on the critics' errors: at initialisation the norms were actor 1.6, V 0.09 and
    V_cost 220 (C is not dt-scaled), so the actor's gradient was scaled by 1/220, by a factor
    that then drifted as V_cost fitted (Adam's moment estimates lag such drifts)."""
    clipped = {name: clip_grad_norm(g, max_norm) for name, g in grads.items()}
    return ({name: g for name, (g, _) in clipped.items()},
            {name: norm for name, (_, norm) in clipped.items()})


def uses_cost_critic(args: Args) -> bool:
    """V_cost is trained for the H-infinity term and as the learned disturber's value function."""
    return args.hinf_loss or args.disturber == "learned"


def worst_cost_to_go(args: Args) -> float:
    """V_cost of the absorbing state a fall leads to: the maximum cost C_max = R_task_max at
    every step from then on, C_max / (1 - gamma_2) (150 with the defaults). V_cost's network
    predicts V_cost in units of this bound (the paper's 0 <= V_cost <= V_cost_max), so its
    targets are O(1) like V's and its clipped value loss moves at V's pace."""
    return R_TASK_MAX / (1.0 - args.cost_gamma)


def disturbance_force(args, disturber_net, disturber_params, privileged_n, iteration, rng):
    """The force for the coming step, by disturber mode. Returns (force (N, 3) N, the
    disturber's sample, its log prob); the last two are zeros unless the disturber is learned."""
    num_envs = privileged_n.shape[0]
    zeros3, zeros = jnp.zeros((num_envs, 3)), jnp.zeros(num_envs)
    if args.disturber == "learned":
        mean, log_std = disturber_net.apply(disturber_params, privileged_n)
        sample = mean + jnp.exp(log_std) * jax.random.normal(rng, mean.shape)
        log_prob = gaussian_log_prob(sample, mean, log_std)
        force = disturbance.clip_force_norm(sample, 1.0) * args.max_force
        return force, sample, log_prob
    if args.disturber == "curriculum":
        # upper bound grows linearly from 0 to max_force over the run; direction uniform
        bound = args.max_force * jnp.minimum(1.0, iteration / args.force_curriculum_iterations)
        return disturbance.uniform_force(rng, bound, (num_envs,)), zeros3, zeros
    if args.disturber == "uniform":
        return disturbance.uniform_force(rng, args.max_force, (num_envs,)), zeros3, zeros
    return zeros3, zeros3, zeros


def bootstrap_values(final_value, final_cost_value, fell, cost_value_after_fall):
    """(V(s_t+1), V_cost(s_t+1)) each step bootstraps from. A fall is an absorbing state of
    maximum cost: no reward (V = 0) and V_cost = C_max / (1 - gamma_2) from then on, so that
    falling is the worst outcome for the policy, in the reward and in the H-infinity term, and
    the best for the disturber. (Bootstrapping V_cost = 0 instead made a fall the cheapest
    outcome: h_t jumped by V_cost(s_t) and lambda * h rewarded falling.) Mid-episode and at a
    time-out, the critics' values of the step's own successor."""
    return (final_value * (1.0 - fell),
            jnp.where(fell > 0, cost_value_after_fall, final_cost_value))


def rollout(args, batched_env, networks, ts: TrainState):
    """Runs pi_old (and d_old) for rollout_length steps. Returns (new ts, transitions (T, N),
    finished-episode statistics)."""
    actor, critic, cost_critic, disturber_net = networks
    rng, reset_rng = jax.random.split(ts.rng)
    fresh = batched_env.fresh_states(ts.env_state, reset_rng)  # swapped in at episode ends

    def values_of(privileged_obs):
        """(V_old, V_cost_old) of raw privileged observations (V_cost 0 when it is not used)."""
        privileged_n = ts.privileged_stats.normalise(privileged_obs)
        value = critic.apply(ts.params["critic"], privileged_n)
        if not uses_cost_critic(args):
            return value, jnp.zeros_like(value)
        return value, worst_cost_to_go(args) * cost_critic.apply(ts.params["cost_critic"],
                                                                 privileged_n)

    # Each state's values are computed once: V(s_t+1) of a step is V(s_t) of the next one, or,
    # where the episode ended, the fresh draw's, computed here for all draws.
    fresh_values = values_of(fresh.obs["privileged_state"])

    def step(carry, _):
        env_state, (value, cost_value), episode_return, episode_length, rng = carry
        rng, k_action, k_force = jax.random.split(rng, 3)
        obs_n = ts.obs_stats.normalise(env_state.obs["state"])
        privileged_n = ts.privileged_stats.normalise(env_state.obs["privileged_state"])
        mean, log_std = actor.apply(ts.params["actor"], obs_n)
        action = mean + jnp.exp(log_std) * jax.random.normal(k_action, mean.shape)
        force, d_sample, d_log_prob = disturbance_force(
            args, disturber_net, ts.disturber_params, privileged_n, ts.iteration, k_force)

        finished = batched_env.step(env_state, action, force)  # s_t+1, before any reset
        final_values = values_of(finished.obs["privileged_state"])
        next_value, next_cost_value = bootstrap_values(*final_values, finished.info["fell"],
                                                       worst_cost_to_go(args))
        # continue from s_t+1, or from a fresh draw where the episode ended
        restart = batched_env.select_fresh(finished, (fresh, fresh_values))
        next_state, next_values = tree_where(finished.done > 0, restart,
                                             (finished, final_values))

        transition = Transition(
            obs=env_state.obs["state"],
            privileged_obs=env_state.obs["privileged_state"],
            action=action,
            log_prob=gaussian_log_prob(action, mean, log_std),
            action_mean=mean,
            value=value,
            cost_value=cost_value,
            next_value=next_value,
            next_cost_value=next_cost_value,
            reward=finished.reward,
            cost=finished.info["cost"],
            done=finished.done,
            force_norm=jnp.linalg.norm(finished.info["disturbance"], axis=-1)
            / max(args.max_force, 1e-9),
            disturber_sample=d_sample,
            disturber_log_prob=d_log_prob,
        )
        episode_return = episode_return + finished.reward
        episode_length = episode_length + 1
        ended = (finished.done, episode_return, episode_length, finished.info["fell"],
                 finished.info["task_reward"], finished.metrics)
        episode_return = episode_return * (1.0 - finished.done)
        episode_length = episode_length * (1.0 - finished.done)
        return (next_state, next_values, episode_return, episode_length, rng), (transition, ended)

    carry = (ts.env_state, values_of(ts.env_state.obs["privileged_state"]), ts.episode_return,
             ts.episode_length, rng)
    (env_state, _, episode_return, episode_length, rng), (transitions, ended) = jax.lax.scan(
        step, carry, None, length=args.rollout_length)
    ts = ts.replace(env_state=env_state, episode_return=episode_return,
                    episode_length=episode_length, rng=rng)
    return ts, transitions, ended


# ---------------------------------------------------------------------------------------------
# Advantages: one GAE, used for the reward (A, targets of V) and for the cost (targets of V_cost)
# ---------------------------------------------------------------------------------------------


def gae(rewards, values, next_values, dones, gamma, gae_lambda):
    """Generalised advantage estimation over a rollout; all arrays (T, N).

    next_values[t] is the value of the step's own successor that the step bootstraps from
    (bootstrap_values: after a fall the absorbing state's, at a time-out the final state's).
    The recursion stops at every episode end. Returns (advantages, value targets).
    """
    deltas = rewards + gamma * next_values - values

    def backward(next_advantage, x):
        delta, done = x
        advantage = delta + gamma * gae_lambda * (1.0 - done) * next_advantage
        return advantage, advantage

    _, advantages = jax.lax.scan(backward, jnp.zeros_like(deltas[0]), (deltas, dones),
                                 reverse=True)
    return advantages, advantages + values


def normalise(x):
    """Zero mean, unit standard deviation over the rollout, as PPO does with its advantage."""
    return (x - x.mean()) / (x.std() + 1e-8)


# ---------------------------------------------------------------------------------------------
# Losses
# ---------------------------------------------------------------------------------------------


def clipped_surrogate(ratio, advantage, clip_coef):
    """E[min(r A, clip(r, 1 - eps, 1 + eps) A)], PPO's objective (to maximise)."""
    return jnp.mean(jnp.minimum(ratio * advantage,
                                jnp.clip(ratio, 1.0 - clip_coef, 1.0 + clip_coef) * advantage))


def hinf_term(eta, force_norm, cost, cost_value, next_cost_value):
    """h_t = eta ||d_t|| - C_t + V_cost(s_t) - V_cost(s_t+1): the per-step H-infinity
    constraint of Section 4.2 (the "flexible substitute", required > 0 on average). After a
    fall V_cost(s_t+1) is the absorbing maximum (bootstrap_values), so h_t is at its lowest."""
    return eta * force_norm - cost + cost_value - next_cost_value


def hinf_loss(ratio, h, clip_coef):
    """L_Hinf(pi) = E[eta ||d|| - C_pi + V_cost(s) - V_cost(s')], made a function of pi.

    The paper writes L_Hinf with C_pi, which depends on pi only through the actions taken, so
    as written it has no gradient. As PPO does for the advantage, the per-step h_t of the
    rollout is importance-weighted by ratio = pi(a|s) / pi_old(a|s) and clipped the same way.
    update() passes h_t normalised over the rollout (see there); the dual step of lambda uses
    the raw mean of h_t.
    """
    return clipped_surrogate(ratio, h, clip_coef)


def clipped_value_loss(value, old_value, target, clip_coef):
    clipped = old_value + jnp.clip(value - old_value, -clip_coef, clip_coef)
    return jnp.mean(jnp.maximum(jnp.square(value - target), jnp.square(clipped - target)))


def actor_critic_loss(params, batch, networks, ts_stats, lam, args):
    """-(L_PPO_actor + lambda L_Hinf) + value losses - entropy bonus, on one minibatch
    (Eq. 12: pi = argmax L_PPO_actor(pi) + lambda L_Hinf(pi))."""
    actor, critic, cost_critic, _ = networks
    obs_stats, privileged_stats = ts_stats
    obs_n = obs_stats.normalise(batch["obs"])
    privileged_n = privileged_stats.normalise(batch["privileged_obs"])
    mean, log_std = actor.apply(params["actor"], obs_n)
    log_prob = gaussian_log_prob(batch["action"], mean, log_std)
    ratio = jnp.exp(log_prob - batch["log_prob"])
    ppo_objective = clipped_surrogate(ratio, batch["advantage"], args.clip_coef)
    entropy = jnp.mean(gaussian_entropy(log_std))
    objective = ppo_objective
    metrics = {}
    if args.hinf_loss:
        l_hinf = hinf_loss(ratio, batch["h"], args.clip_coef)
        objective = ppo_objective + lam * l_hinf
        metrics.update(l_hinf_surrogate=l_hinf)

    value = critic.apply(params["critic"], privileged_n)
    value_loss = clipped_value_loss(value, batch["value"], batch["return"], args.clip_coef)
    cost_value_loss = 0.0
    if uses_cost_critic(args):  # in units of worst_cost_to_go, as the network predicts it
        scale = worst_cost_to_go(args)
        cost_value_loss = clipped_value_loss(
            cost_critic.apply(params["cost_critic"], privileged_n), batch["cost_value"] / scale,
            batch["cost_return"] / scale, args.clip_coef)
        metrics.update(cost_value_loss=cost_value_loss)
    loss = -objective + args.vf_coef * (value_loss + cost_value_loss) - args.ent_coef * entropy
    kl = jnp.mean(gaussian_kl(batch["action_mean"], batch["action_log_std"], mean, log_std))
    metrics.update(ppo_objective=ppo_objective, value_loss=value_loss, entropy=entropy, kl=kl,
                   clip_fraction=jnp.mean(jnp.abs(ratio - 1.0) > args.clip_coef))
    return loss, metrics


def disturber_advantage(tr: Transition, eta, args: Args):
    """The disturber's advantage for Eq. 8, maximise E[sum_t gamma_2^t (C_t - eta ||d_t||)]:
    GAE with gamma_2 over its reward C_t - eta ||d_t||, with V_cost as its value function (the
    paper's "value function of the disturber") and a fall's absorbing maximum cost
    (bootstrap_values).

    A push's effect on C arrives over many steps (a 100 N push on the standing Aliengo: C up
    0.03 after 1 step, 0.49 after 5, 1.02 after 10, a fall by step 25). The one-step advantage
    C_t - eta ||d_t|| of Eq. 10 sees the penalty at once and almost none of that cost, and
    taught the disturber to stop pushing; "one-step decision problem" (Section 4.1) describes d
    as a map from state to force, not its horizon.
    """
    advantage, _ = gae(tr.cost - eta * tr.force_norm, tr.cost_value, tr.next_cost_value,
                       tr.done, args.cost_gamma, args.gae_lambda)
    return advantage


def disturber_loss(disturber_params, batch, disturber_net, privileged_stats, args):
    """-L_disturber: the disturber's PPO-clip surrogate (Eq. 10's form, with the advantage of
    disturber_advantage)."""
    privileged_n = privileged_stats.normalise(batch["privileged_obs"])
    mean, log_std = disturber_net.apply(disturber_params, privileged_n)
    log_prob = gaussian_log_prob(batch["disturber_sample"], mean, log_std)
    ratio = jnp.exp(log_prob - batch["disturber_log_prob"])
    objective = clipped_surrogate(ratio, batch["disturber_advantage"], args.clip_coef)
    entropy = jnp.mean(gaussian_entropy(log_std))
    loss = -objective - args.disturber_ent_coef * entropy
    return loss, {"disturber_objective": objective, "disturber_entropy": entropy}


# ---------------------------------------------------------------------------------------------
# Update: epochs x minibatches, then the dual step for lambda and the eta average
# ---------------------------------------------------------------------------------------------


def adapt_learning_rate(learning_rate, kl, desired_kl):
    """The lab's adaptive-KL schedule: /1.5 when KL > 2 x target, x1.5 when KL < target / 2."""
    if not desired_kl > 0:
        return learning_rate
    learning_rate = jnp.where(kl > 2.0 * desired_kl, learning_rate / 1.5, learning_rate)
    learning_rate = jnp.where(kl < 0.5 * desired_kl, learning_rate * 1.5, learning_rate)
    return jnp.clip(learning_rate, 1e-5, 1e-2)


def dual_update(lam, mean_h, alpha, lambda_max):
    """lambda <- lambda - alpha L_Hinf (Algorithm 1), kept in [0, lambda_max]: dual gradient
    descent grows lambda while the constraint E[h] > 0 is violated and shrinks it while it
    holds. The bound keeps a long violation (E[h] < 0 for many iterations) from making the
    H-infinity term outweigh the task's advantage without limit."""
    return jnp.clip(lam - alpha * mean_h, 0.0, lambda_max)


def eta_update(eta, cost_sum, force_norm_sum, num_steps, min_mean_force_norm):
    """eta <- 0.9 eta + 0.1 sum(C) / sum(||d_old||) (Algorithm 1). Skipped when the mean
    ||d|| is below min_mean_force_norm (no disturbance to divide by). Returns (eta, skipped)."""
    skipped = force_norm_sum < min_mean_force_norm * num_steps
    ratio = cost_sum / jnp.maximum(force_norm_sum, 1e-9)
    return jnp.where(skipped, eta, 0.9 * eta + 0.1 * ratio), skipped


def training_batch(args: Args, tr: Transition, eta):
    """Algorithm 1's "compute advantage estimation", for the reward (A, V's targets), the cost
    (V_cost's targets), the H-infinity term h_t and the disturber's return. Returns (the
    update's per-transition arrays, (T, N, ...) each; raw h_t, whose mean drives lambda)."""
    advantages, returns = gae(tr.reward, tr.value, tr.next_value, tr.done, args.gamma,
                              args.gae_lambda)
    batch = {
        "obs": tr.obs, "privileged_obs": tr.privileged_obs, "action": tr.action,
        "log_prob": tr.log_prob, "action_mean": tr.action_mean, "value": tr.value,
        "return": returns, "advantage": normalise(advantages),
    }
    if uses_cost_critic(args):
        _, cost_returns = gae(tr.cost, tr.cost_value, tr.next_cost_value, tr.done,
                              args.cost_gamma, args.gae_lambda)
        batch.update(cost_value=tr.cost_value, cost_return=cost_returns)
    h = jnp.zeros_like(tr.cost)
    if args.hinf_loss:
        h = hinf_term(eta, tr.force_norm, tr.cost, tr.cost_value, tr.next_cost_value)
        # The actor's gradient sees h_t as it sees the advantage, normalised over the rollout,
        # so lambda weighs the constraint against the task on one scale. Raw h_t is not
        # centred (its mean is near eta ||d|| - C, about -0.7 early: for the actor's gradient a
        # constant only adds noise, as a missing baseline does) and its scale follows C,
        # V_cost and the falls' absorbing cost, so lambda * h_t could outweigh the normalised
        # PPO advantage by orders of magnitude. The dual step keeps the raw mean.
        batch["h"] = normalise(h)
    if args.disturber == "learned":
        batch.update(disturber_sample=tr.disturber_sample,
                     disturber_log_prob=tr.disturber_log_prob,
                     disturber_advantage=normalise(disturber_advantage(tr, eta, args)))
    return batch, h


def update(args, networks, optimiser, disturber_optimiser, ts: TrainState, tr: Transition):
    """PPO on the actor and critics, PPO on the disturber, then lambda and eta."""
    _, _, _, disturber_net = networks
    batch, h = training_batch(args, tr, ts.eta)
    # the actor's log std is state-independent: pi_old's is the parameter before the update
    batch["action_log_std"] = jnp.broadcast_to(
        ts.params["actor"]["params"]["log_std"], batch["action"].shape)
    stats = (ts.obs_stats, ts.privileged_stats)
    steps_per_minibatch = args.rollout_length // args.num_minibatches

    def minibatch_step(carry, minibatch):
        params, opt_state, d_params, d_opt_state, learning_rate = carry
        grads, metrics = jax.grad(actor_critic_loss, has_aux=True)(
            params, minibatch, networks, stats, ts.lam, args)
        grads, grad_norms = clip_each_network(grads, args.max_grad_norm)
        metrics.update({f"grad_norm/{name}": norm for name, norm in grad_norms.items()})
        learning_rate = adapt_learning_rate(learning_rate, metrics["kl"], args.desired_kl)
        opt_state.hyperparams["learning_rate"] = learning_rate
        updates, opt_state = optimiser.update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
        if args.disturber == "learned":
            d_grads, d_metrics = jax.grad(disturber_loss, has_aux=True)(
                d_params, minibatch, disturber_net, ts.privileged_stats, args)
            d_grads, d_norm = clip_grad_norm(d_grads, args.max_grad_norm)
            d_updates, d_opt_state = disturber_optimiser.update(d_grads, d_opt_state, d_params)
            d_params = optax.apply_updates(d_params, d_updates)
            metrics.update(d_metrics, **{"grad_norm/disturber": d_norm})
        return (params, opt_state, d_params, d_opt_state, learning_rate), metrics

    def epoch(carry, rng):
        # Each env's T steps in a random order of its own, cut into M slices of T / M steps; a
        # minibatch holds one slice of every env (N x T / M transitions). Shuffling along time
        # only keeps the env axis in place, so with the envs split over devices every device
        # shuffles its own envs, without communication and as on one device.
        time_order = jax.vmap(jax.random.permutation, in_axes=(0, None), out_axes=1)(
            jax.random.split(rng, args.num_envs), args.rollout_length)  # (T, N)
        env_index = jnp.arange(args.num_envs)  # (N,)

        def minibatches_of(x):  # (T, N, ...) -> (M, N x T / M, ...), rows env-major
            x = x[time_order, env_index].reshape(
                (args.num_minibatches, steps_per_minibatch) + x.shape[1:])
            # flat rows feed the networks' matmuls ~10% faster than (T / M, N) on a CPU; env-major,
            # each device's rows stay one block
            return jnp.swapaxes(x, 1, 2).reshape((args.num_minibatches, -1) + x.shape[3:])

        return jax.lax.scan(minibatch_step, carry, jax.tree.map(minibatches_of, batch))

    rng, epoch_rng = jax.random.split(ts.rng)
    carry = (ts.params, ts.opt_state, ts.disturber_params, ts.disturber_opt_state,
             ts.learning_rate)
    carry, metrics = jax.lax.scan(epoch, carry, jax.random.split(epoch_rng, args.update_epochs))
    params, opt_state, d_params, d_opt_state, learning_rate = carry
    metrics = jax.tree.map(jnp.mean, metrics)

    # --- Algorithm 1, last lines: lambda's dual step and the eta average
    mean_h = jnp.mean(h)
    lam = dual_update(ts.lam, mean_h, args.alpha, args.lambda_max) if args.hinf_loss else ts.lam
    eta, eta_skipped = eta_update(ts.eta, jnp.sum(tr.cost), jnp.sum(tr.force_norm),
                                  tr.cost.size, args.eta_min_force_norm)
    if args.fixed_eta:
        eta, eta_skipped = ts.eta, jnp.array(True)
    metrics.update(l_hinf=mean_h, eta_update_skipped=eta_skipped.astype(jnp.float32),
                   value_mean=jnp.mean(tr.value))

    ts = ts.replace(params=params, opt_state=opt_state, disturber_params=d_params,
                    disturber_opt_state=d_opt_state, learning_rate=learning_rate, lam=lam,
                    eta=eta, rng=rng,
                    obs_stats=ts.obs_stats.update(tr.obs),
                    privileged_stats=ts.privileged_stats.update(tr.privileged_obs))
    return ts, metrics


# ---------------------------------------------------------------------------------------------
# Devices: data parallel. The train step is written for the whole batch of environments; the
# env axis is split over a mesh of devices and XLA partitions the program (every mean over the
# batch - gradients, normalisers, advantages, eta, lambda - becomes an all-reduce). Parameters
# are replicated, so every device holds the same values after every update.
# ---------------------------------------------------------------------------------------------


def connect_processes(args: Args):
    """Multi-host: join the other processes (one per host) before any other JAX call."""
    address = args.coordinator_address or os.environ.get("JAX_COORDINATOR_ADDRESS")
    if address is None:
        return
    num_processes = args.num_processes or int(os.environ.get("JAX_NUM_PROCESSES", "0"))
    process_id = args.process_id if args.process_id is not None else int(
        os.environ.get("JAX_PROCESS_ID", "-1"))
    if num_processes < 1 or not 0 <= process_id < num_processes:
        raise UserError("--coordinator-address needs --num-processes >= 1 and --process-id in "
                        f"[0, num_processes), got {num_processes} and {process_id}")
    jax.distributed.initialize(coordinator_address=address, num_processes=num_processes,
                               process_id=process_id)


def make_mesh(args: Args) -> Mesh:
    """The first --num-devices devices (all by default) as one "envs" axis."""
    devices = jax.devices()  # every process's devices, in the same order on all of them
    count = args.num_devices or len(devices)
    if count > len(devices):
        raise UserError(f"--num-devices: {count} requested, {len(devices)} available")
    if args.num_envs % count:
        raise UserError(f"--num-envs: {args.num_envs} does not split over {count} devices")
    if args.impl == "warp" and count > 1:  # Warp's shared contact buffer has no env axis
        raise UserError(f"--impl warp: runs on one device for now ({count} requested); "
                        "add --num-devices 1")
    return Mesh(np.array(devices[:count]), ("envs",))


def train_state_sharding(ts_shapes, mesh: Mesh):
    """Per-env arrays (env_state, the episode sums) split on their first axis; all the rest
    (networks, optimisers, normalisers, eta, lambda, rng) replicated."""
    split = NamedSharding(mesh, PartitionSpec("envs"))
    replicated = NamedSharding(mesh, PartitionSpec())
    sharding = jax.tree.map(lambda _: replicated, ts_shapes)
    per_env = ("env_state", "episode_return", "episode_length")
    return sharding.replace(**{name: jax.tree.map(lambda _: split, getattr(ts_shapes, name))
                               for name in per_env})


def to_devices(tree, sharding):
    """Host arrays -> arrays laid out by sharding (each process builds only its own shards)."""
    def put(x, s):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, s, lambda index: x[index])
    return jax.tree.map(put, tree, sharding)


def to_host(tree):
    """Arrays -> numpy, whole (with several processes, gathered from all of them)."""
    if jax.process_count() > 1:
        return multihost_utils.process_allgather(tree, tiled=True)
    return jax.device_get(tree)


# ---------------------------------------------------------------------------------------------
# Train step: rollout + advantages + update, jitted once
# ---------------------------------------------------------------------------------------------


def push_and_noise(disturber_sample, log_std, max_force):
    """(deliberate push, exploration noise), N: the root mean square norm of the disturber's
    mean force over a rollout (from E||sample||^2 = ||mean||^2 + sum sigma^2, the norm clip
    ignored) and its Gaussian's std. force_N mixes the two: at the start it is almost all noise
    (std 0.2 of the max force, about 32 N in norm), which PPO then shrinks as it learns where to
    push."""
    sigma2 = jnp.sum(jnp.exp(2.0 * log_std))
    mean_square = jnp.mean(jnp.sum(jnp.square(disturber_sample), axis=-1))
    return (jnp.sqrt(jnp.maximum(0.0, mean_square - sigma2)) * max_force,
            jnp.mean(jnp.exp(log_std)) * max_force)


def make_train_step(args, batched_env, networks, optimiser, disturber_optimiser, sharding):
    def train_step(ts: TrainState):
        ts, transitions, ended = rollout(args, batched_env, networks, ts)
        rollout_log_std = ts.disturber_params["params"]["log_std"]  # d_old's
        ts, metrics = update(args, networks, optimiser, disturber_optimiser, ts, transitions)
        done, episode_return, episode_length, fell, task_reward, reward_terms = ended
        episodes = jnp.sum(done)

        def per_episode(x):  # mean over the episodes that ended in this rollout, else NaN
            return jnp.where(episodes > 0, jnp.sum(x * done) / jnp.maximum(episodes, 1.0), jnp.nan)

        finite = jnp.array(True)  # the networks, eta, lambda and the losses
        for leaf in jax.tree.leaves((ts.params, ts.disturber_params, ts.eta, ts.lam,
                                     metrics["value_loss"], metrics.get("cost_value_loss", 0.0))):
            finite &= jnp.all(jnp.isfinite(leaf))
        metrics.update(
            episodes=episodes,
            episode_return=per_episode(episode_return),
            episode_length_s=per_episode(episode_length) * batched_env.env.dt,
            fall_fraction=per_episode(fell),
            reward=jnp.mean(transitions.reward),
            task_reward=jnp.mean(task_reward),
            cost=jnp.mean(transitions.cost),
            force_N=jnp.mean(transitions.force_norm) * args.max_force,
            eta=ts.eta,
            lam=ts.lam,
            learning_rate=ts.learning_rate,
            terrain_level=jnp.mean(ts.env_state.info["terrain_level"].astype(jnp.float32)),
            finite=finite,
        )
        if args.disturber == "learned":
            metrics["push_N"], metrics["push_noise_N"] = push_and_noise(
                transitions.disturber_sample, rollout_log_std, args.max_force)
        # each Table 2 term's mean contribution per step (scale x dt x term)
        metrics.update({f"reward_terms/{name}": jnp.mean(value)
                        for name, value in reward_terms.items()})
        return ts.replace(iteration=ts.iteration + 1), metrics

    replicated = NamedSharding(jax.tree.leaves(sharding)[0].mesh, PartitionSpec())
    return jax.jit(train_step, out_shardings=(sharding, replicated), donate_argnums=0)


def make_training(args: Args):
    """The env, its batched wrapper, the four networks and the two optimisers of a run."""
    env = AliengoEnv(AliengoConfig(terrain=args.terrain, terrain_difficulty=args.terrain_difficulty,
                                   max_force=args.max_force,
                                   episode_length_s=args.episode_length_s, impl=args.impl,
                                   naconmax=legged.WARP_CONTACTS_PER_ENV * args.num_envs))
    batched_env = BatchedEnv(env, args.num_envs)
    networks = make_networks(args, env)
    optimiser = make_optimiser()(learning_rate=args.learning_rate)
    disturber_optimiser = make_optimiser()(learning_rate=args.disturber_learning_rate)
    return env, batched_env, networks, optimiser, disturber_optimiser


def init_train_state(args, batched_env, networks, optimiser, disturber_optimiser, mesh):
    """The initial state, laid out over the mesh, and that layout (train_state_sharding)."""
    def init() -> TrainState:
        actor, critic, cost_critic, disturber_net = networks
        sizes = batched_env.env.observation_size
        obs_size, privileged_size = sizes["state"][0], sizes["privileged_state"][0]
        rng = jax.random.PRNGKey(args.seed)
        rng, k_env, k_actor, k_critic, k_cost, k_dist = jax.random.split(rng, 6)
        k_env, k_clock = jax.random.split(k_env)
        params = {
            "actor": actor.init(k_actor, jnp.zeros((1, obs_size))),
            "critic": critic.init(k_critic, jnp.zeros((1, privileged_size))),
            "cost_critic": cost_critic.init(k_cost, jnp.zeros((1, privileged_size))),
        }
        disturber_params = disturber_net.init(k_dist, jnp.zeros((1, privileged_size)))
        return TrainState(
            params=params,
            opt_state=optimiser.init(params),
            disturber_params=disturber_params,
            disturber_opt_state=disturber_optimiser.init(disturber_params),
            obs_stats=RunningStats.create(obs_size),
            privileged_stats=RunningStats.create(privileged_size),
            eta=jnp.float32(args.eta),
            lam=jnp.float32(args.lambda_init),
            learning_rate=jnp.float32(args.learning_rate),
            # each env's first episode at a random point of its clock, as legged_gym starts
            env_state=legged.spread_episode_starts(batched_env.reset(k_env), k_clock,
                                                   batched_env.env.episode_steps),
            episode_return=jnp.zeros(args.num_envs),
            episode_length=jnp.zeros(args.num_envs),
            iteration=jnp.int32(0),
            rng=rng,
        )

    sharding = train_state_sharding(jax.eval_shape(init), mesh)
    return jax.jit(init, out_shardings=sharding)(), sharding


# ---------------------------------------------------------------------------------------------
# Logging and checkpoints
# ---------------------------------------------------------------------------------------------


def show(value, spec: str) -> str:
    """value in format spec, or "-" in the same width where nothing was measured (None)."""
    return format(value, spec) if value is not None else "-".center(len(format(0.0, spec)))


class Logger:
    """One line to stdout every log_every iterations, every iteration to
    runs/{run_name}/metrics.jsonl, and to wandb with --track."""

    def __init__(self, args: Args, run_dir: str, write: bool = True):
        self.args = args
        self.file = open(os.path.join(run_dir, "metrics.jsonl") if write else os.devnull, "a")
        self.write = write
        self.wandb = None
        if args.track and write:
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
        if self.write and (iteration % self.args.log_every == 0
                           or iteration == self.args.iterations):
            def v(key, spec):
                return show(metrics.get(key), spec)

            print(f"it {iteration:5d} | steps {metrics['env_steps']:>10,d} | "
                  f"{v('steps_per_s', '7,.0f')} sps | return {v('episode_return', '6.2f')} | "
                  f"task {v('task_reward', '.3f')} | cost {v('cost', '.3f')} | |d| "
                  f"{v('force_N', '5.1f')} N (push {v('push_N', '4.1f')}) | eta {v('eta', '.3f')}"
                  f" | lambda {v('lam', '.3f')} | "
                  f"L_Hinf {v('l_hinf', '+.3f')} | kl {v('kl', '.4f')} | level "
                  f"{v('terrain_level', '.2f')}", flush=True)

    def close(self):
        self.file.close()
        if self.wandb is not None:
            self.wandb.finish()


def flatten_with_names(tree) -> dict:
    return {jax.tree_util.keystr(path): np.asarray(leaf)
            for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]}


def write_npz(path: str, arrays: dict):
    """Plain arrays in one .npz (no pickle), written to a temporary file and then renamed, so
    that a run killed while saving keeps its previous file."""
    tmp = path + ".tmp.npz"
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def read_npz(path: str) -> dict:
    if not os.path.isfile(path):
        raise UserError(f"--resume: no checkpoint at {path}")
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except Exception:  # a truncated or foreign file
        raise UserError(f"--resume: {path} is not a checkpoint written by this script") from None


def save_checkpoint(path: str, ts: TrainState, args: Args):
    """Everything needed to resume, with the run's arguments as a JSON string."""
    arrays = flatten_with_names(to_host(ts))
    arrays["__args__"] = np.array(json.dumps(dataclasses.asdict(args)))
    if jax.process_index() == 0:
        write_npz(path, arrays)


def save_policy(path: str, ts: TrainState, args: Args, env: AliengoEnv):
    """Policy-only file for evaluation and export: actor weights, the actor observation's
    normaliser, and what a user needs to run it (JSON in "__meta__")."""
    actor_params, obs_stats = to_host((ts.params["actor"], ts.obs_stats))
    arrays = {f"actor{k}": v for k, v in flatten_with_names(actor_params).items()}
    arrays["obs_mean"] = np.asarray(obs_stats.mean)
    arrays["obs_var"] = np.asarray(obs_stats.var)
    meta = {
        "script": os.path.basename(__file__), "robot": "aliengo", "iteration": int(ts.iteration),
        "actor_hidden": list(args.actor_hidden), "activation": "elu",
        "obs_size": int(env.observation_size["state"][0]), "action_size": env.action_size,
        "history_length": env.config.history_length, "action_scale": env.config.action_scale,
        "control_dt": env.dt, "normaliser_clip": 10.0,
        "variant": args.variant, "disturber": args.disturber, "hinf_loss": args.hinf_loss,
    }
    arrays["__meta__"] = np.array(json.dumps(meta))
    if jax.process_index() == 0:
        write_npz(path, arrays)


def load_checkpoint(path: str, template: TrainState) -> TrainState:
    """The template's leaves from a checkpoint as numpy arrays, every name and shape checked."""
    stored = read_npz(path)
    paths, treedef = jax.tree_util.tree_flatten_with_path(template)
    leaves = []
    for key_path, leaf in paths:
        name = jax.tree_util.keystr(key_path)
        if name not in stored or stored[name].shape != np.shape(leaf):
            raise UserError(f"--resume: {path} does not match this run's configuration "
                            f"(entry {name!r} missing or of another shape)")
        leaves.append(np.asarray(stored[name], dtype=leaf.dtype))
    return jax.tree_util.tree_unflatten(treedef, leaves)


def read_checkpoint_args(path: str) -> Args:
    stored = read_npz(path)
    try:
        args = json.loads(str(stored["__args__"]))
        args["actor_hidden"] = tuple(args["actor_hidden"])
        args["critic_hidden"] = tuple(args["critic_hidden"])
        return Args(**args)
    except Exception:
        raise UserError(f"--resume: {path} is not a checkpoint written by this script") from None


# ---------------------------------------------------------------------------------------------
# main
# ---------------------------------------------------------------------------------------------


def to_python(metrics: dict) -> dict:
    out = {}
    for key, value in metrics.items():
        value = float(value)
        out[key] = value if math.isfinite(value) else None
    return out


def main(args: Args) -> dict:
    """Trains; returns the last iteration's metrics. Raises UserError for bad input."""
    if args.resume:  # the checkpoint's run, continued longer or on other devices if asked
        this_run = {name: getattr(args, name) for name in (
            "resume", "iterations", "num_devices", "coordinator_address", "num_processes",
            "process_id")}
        args = dataclasses.replace(read_checkpoint_args(args.resume), **this_run)
    args = validate(args)
    connect_processes(args)
    mesh = make_mesh(args)
    main_process = jax.process_index() == 0  # the one that prints and writes files
    report = print if main_process else (lambda *_, **__: None)
    run_dir = os.path.join("runs", args.run_name)
    if main_process:
        os.makedirs(run_dir, exist_ok=True)
        with open(os.path.join(run_dir, "args.json"), "w") as f:
            json.dump(dataclasses.asdict(args), f, indent=2)

    env, batched_env, networks, optimiser, disturber_optimiser = make_training(args)
    ts, sharding = init_train_state(args, batched_env, networks, optimiser,
                                    disturber_optimiser, mesh)
    if args.resume:
        ts = to_devices(load_checkpoint(args.resume, ts), sharding)
        report(f"resumed from {args.resume} at iteration {int(ts.iteration)}", flush=True)
    train_step = make_train_step(args, batched_env, networks, optimiser, disturber_optimiser,
                                 sharding)

    checkpoint_path = os.path.join(run_dir, "checkpoint.npz")
    policy_path = os.path.join(run_dir, "policy.npz")
    stop = {"signal": None}

    def save(ts):
        save_checkpoint(checkpoint_path, ts, args)
        save_policy(policy_path, ts, args, env)

    def request_stop(signum, _frame):
        # finish the running iteration, then save; a second Ctrl-C aborts at once
        stop["signal"] = signum
        signal.signal(signal.SIGINT, signal.default_int_handler)
        report(f"signal {signum}: saving after this iteration", flush=True)

    def stop_requested():  # a signal to any process stops all of them after the same iteration
        requested = stop["signal"] is not None
        if jax.process_count() > 1:
            requested = bool(np.any(multihost_utils.process_allgather(np.array(requested))))
        return requested

    previous_handlers = {sig: signal.signal(sig, request_stop)
                         for sig in (signal.SIGTERM, signal.SIGINT)}
    logger = Logger(args, run_dir, write=main_process)
    report(f"run {args.run_name}: disturber={args.disturber} hinf_loss={args.hinf_loss} "
           f"num_envs={args.num_envs} rollout={args.rollout_length} devices={mesh.size} "
           f"processes={jax.process_count()} -> {run_dir}", flush=True)
    steps_per_iteration = args.num_envs * args.rollout_length
    metrics = {}
    start_iteration = int(ts.iteration)
    stopped = False
    try:
        while int(ts.iteration) < args.iterations and not (stopped := stop_requested()):
            started = time.time()
            ts, device_metrics = train_step(ts)
            metrics = to_python(jax.device_get(device_metrics))
            iteration = int(ts.iteration)
            if not metrics.pop("finite"):
                raise FloatingPointError(
                    f"NaN or inf in losses or parameters at iteration {iteration}; stopping. "
                    f"The last good checkpoint is {checkpoint_path} (if one was written).")
            elapsed = time.time() - started
            metrics.update(env_steps=iteration * steps_per_iteration,
                           steps_per_s=steps_per_iteration / elapsed, iteration_s=elapsed)
            if iteration == start_iteration + 1:
                report(f"first iteration (compile + run) took {elapsed:.1f} s", flush=True)
            logger.log(iteration, metrics)
            if iteration % args.save_every == 0 or iteration == args.iterations:
                save(ts)
    finally:
        for sig, handler in previous_handlers.items():
            signal.signal(sig, handler)
        logger.close()
    if stopped:
        save(ts)
        report(f"stopped by signal {stop['signal']} at iteration {int(ts.iteration)}; "
               f"checkpoint saved to {checkpoint_path}", flush=True)
    else:
        report(f"done: {int(ts.iteration)} iterations; checkpoint {checkpoint_path}, "
               f"policy {policy_path}", flush=True)
    if metrics:
        report(f"last iteration: task reward {show(metrics['task_reward'], '.3f')}, cost "
               f"{show(metrics['cost'], '.3f')}, mean force {show(metrics['force_N'], '.1f')} N, "
               f"eta {show(metrics['eta'], '.3f')}, lambda {show(metrics['lam'], '.3f')}",
               flush=True)
    return metrics


def cli() -> int:
    import tyro

    args = tyro.cli(Args)
    try:
        main(args)
    except UserError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except FloatingPointError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(cli())
