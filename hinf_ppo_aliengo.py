"""H-infinity PPO for Unitree Aliengo locomotion with a learnable disturber.

Trains a velocity-tracking policy with PPO while a disturber network pushes the robot's trunk,
as in *Learning H-Infinity Locomotion Control* (Long et al., CoRL 2024), Section 4 and
Algorithm 1. The disturber maximises the cost it causes minus eta times its force; the actor
maximises the PPO objective plus lambda times the H-infinity constraint term
L_Hinf = E[eta ||d|| - C + V_cost(s) - V_cost(s')], and lambda follows dual gradient descent.
The actor's estimate of that term uses the cost's GAE in place of its one-step difference
(--hinf-gae-lambda; 0 is the paper's literal term): docs/paper-readings.md, item 6.

    python hinf_ppo_aliengo.py --eta 1.0                       # the paper's method ("ours")
    python hinf_ppo_aliengo.py --variant baseline              # curriculum forces, no H-inf
    python hinf_ppo_aliengo.py --terrain flat --num-envs 512 --rollout-length 24 \
        --iterations 500 --final-action-std 0.2                # the CPU recipe (README.md)

Algorithm 1, line by line, is `train_step`; each line's function, in file order:

    roll out pi_old and d_old, store (s, a, d, R, C, s')  rollout, disturbance_force
    compute advantage estimation (R, C, h_t, d)           training_batch: gae, hinf_term
    pi <- argmax L_PPO + lambda L_Hinf; fit V, V_cost     ppo_update: actor_critic_loss
    d <- argmax L_disturber (PPO on C - eta ||d||)        ppo_update: disturber_loss
    lambda <- lambda - alpha L_Hinf                       dual_update
    eta <- 0.9 eta + 0.1 sum C / sum ||d_old||            eta_update

Before them come Args, the env wrapper and the networks; after them logging, setup and `main`
(devices, files, signals and flag checks are run_utils.py's). docs/design.md: the choices, their
measurements, the equations' map to the code; docs/reference.md: outputs and metric names.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from typing import NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import linen as nn
from flax import struct

import run_utils
from envs import AliengoConfig, AliengoEnv, aliengo, disturbance, legged, terrain
from envs.aliengo import R_TASK_MAX
from envs.policy import RunningStats
from run_utils import UserError, check_bounds, show

# === Args ====================================================================================
VARIANTS = {  # the paper's four training settings (Section 5), as (disturber, hinf_loss)
    "ours": ("learned", True),
    "ours-no-hinf": ("learned", False),
    "ours-no-disturber": ("curriculum", True),
    "baseline": ("curriculum", False),
}
VARIANT_FIELDS = ("disturber", "hinf_loss")  # what --variant sets
DISTURBERS = ("learned", "curriculum", "uniform", "none")


@dataclasses.dataclass
class Args:
    # --- experiment
    exp_name: str = "hinf_ppo_aliengo"  # name of this experiment (the first part of the run name)
    seed: int = 1  # seed of the whole run: networks, environments, disturbances
    run_name: Optional[str] = None  # runs/ folder; default {exp_name}__{variant}__{seed}__{time}
    track: bool = False  # log to Weights & Biases (needs network and an API key)
    wandb_project_name: str = "hinf-loco"  # the wandb project
    wandb_entity: Optional[str] = None  # the wandb entity (team or user)
    log_every: int = 1  # print one progress line every this many iterations
    save_every: int = 100  # write a checkpoint every this many iterations (and always at the end)
    resume: Optional[str] = None
    """checkpoint (.npz) to continue from, in its folder, with its run's flags; only --iterations
    and the logging, saving and device flags may change"""
    start_over: bool = False  # reuse runs/{run_name}, moving an earlier run aside (.old-*)

    # --- environment
    terrain: str = "curriculum"
    """floor of the training env: curriculum (the paper's map of slopes, stairs and discrete
    fields, levels following each robot's progress) | flat | one tile type at --terrain-difficulty
    (slope_up, slope_down, rough_slope_up, rough_slope_down, stairs_up, stairs_down, discrete)"""
    terrain_difficulty: float = 0.5  # difficulty in [0, 1] of a single-tile-type terrain
    num_envs: int = 4096  # parallel environments (the paper: 4096)
    episode_length_s: float = 20.0  # episode time-out, s
    impl: str = "jax"  # MJX implementation: jax | warp (NVIDIA GPUs; requirements-warp.txt)

    # --- devices (data parallel: the environments split over devices, parameters replicated)
    num_devices: int = 0  # devices to split the environments over; 0 = all, of every process
    coordinator_address: Optional[str] = None
    """multi-host: process 0's host:port (or $JAX_COORDINATOR_ADDRESS)"""
    num_processes: Optional[int] = None  # multi-host: processes, one per host ($JAX_NUM_PROCESSES)
    process_id: Optional[int] = None  # multi-host: this process's index, 0 the coordinator's

    # --- PPO (the lab's locomotion defaults)
    rollout_length: int = 100  # control steps per environment per iteration (the paper: 100)
    iterations: int = 5000  # training iterations, each a rollout and an update ("5000 epochs")
    update_epochs: int = 5  # passes over each rollout
    num_minibatches: int = 4  # minibatches per pass
    learning_rate: float = 1e-3  # initial learning rate of the actor and both critics
    desired_kl: float = 0.01  # target KL per minibatch of the adaptive learning rate; 0: fixed
    gamma: float = 0.99  # discount of the reward
    gae_lambda: float = 0.95  # GAE lambda (for reward and cost alike)
    clip_coef: float = 0.2  # PPO clip range, also of the value, H-infinity and disturber terms
    ent_coef: float = 0.01  # entropy bonus of the actor
    vf_coef: float = 1.0  # weight of the value losses (V and V_cost)
    max_grad_norm: float = 1.0  # gradient-norm clip, applied to each network on its own
    init_action_std: float = 0.5  # initial std of pi; rsl_rl's 1.0 saturates the motors
    final_action_std: Optional[float] = None
    """cap on the learned std, falling log-linearly from --init-action-std to this over
    --action-std-schedule (docs/design.md, "Action noise schedule"); None: no cap"""
    action_std_schedule: Optional[tuple[int, int]] = None
    """(first, last) iteration of the cap's fall; default (50%, 70%) of --iterations at the
    run's start (kept on --resume)"""
    actor_hidden: tuple[int, ...] = (512, 256, 128)  # hidden layers of the actor (ELU)
    critic_hidden: tuple[int, ...] = (512, 256, 128)  # hidden layers of V, V_cost and d (ELU)
    velocity_estimator: bool = True  # feed the actor HIMLoco's estimate of its base velocity
    estimator_hidden: tuple[int, ...] = (256, 128)  # hidden layers of the velocity estimator
    estimator_coef: float = 1.0  # weight of the estimator's mean squared error in the loss
    estimator_learning_rate: float = 1e-3  # the estimator's own fixed Adam rate, as HIMLoco's
    estimator_sees_command: bool = True  # the estimator reads the commands too (off: zeroed)

    # --- disturber and H-infinity
    variant: Optional[str] = None  # ours | ours-no-hinf | ours-no-disturber | baseline (Section 5)
    disturber: str = "learned"  # learned | curriculum (its bound 0 -> max force) | uniform | none
    hinf_loss: bool = True  # add lambda * L_Hinf to the actor objective and train V_cost
    max_force: float = 100.0  # force bound, N, of the learned, curriculum and uniform disturbers
    force_curriculum_iterations: Optional[int] = None
    """--disturber curriculum: iterations over which the bound grows to --max-force; default
    --iterations at the run's start (kept on --resume)"""
    eta: float = 1.0  # initial eta, cost per unit ||d|| = force / max force (docs/design.md)
    fixed_eta: bool = False  # hold eta at --eta (Eq. 7's problem "for a given eta")
    lambda_init: float = 1.0  # initial Lagrange multiplier lambda of the H-infinity constraint
    lambda_max: float = 10.0  # upper bound of lambda: dual descent keeps it in [0, lambda_max]
    alpha: float = 0.05  # step size of lambda's dual gradient descent
    hinf_gae_lambda: float = 0.95
    """GAE lambda of the cost in the actor's H-infinity term, so that V_cost's error mostly
    cancels; 0: the paper's one-step h_t, which lambda's step always uses"""
    cost_gamma: float = 0.99  # gamma_2 of the paper: discount of the cost (V_cost, Eq. 8)
    cost_critic_learning_rate: Optional[float] = 1e-3
    """V_cost's own fixed Adam step size, so its early error shrinks fast; None: the actor's
    KL-adapted rate, as V has (docs/paper-readings.md, 6)"""
    disturber_learning_rate: float = 1e-3  # learning rate of the disturber
    disturber_init_std: float = 0.2  # initial std of the disturber, in units of max force
    disturber_ent_coef: float = 0.0  # entropy bonus of the disturber
    eta_min_force_norm: float = 0.05
    """no eta update when a rollout's mean ||d|| is below this, as sum C / sum ||d|| then
    measures cost the pushes did not cause (docs/paper-readings.md, 5)"""


def validate(args: Args) -> Args:
    """Resolve --variant and turn every bad flag or combination into one readable error."""
    if args.variant is not None:
        run_utils.check_variant(args, VARIANTS, VARIANT_FIELDS)
    run_utils.check_training_flags(args, DISTURBERS)
    run_utils.check_choice(args.terrain, terrain.TERRAIN_NAMES, "terrain", "terrain")
    run_utils.check_choice(args.impl, legged.IMPLS, "impl", "MJX implementation")
    check_bounds(args, ("estimator_coef",), 0.0)
    check_bounds(args, ("terrain_difficulty",), 0.0, 1.0)
    check_bounds(args, ("estimator_learning_rate", "final_action_std"), 0.0, low_open=True)
    run_utils.check_layers(args, ("actor_hidden", "critic_hidden", "estimator_hidden"))
    run_utils.check_schedule_flags(args, action_std=True)
    if args.impl == "warp":
        run_utils.check_warp(args.terrain)
    run_utils.check_episode_length(args, "episode_length_s", AliengoConfig().dt)
    run_utils.check_training_names(args)
    return args


# === Environment wrapper: batching, auto-reset, the disturbance field =========================
def tree_where(mask, on_true, on_false):
    """Per-environment select between two batched pytrees; mask (num_envs,). Leaves without
    the env axis (MuJoCo Warp's shared contact buffer, empty arrays) are on_false's."""
    def select(a, b):
        if a.ndim == 0 or a.shape[0] != mask.shape[0]:
            return b
        return jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - 1)), a, b)
    return jax.tree.map(select, on_true, on_false)


class BatchedEnv:
    """num_envs copies of the env stepped together. An ended episode restarts from a pool of
    reset states drawn once per rollout, as a reset at every step costs a physics step
    (AliengoEnv.reset_pool, restart_states; docs/design.md, "Resets")."""

    def __init__(self, env: AliengoEnv, num_envs: int):
        self.env = env
        self.num_envs = num_envs

    def reset(self, rng):
        return jax.vmap(self.env.reset)(jax.random.split(rng, self.num_envs))

    def step(self, state, action, force):
        """The stepped state, before any reset; force (num_envs, 3) N, world frame, norm-clipped."""
        state = state.replace(info={**state.info, "disturbance": force})
        return jax.vmap(self.env.step)(state, action)


# === Networks: actor pi, critic V, cost critic V_cost, disturber d, velocity estimator =========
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


ESTIMATE_SIZE = 3  # the estimator's output: base-frame linear velocity x OBS_SCALES["lin_vel"]
LIN_VEL = aliengo.privileged_slice("lin_vel")  # its target in the privileged observation
PRIVILEGED_SIZE = sum(size for _, size in aliengo.PRIVILEGED_LAYOUT)


class Networks(NamedTuple):
    actor: GaussianPolicy  # pi(a|s), on the actor observation (and the velocity estimate)
    critic: ValueFunction  # V(s), on the privileged observation
    cost_critic: ValueFunction  # V_cost(s), in units of worst_cost_to_go
    disturber: GaussianPolicy  # d(s), a force in units of max force
    estimator: Optional[MLP]  # base linear velocity from the actor observation, or None
    estimator_mask: Optional[np.ndarray] = None  # (obs,) 0 at the entries it may not read


def make_networks(args: Args, env: AliengoEnv) -> Networks:
    return Networks(actor=GaussianPolicy(args.actor_hidden, env.action_size, args.init_action_std),
                    critic=ValueFunction(args.critic_hidden),
                    cost_critic=ValueFunction(args.critic_hidden),
                    disturber=GaussianPolicy(args.critic_hidden, 3, args.disturber_init_std),
                    estimator=(MLP(args.estimator_hidden, ESTIMATE_SIZE)
                               if args.velocity_estimator else None),
                    estimator_mask=(None if args.estimator_sees_command else
                                    legged.command_mask(env.observation_size["state"][0])))


def actor_input(networks: Networks, params: dict, obs_norm):
    """(the actor's input, the velocity estimate or None). The estimate joins the observation
    with its gradient stopped, so the estimator learns from its regression only, as HIMLoco's."""
    if networks.estimator is None:
        return obs_norm, None
    mask = networks.estimator_mask
    estimator_obs = obs_norm if mask is None else obs_norm * mask
    velocity = networks.estimator.apply(params["estimator"], estimator_obs)  # (..., 3)
    return jnp.concatenate([obs_norm, jax.lax.stop_gradient(velocity)], axis=-1), velocity


def action_log_std_cap(args: Args, iteration):
    """log of the cap on the actor's std at this iteration (inf before the schedule or without
    --final-action-std), log-linear down to it; rollout, loss and policy file use it."""
    if args.final_action_std is None:
        return jnp.inf
    first, last = args.action_std_schedule
    progress = jnp.clip((iteration - first) / max(last - first, 1), 0.0, 1.0)
    log_cap = ((1.0 - progress) * math.log(args.init_action_std)
               + progress * math.log(args.final_action_std))
    return jnp.where(iteration < first, jnp.inf, log_cap)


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


# === Algorithm 1, "roll out pi_old and d_old": the rollout =====================================
class Transition(NamedTuple):
    """One control step of every environment, (num_envs, ...) each."""
    obs: jnp.ndarray  # (N, 270) actor observation, raw
    privileged_obs: jnp.ndarray  # (N, 260) critic / disturber observation, raw
    action: jnp.ndarray  # (N, 12)
    log_prob: jnp.ndarray  # (N,) log pi_old(a|s)
    action_mean: jnp.ndarray  # (N, 12) pi_old's mean, for the KL
    action_log_std: jnp.ndarray  # (N, 12) pi_old's log std (capped), for the KL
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


class EpisodeEnds(NamedTuple):
    """What each step of the rollout reports for logging, (N,) each: whether an episode ended
    there and, where it did, that episode's totals."""
    done: jnp.ndarray  # 1.0 where an episode ended at this step
    episode_return: jnp.ndarray  # its sum of R_t
    episode_length: jnp.ndarray  # its control steps
    fell: jnp.ndarray  # 1.0 where it ended by a fall
    task_reward: jnp.ndarray  # R_task_t of every step (ended or not)
    reward_terms: dict  # each Table 2 term's contribution at this step (scale x dt x term)


@struct.dataclass
class TrainState:
    params: dict  # {"actor", "critic", "cost_critic"}: one optimiser, adaptive learning rate
    opt_state: optax.OptState
    disturber_params: dict
    disturber_opt_state: optax.OptState
    obs_stats: RunningStats
    privileged_stats: RunningStats
    eta: jnp.ndarray  # H-infinity bound estimate, cost per unit ||d||
    lagrange_lambda: jnp.ndarray  # lambda of the H-infinity constraint (".lam" in checkpoints)
    learning_rate: jnp.ndarray
    env_state: object  # batched brax State
    episode_return: jnp.ndarray  # (N,) running sums for logging
    episode_length: jnp.ndarray  # (N,)
    iteration: jnp.ndarray
    rng: jax.Array


PER_ENV_FIELDS = ("env_state", "episode_return", "episode_length")  # split over devices


def uses_cost_critic(args: Args) -> bool:
    """V_cost is trained for the H-infinity term and as the learned disturber's value function."""
    return args.hinf_loss or args.disturber == "learned"


def worst_cost_to_go(args: Args) -> float:
    """V_cost of the absorbing state a fall leads to, C_max / (1 - gamma_2) (150 by default).
    V_cost's network predicts in units of it, so that its targets are O(1) like V's."""
    return R_TASK_MAX / (1.0 - args.cost_gamma)


def disturbance_force(args, disturber, disturber_params, privileged_obs_norm, iteration, rng):
    """The force for the coming step, by disturber mode. Returns (force (N, 3) N, the
    disturber's sample, its log prob); the last two are zeros unless the disturber is learned."""
    num_envs = privileged_obs_norm.shape[0]
    zeros3, zeros = jnp.zeros((num_envs, 3)), jnp.zeros(num_envs)
    if args.disturber == "learned":
        mean, log_std = disturber.apply(disturber_params, privileged_obs_norm)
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
    """(V(s_t+1), V_cost(s_t+1)) each step bootstraps from: its successor's, but a fall is an
    absorbing state of maximum cost (V = 0, V_cost = C_max / (1 - gamma_2)), the policy's worst
    outcome and the disturber's best (docs/design.md, "Making the adversarial game work", 2)."""
    return (final_value * (1.0 - fell),
            jnp.where(fell > 0, cost_value_after_fall, final_cost_value))


def rollout(args, batched_env, networks: Networks, train_state: TrainState):
    """Runs pi_old (and d_old) for rollout_length steps. Returns (new train state, transitions
    (T, N), EpisodeEnds (T, N))."""
    env, params = batched_env.env, train_state.params
    rng, reset_rng = jax.random.split(train_state.rng)
    pool = env.reset_pool(train_state.env_state, reset_rng)  # swapped in at episode ends

    def values_of(privileged_obs):
        """(V_old, V_cost_old) of raw privileged observations (V_cost 0 when it is not used)."""
        privileged_obs_norm = train_state.privileged_stats.normalise(privileged_obs)
        value = networks.critic.apply(params["critic"], privileged_obs_norm)
        if not uses_cost_critic(args):
            return value, jnp.zeros_like(value)
        return value, worst_cost_to_go(args) * networks.cost_critic.apply(
            params["cost_critic"], privileged_obs_norm)

    # Each state's values are computed once: V(s_t+1) of a step is V(s_t) of the next one, or,
    # where the episode ended, the pool's, computed here for all its draws.
    pool_values = values_of(pool.obs["privileged_state"])

    def step(carry, _):
        env_state, (value, cost_value), episode_return, episode_length, rng = carry
        rng, k_action, k_force = jax.random.split(rng, 3)
        obs_norm = train_state.obs_stats.normalise(env_state.obs["state"])
        privileged_obs_norm = train_state.privileged_stats.normalise(
            env_state.obs["privileged_state"])
        mean, log_std = networks.actor.apply(params["actor"],
                                             actor_input(networks, params, obs_norm)[0])
        log_std = jnp.minimum(log_std, action_log_std_cap(args, train_state.iteration))
        action = mean + jnp.exp(log_std) * jax.random.normal(k_action, mean.shape)
        force, d_sample, d_log_prob = disturbance_force(
            args, networks.disturber, train_state.disturber_params, privileged_obs_norm,
            train_state.iteration, k_force)

        stepped = batched_env.step(env_state, action, force)  # s_t+1, before any reset
        stepped_values = values_of(stepped.obs["privileged_state"])
        next_value, next_cost_value = bootstrap_values(*stepped_values, stepped.info["fell"],
                                                       worst_cost_to_go(args))
        # continue from s_t+1, or from a fresh draw where the episode ended
        restart = env.restart_states(stepped, (pool, pool_values))
        next_state, next_values = tree_where(stepped.done > 0, restart,
                                             (stepped, stepped_values))

        transition = Transition(
            obs=env_state.obs["state"], privileged_obs=env_state.obs["privileged_state"],
            action=action, log_prob=gaussian_log_prob(action, mean, log_std), action_mean=mean,
            action_log_std=jnp.broadcast_to(log_std, mean.shape), value=value,
            cost_value=cost_value, next_value=next_value, next_cost_value=next_cost_value,
            reward=stepped.reward, cost=stepped.info["cost"], done=stepped.done,
            force_norm=jnp.linalg.norm(stepped.info["disturbance"], axis=-1)
            / max(args.max_force, 1e-9),
            disturber_sample=d_sample, disturber_log_prob=d_log_prob)
        episode_return = episode_return + stepped.reward
        episode_length = episode_length + 1
        ends = EpisodeEnds(done=stepped.done, episode_return=episode_return,
                           episode_length=episode_length, fell=stepped.info["fell"],
                           task_reward=stepped.info["task_reward"], reward_terms=stepped.metrics)
        episode_return = episode_return * (1.0 - stepped.done)
        episode_length = episode_length * (1.0 - stepped.done)
        return (next_state, next_values, episode_return, episode_length, rng), (transition, ends)

    carry = (train_state.env_state, values_of(train_state.env_state.obs["privileged_state"]),
             train_state.episode_return, train_state.episode_length, rng)
    (env_state, _, episode_return, episode_length, rng), (transitions, ends) = jax.lax.scan(
        step, carry, None, length=args.rollout_length)
    train_state = train_state.replace(env_state=env_state, episode_return=episode_return,
                                      episode_length=episode_length, rng=rng)
    return train_state, transitions, ends


# === Algorithm 1, "compute advantage estimation": GAE of R, C, h_t, Eq. 8; one typed batch ====
def gae(rewards, values, next_values, dones, gamma, gae_lambda):
    """Generalised advantage estimation over a rollout; all arrays (T, N). next_values[t]
    is what step t bootstraps from (bootstrap_values); the recursion stops at every episode
    end. Returns (advantages, value targets)."""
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


def hinf_term(eta, force_norm, cost, cost_value, next_cost_value):
    """h_t = eta ||d_t|| - C_t + V_cost(s_t) - V_cost(s_t+1) (Eq. 11): the per-step H-infinity
    constraint of Section 4.2, required > 0 on average; lowest at a fall (bootstrap_values)."""
    return eta * force_norm - cost + cost_value - next_cost_value


def hinf_term_gae(eta, transitions: Transition, args: Args):
    """h_t with the cost's one-step temporal difference replaced by its GAE (--hinf-gae-lambda):
    eta ||d_t|| - (1 - gamma_2) V_cost(s_t+1) - A_cost,t, which is h_t at lambda 0 and carries
    less of V_cost(s_t+1)'s error (docs/paper-readings.md, 6)."""
    cost_advantage, _ = gae(transitions.cost, transitions.cost_value,
                            transitions.next_cost_value, transitions.done, args.cost_gamma,
                            args.hinf_gae_lambda)
    return (eta * transitions.force_norm - (1.0 - args.cost_gamma) * transitions.next_cost_value
            - cost_advantage)


def disturber_advantage(transitions: Transition, eta, args: Args):
    """Eq. 8's advantage, max E[sum_t gamma_2^t (C_t - eta ||d_t||)]: GAE with gamma_2 and V_cost,
    not Eq. 10's one-step C_t - eta ||d_t||, as a push's cost arrives over many steps
    (docs/design.md, "Making the adversarial game work", 1)."""
    advantage, _ = gae(transitions.cost - eta * transitions.force_norm, transitions.cost_value,
                       transitions.next_cost_value, transitions.done, args.cost_gamma,
                       args.gae_lambda)
    return advantage


class Batch(NamedTuple):
    """Every array the losses read, built once by training_batch: (T, N, ...) each, a
    minibatch's (B, ...). None where the configuration trains no network that reads it."""
    obs: jnp.ndarray  # (T, N, 270) actor observation, raw
    privileged_obs: jnp.ndarray  # (T, N, 260) critic / disturber observation, raw
    action: jnp.ndarray  # (T, N, 12)
    log_prob: jnp.ndarray  # (T, N) log pi_old(a|s)
    action_mean: jnp.ndarray  # (T, N, 12) pi_old's mean
    action_log_std: jnp.ndarray  # (T, N, 12) pi_old's log std, capped
    value: jnp.ndarray  # (T, N) V_old(s_t)
    returns: jnp.ndarray  # (T, N) V's targets
    advantage: jnp.ndarray  # (T, N) A_t, standardised
    cost_value: Optional[jnp.ndarray] = None  # (T, N) V_cost_old(s_t), cost units
    cost_returns: Optional[jnp.ndarray] = None  # (T, N) V_cost's targets, cost units
    h: Optional[jnp.ndarray] = None  # (T, N) the actor's h_t, standardised (--hinf-loss)
    disturber_sample: Optional[jnp.ndarray] = None  # (T, N, 3) d_old's Gaussian sample
    disturber_log_prob: Optional[jnp.ndarray] = None  # (T, N) log d_old(sample|s)
    disturber_advantage: Optional[jnp.ndarray] = None  # (T, N) standardised


def training_batch(args: Args, transitions: Transition, eta):
    """Algorithm 1's "compute advantage estimation". Returns (the Batch; raw h_t (T, N), whose
    mean drives lambda; the diagnostics of V_cost's fit and of the actor's h_t, for hinf/)."""
    tr = transitions
    advantages, returns = gae(tr.reward, tr.value, tr.next_value, tr.done, args.gamma,
                              args.gae_lambda)
    advantage = standardise(advantages)
    diagnostics, cost = {}, {}
    if uses_cost_critic(args):
        _, cost_returns = gae(tr.cost, tr.cost_value, tr.next_cost_value, tr.done,
                              args.cost_gamma, args.gae_lambda)
        cost = dict(cost_value=tr.cost_value, cost_returns=cost_returns)
        # V_cost's error against its own targets before the update, in cost units
        diagnostics["cost_value_rmse"] = jnp.sqrt(jnp.mean(
            jnp.square(cost_returns - tr.cost_value)))
    h, h_actor_standardised = jnp.zeros_like(tr.cost), None
    if args.hinf_loss:
        h = hinf_term(eta, tr.force_norm, tr.cost, tr.cost_value, tr.next_cost_value)
        # h_t standardised for the actor, as the advantage, so lambda weighs both on one scale;
        # the dual step keeps its raw mean (docs/design.md, "Making the adversarial game work", 4)
        h_actor = h if args.hinf_gae_lambda == 0.0 else hinf_term_gae(eta, tr, args)
        h_actor_standardised = standardise(h_actor)
        diagnostics.update(h_actor_std=jnp.std(h_actor),  # what the standardisation divides by
                           h_advantage_corr=jnp.mean(h_actor_standardised * advantage))
    disturber = {}
    if args.disturber == "learned":
        disturber = dict(disturber_sample=tr.disturber_sample,
                         disturber_log_prob=tr.disturber_log_prob,
                         disturber_advantage=standardise(disturber_advantage(tr, eta, args)))
    batch = Batch(obs=tr.obs, privileged_obs=tr.privileged_obs, action=tr.action,
                  log_prob=tr.log_prob, action_mean=tr.action_mean,
                  action_log_std=tr.action_log_std, value=tr.value, returns=returns,
                  advantage=advantage, h=h_actor_standardised, **cost, **disturber)
    return batch, h, diagnostics


# === Algorithm 1, "update pi and d": the losses =================================================
def clipped_surrogate(ratio, advantage, clip_coef):
    """E[min(r A, clip(r, 1 - eps, 1 + eps) A)], PPO's objective (to maximise)."""
    return jnp.mean(jnp.minimum(ratio * advantage,
                                jnp.clip(ratio, 1.0 - clip_coef, 1.0 + clip_coef) * advantage))


def hinf_surrogate(ratio, h, clip_coef):
    """L_Hinf(pi), to maximise: the rollout's h_t weighted by the PPO ratio pi / pi_old and
    clipped, since the paper's E[... - C_pi ...] has no gradient in pi as written."""
    return clipped_surrogate(ratio, h, clip_coef)


def clipped_value_loss(value, old_value, target, clip_coef):
    clipped = old_value + jnp.clip(value - old_value, -clip_coef, clip_coef)
    return jnp.mean(jnp.maximum(jnp.square(value - target), jnp.square(clipped - target)))


def actor_critic_loss(params, batch: Batch, networks: Networks, stats, lagrange_lambda, args,
                      log_std_cap=jnp.inf):
    """-(L_PPO_actor + lambda L_Hinf) + value losses - entropy bonus on one minibatch (Eq. 12:
    pi = argmax L_PPO_actor + lambda L_Hinf). stats: (obs_stats, privileged_stats)."""
    obs_stats, privileged_stats = stats
    obs_norm = obs_stats.normalise(batch.obs)
    privileged_obs_norm = privileged_stats.normalise(batch.privileged_obs)
    actor_obs, velocity = actor_input(networks, params, obs_norm)
    mean, log_std = networks.actor.apply(params["actor"], actor_obs)
    log_std = jnp.minimum(log_std, log_std_cap)
    log_prob = gaussian_log_prob(batch.action, mean, log_std)
    ratio = jnp.exp(log_prob - batch.log_prob)
    ppo_objective = clipped_surrogate(ratio, batch.advantage, args.clip_coef)
    entropy = jnp.mean(gaussian_entropy(log_std))
    objective = ppo_objective
    metrics = {}
    if args.hinf_loss:
        l_hinf = hinf_surrogate(ratio, batch.h, args.clip_coef)
        objective = ppo_objective + lagrange_lambda * l_hinf
        metrics.update(l_hinf_surrogate=l_hinf)

    value = networks.critic.apply(params["critic"], privileged_obs_norm)
    value_loss = clipped_value_loss(value, batch.value, batch.returns, args.clip_coef)
    cost_value_loss = 0.0
    if uses_cost_critic(args):  # in units of worst_cost_to_go, as the network predicts it
        scale = worst_cost_to_go(args)
        cost_value_loss = clipped_value_loss(
            networks.cost_critic.apply(params["cost_critic"], privileged_obs_norm),
            batch.cost_value / scale, batch.cost_returns / scale, args.clip_coef)
        metrics.update(cost_value_loss=cost_value_loss)
    loss = -objective + args.vf_coef * (value_loss + cost_value_loss) - args.ent_coef * entropy
    if velocity is not None:  # squared error, summed over x, y, z, in the observation's scale
        estimator_loss = jnp.mean(jnp.sum(
            jnp.square(velocity - batch.privileged_obs[..., LIN_VEL]), axis=-1))
        loss = loss + args.estimator_coef * estimator_loss
        metrics.update(estimator_loss=estimator_loss)
    kl = jnp.mean(gaussian_kl(batch.action_mean, batch.action_log_std, mean, log_std))
    metrics.update(ppo_objective=ppo_objective, value_loss=value_loss, entropy=entropy, kl=kl,
                   clip_fraction=jnp.mean(jnp.abs(ratio - 1.0) > args.clip_coef))
    return loss, metrics


def disturber_loss(disturber_params, batch: Batch, disturber, privileged_stats, args):
    """-L_disturber: the disturber's PPO-clip surrogate (Eq. 10's form) on disturber_advantage."""
    privileged_obs_norm = privileged_stats.normalise(batch.privileged_obs)
    mean, log_std = disturber.apply(disturber_params, privileged_obs_norm)
    log_prob = gaussian_log_prob(batch.disturber_sample, mean, log_std)
    ratio = jnp.exp(log_prob - batch.disturber_log_prob)
    objective = clipped_surrogate(ratio, batch.disturber_advantage, args.clip_coef)
    entropy = jnp.mean(gaussian_entropy(log_std))
    loss = -objective - args.disturber_ent_coef * entropy
    return loss, {"disturber_objective": objective, "disturber_entropy": entropy}


# === Algorithm 1, "update pi and d": PPO epochs x minibatches ===================================
def make_optimiser():
    """Adam with the learning rate as state (for the KL schedule)."""
    return optax.inject_hyperparams(optax.adam)


def clip_grad_norm(grads, max_norm: float):
    """(grads scaled down to a global norm of at most max_norm, their norm before)."""
    norm = optax.global_norm(grads)
    return jax.tree.map(lambda g: g * jnp.minimum(1.0, max_norm / (norm + 1e-6)), grads), norm


def clip_each_network(grads: dict, max_norm: float):
    """Each network's gradient clipped on its own, so that the critics' errors do not scale the
    actor's step (docs/design.md, "Making the adversarial game work", 3). Returns (the clipped
    gradients, {network: its norm before})."""
    clipped = {name: clip_grad_norm(g, max_norm) for name, g in grads.items()}
    return ({name: g for name, (g, _) in clipped.items()},
            {name: norm for name, (_, norm) in clipped.items()})


def adapt_learning_rate(learning_rate, kl, desired_kl):
    """The lab's adaptive-KL schedule: /1.5 when KL > 2 x target, x1.5 when KL < target / 2."""
    if not desired_kl > 0:
        return learning_rate
    learning_rate = jnp.where(kl > 2.0 * desired_kl, learning_rate / 1.5, learning_rate)
    learning_rate = jnp.where(kl < 0.5 * desired_kl, learning_rate * 1.5, learning_rate)
    return jnp.clip(learning_rate, 1e-5, 1e-2)


def ppo_update(args, networks: Networks, optimisers, train_state: TrainState, batch: Batch):
    """update_epochs passes of num_minibatches minibatches, each a step of the actor and critics
    (lambda fixed) and of a learned disturber. Returns (the new train state, the losses' means)."""
    optimiser, disturber_optimiser = optimisers
    log_std_cap = action_log_std_cap(args, train_state.iteration)
    stats = (train_state.obs_stats, train_state.privileged_stats)
    steps_per_minibatch = args.rollout_length // args.num_minibatches

    def minibatch_step(carry, minibatch):
        params, opt_state, d_params, d_opt_state, learning_rate = carry
        grads, metrics = jax.grad(actor_critic_loss, has_aux=True)(
            params, minibatch, networks, stats, train_state.lagrange_lambda, args, log_std_cap)
        grads, grad_norms = clip_each_network(grads, args.max_grad_norm)
        metrics.update({f"grad_norm_{name}": norm for name, norm in grad_norms.items()})
        learning_rate = adapt_learning_rate(learning_rate, metrics["kl"], args.desired_kl)
        opt_state.hyperparams["learning_rate"] = learning_rate
        updates, opt_state = optimiser.update(grads, opt_state, params)
        # Adam's step is lr x an lr-free direction: a network with its own rate is rescaled to it
        own_rates = {"estimator": args.estimator_learning_rate,
                     "cost_critic": args.cost_critic_learning_rate}
        for name, own_rate in own_rates.items():
            if name in updates and own_rate is not None:
                updates[name] = jax.tree.map(lambda u: u * (own_rate / learning_rate),
                                             updates[name])
        params = optax.apply_updates(params, updates)
        if args.disturber == "learned":
            d_grads, d_metrics = jax.grad(disturber_loss, has_aux=True)(
                d_params, minibatch, networks.disturber, train_state.privileged_stats, args)
            d_grads, d_norm = clip_grad_norm(d_grads, args.max_grad_norm)
            d_updates, d_opt_state = disturber_optimiser.update(d_grads, d_opt_state, d_params)
            d_params = optax.apply_updates(d_params, d_updates)
            metrics.update(d_metrics, grad_norm_disturber=d_norm)
        return (params, opt_state, d_params, d_opt_state, learning_rate), metrics

    def epoch(carry, rng):
        # each env's T steps in its own random order, cut into M slices: a minibatch is one slice
        # of every env, N x T / M rows, env-major, shuffled per device (docs/design.md, Minibatches)
        time_order = jax.vmap(jax.random.permutation, in_axes=(0, None), out_axes=1)(
            jax.random.split(rng, args.num_envs), args.rollout_length)  # (T, N)
        env_index = jnp.arange(args.num_envs)  # (N,)

        def minibatches_of(x):  # (T, N, ...) -> (M, N x T / M, ...)
            x = x[time_order, env_index].reshape(
                (args.num_minibatches, steps_per_minibatch) + x.shape[1:])
            return jnp.swapaxes(x, 1, 2).reshape((args.num_minibatches, -1) + x.shape[3:])

        return jax.lax.scan(minibatch_step, carry, jax.tree.map(minibatches_of, batch))

    rng, epoch_rng = jax.random.split(train_state.rng)
    carry = (train_state.params, train_state.opt_state, train_state.disturber_params,
             train_state.disturber_opt_state, train_state.learning_rate)
    carry, metrics = jax.lax.scan(epoch, carry, jax.random.split(epoch_rng, args.update_epochs))
    params, opt_state, d_params, d_opt_state, learning_rate = carry
    train_state = train_state.replace(
        params=params, opt_state=opt_state, disturber_params=d_params,
        disturber_opt_state=d_opt_state, learning_rate=learning_rate, rng=rng)
    return train_state, jax.tree.map(jnp.mean, metrics)


# === Algorithm 1, the last lines: the dual step of lambda and the eta average; one iteration ====
def dual_update(lagrange_lambda, mean_h, alpha, lambda_max):
    """lambda <- lambda - alpha L_Hinf (Algorithm 1), kept in [0, lambda_max]: lambda grows
    while the constraint E[h] > 0 is violated, shrinks while it holds, and stays bounded."""
    return jnp.clip(lagrange_lambda - alpha * mean_h, 0.0, lambda_max)


def eta_update(eta, cost_sum, force_norm_sum, num_steps, min_mean_force_norm):
    """eta <- 0.9 eta + 0.1 sum(C) / sum(||d_old||) (Algorithm 1), skipped when the mean ||d||
    is below min_mean_force_norm (no disturbance to divide by). Returns (eta, skipped)."""
    skipped = force_norm_sum < min_mean_force_norm * num_steps
    ratio = cost_sum / jnp.maximum(force_norm_sum, 1e-9)
    return jnp.where(skipped, eta, 0.9 * eta + 0.1 * ratio), skipped


def train_step(args, batched_env, networks: Networks, optimisers, train_state: TrainState):
    """One iteration of Algorithm 1. Returns (the next train state, the iteration's metrics)."""
    # Roll out pi_old and d_old: transitions (s, a, d, R, C, s') of every environment
    disturber_log_std_old = train_state.disturber_params["params"]["log_std"]
    train_state, transitions, ends = rollout(args, batched_env, networks, train_state)

    # Compute advantage estimation: A for the reward, V_cost's targets, h_t, the disturber's return
    batch, h, diagnostics = training_batch(args, transitions, train_state.eta)

    # Update pi (PPO + lambda L_Hinf), V and V_cost, and the disturber (PPO on C - eta ||d||)
    train_state, losses = ppo_update(args, networks, optimisers, train_state, batch)

    # lambda <- lambda - alpha L_Hinf: dual gradient descent on the H-infinity constraint
    l_hinf = jnp.mean(h)
    lagrange_lambda = (dual_update(train_state.lagrange_lambda, l_hinf, args.alpha,
                                   args.lambda_max) if args.hinf_loss
                       else train_state.lagrange_lambda)

    # eta <- 0.9 eta + 0.1 sum(C) / sum(||d_old||) (or held with --fixed-eta)
    eta, eta_skipped = eta_update(train_state.eta, jnp.sum(transitions.cost),
                                  jnp.sum(transitions.force_norm), transitions.cost.size,
                                  args.eta_min_force_norm)
    if args.fixed_eta:
        eta, eta_skipped = train_state.eta, jnp.array(True)

    train_state = train_state.replace(
        lagrange_lambda=lagrange_lambda, eta=eta, iteration=train_state.iteration + 1,
        obs_stats=train_state.obs_stats.update(transitions.obs),
        privileged_stats=train_state.privileged_stats.update(transitions.privileged_obs))
    metrics = iteration_metrics(args, batched_env.env.dt, train_state, transitions, ends,
                                losses, l_hinf, diagnostics, eta_skipped, disturber_log_std_old)
    return train_state, metrics


# === Logging ===================================================================================
def iteration_metrics(args, dt, train_state, transitions, ends: EpisodeEnds, losses, l_hinf,
                      diagnostics, eta_skipped, disturber_log_std_old):
    """The logged metrics, grouped as cleanRL does (charts/, losses/, hinf/, reward_terms/),
    and "finite": False when a network, eta, lambda or a loss is NaN or inf (the loop stops)."""
    episodes = jnp.sum(ends.done)

    def per_episode(x):  # mean over the episodes that ended in this rollout, else NaN
        return jnp.where(episodes > 0, jnp.sum(x * ends.done) / jnp.maximum(episodes, 1.0),
                         jnp.nan)

    charts = {
        "episodes": episodes, "episode_return": per_episode(ends.episode_return),
        "episode_length_s": per_episode(ends.episode_length) * dt,
        "fall_fraction": per_episode(ends.fell), "reward": jnp.mean(transitions.reward),
        "task_reward": jnp.mean(ends.task_reward), "cost": jnp.mean(transitions.cost),
        "learning_rate": train_state.learning_rate,
        "terrain_level": jnp.mean(train_state.env_state.info["terrain_level"].astype(jnp.float32)),
        "value_mean": jnp.mean(transitions.value),
    }
    if transitions.privileged_obs.shape[-1] == PRIVILEGED_SIZE:  # not the tests' stand-in envs
        charts["velocity_error"] = jnp.mean(aliengo.velocity_error(transitions.privileged_obs))
    hinf = {"eta": train_state.eta, "lambda": train_state.lagrange_lambda, "l_hinf": l_hinf,
            "force_N": jnp.mean(transitions.force_norm) * args.max_force,
            "eta_update_skipped": eta_skipped.astype(jnp.float32), **diagnostics}
    if "l_hinf_surrogate" in losses:
        hinf["l_hinf_surrogate"] = losses.pop("l_hinf_surrogate")
    if args.disturber == "learned":
        hinf["push_N"], hinf["push_noise_N"] = disturbance.push_and_noise(
            transitions.disturber_sample, disturber_log_std_old, args.max_force)
    reward_terms = {name: jnp.mean(value) for name, value in ends.reward_terms.items()}
    metrics = run_utils.flatten_groups({"charts": charts, "losses": losses, "hinf": hinf,
                                        "reward_terms": reward_terms})
    metrics["finite"] = run_utils.all_finite((
        train_state.params, train_state.disturber_params, train_state.eta,
        train_state.lagrange_lambda, losses["value_loss"], losses.get("cost_value_loss", 0.0)))
    return metrics


class Logger(run_utils.MetricsLog):
    """The metrics log (run_utils.MetricsLog) with the Aliengo's progress line."""

    def line(self, iteration: int, metrics: dict) -> str:
        def v(key, spec):
            return show(metrics.get(key), spec)

        sps = show(None if iteration == self.compiled else metrics["charts/steps_per_s"], "7,.0f")
        return (f"it {iteration:5d} | steps {metrics['env_steps']:>10,d} | {sps} sps | return "
                f"{v('charts/episode_return', '6.2f')} | task {v('charts/task_reward', '.3f')}"
                f" | cost {v('charts/cost', '.3f')} | |d| {v('hinf/force_N', '5.1f')} N (push "
                f"{v('hinf/push_N', '4.1f')}) | eta {v('hinf/eta', '.3f')} | lambda "
                f"{v('hinf/lambda', '.3f')} | L_Hinf {v('hinf/l_hinf', '+.3f')} | kl "
                f"{v('losses/kl', '.4f')}" + (f" | level {v('charts/terrain_level', '.2f')}"
                                              if self.args.terrain == "curriculum" else ""))


# === Setup: the env, networks and optimisers of a run, the initial state, the jitted step =====
def make_training(args: Args):
    """The env, its batched wrapper, the four networks and the two optimisers of a run."""
    try:
        env = AliengoEnv(AliengoConfig(
            terrain=args.terrain, terrain_difficulty=args.terrain_difficulty,
            max_force=args.max_force, episode_length_s=args.episode_length_s, impl=args.impl,
            naconmax=legged.WARP_CONTACTS_PER_ENV * args.num_envs))
    except ValueError as error:  # a setting the env's config refuses
        raise UserError(str(error)) from None
    batched_env = BatchedEnv(env, args.num_envs)
    networks = make_networks(args, env)
    optimisers = (make_optimiser()(learning_rate=args.learning_rate),
                  make_optimiser()(learning_rate=args.disturber_learning_rate))
    return env, batched_env, networks, optimisers


def init_train_state(args, batched_env, networks: Networks, optimisers, mesh):
    """The initial state, laid out over the mesh, and that layout."""
    optimiser, disturber_optimiser = optimisers

    def init() -> TrainState:
        sizes = batched_env.env.observation_size
        obs_size, privileged_size = sizes["state"][0], sizes["privileged_state"][0]
        rng = jax.random.PRNGKey(args.seed)
        rng, k_env, k_actor, k_critic, k_cost, k_dist = jax.random.split(rng, 6)
        k_env, k_clock = jax.random.split(k_env)
        estimate_size = 0 if networks.estimator is None else ESTIMATE_SIZE
        params = {
            "actor": networks.actor.init(k_actor, jnp.zeros((1, obs_size + estimate_size))),
            "critic": networks.critic.init(k_critic, jnp.zeros((1, privileged_size))),
            "cost_critic": networks.cost_critic.init(k_cost, jnp.zeros((1, privileged_size))),
        }
        if networks.estimator is not None:  # its own key, so the others' draws do not change
            params["estimator"] = networks.estimator.init(jax.random.fold_in(k_actor, 1),
                                                          jnp.zeros((1, obs_size)))
        disturber_params = networks.disturber.init(k_dist, jnp.zeros((1, privileged_size)))
        return TrainState(
            params=params, opt_state=optimiser.init(params), disturber_params=disturber_params,
            disturber_opt_state=disturber_optimiser.init(disturber_params),
            obs_stats=RunningStats.create(obs_size),
            privileged_stats=RunningStats.create(privileged_size), eta=jnp.float32(args.eta),
            lagrange_lambda=jnp.float32(args.lambda_init),
            learning_rate=jnp.float32(args.learning_rate),
            # each env's first episode at a random point of its clock, as legged_gym starts
            env_state=legged.spread_episode_starts(batched_env.reset(k_env), k_clock,
                                                   batched_env.env.episode_steps),
            episode_return=jnp.zeros(args.num_envs), episode_length=jnp.zeros(args.num_envs),
            iteration=jnp.int32(0), rng=rng)

    sharding = run_utils.state_sharding(jax.eval_shape(init), mesh, PER_ENV_FIELDS)
    return jax.jit(init, out_shardings=sharding)(), sharding


def make_train_step(args, batched_env, networks: Networks, optimisers, sharding):
    """train_step, jitted once, its state donated and its env axis split over the devices."""
    def step(train_state):
        return train_step(args, batched_env, networks, optimisers, train_state)
    return jax.jit(step, out_shardings=(sharding, run_utils.replicated_like(sharding)),
                   donate_argnums=0)


def save_policy(path: str, train_state: TrainState, args: Args, env: AliengoEnv):
    """Policy-only file (run_utils.write_policy): the actor, its std capped as the next rollout
    caps it, the velocity estimator every reader runs first (envs/policy.py), JSON "__meta__"."""
    networks, obs_stats = run_utils.to_host((
        {name: train_state.params[name] for name in ("actor", "estimator")
         if name in train_state.params}, train_state.obs_stats))
    actor = networks["actor"]["params"]
    actor["log_std"] = np.minimum(actor["log_std"], np.float32(
        action_log_std_cap(args, int(train_state.iteration))))
    if "estimator" in networks and not args.estimator_sees_command:  # readers need no mask:
        first = networks["estimator"]["params"]["Dense_0"]  # the masked inputs' weights are 0
        first["kernel"] = first["kernel"] * legged.command_mask(first["kernel"].shape[0])[:, None]
    meta = run_utils.policy_meta(__file__, "aliengo", int(train_state.iteration), args, env)
    meta.update(velocity_estimator=args.velocity_estimator,
                estimator_hidden=list(args.estimator_hidden) if args.velocity_estimator else None,
                estimator_sees_command=args.estimator_sees_command)
    run_utils.write_policy(path, networks, obs_stats, meta)


# === main ======================================================================================
# float32 values a rollout stores per env and step (observation, privileged observation, action
# and its mean and log std, force, scalars), for run_utils.check_memory's lower bound
ROLLOUT_FLOATS = (AliengoConfig().history_length * legged.PROPRIO_SIZE
                  + PRIVILEGED_SIZE + 3 * 12 + 3 + 8)
# what --resume may change; run_utils.resumed_args refuses another value of the rest
RESUME_CHANGEABLE = ("iterations", "num_devices", "coordinator_address", "num_processes",
                     "process_id", "log_every", "save_every", "track")
# the CPU recipe (README.md), which a run on a machine without a GPU is pointed to
CPU_COMMAND = ("python hinf_ppo_aliengo.py --terrain flat --num-envs 512 --rollout-length 24 "
               "--iterations 500 --final-action-std 0.2")


def main(args: Args) -> dict:
    """Trains; returns the last iteration's metrics. Raises UserError for bad input."""
    args, mesh, report = run_utils.start_training(args, Args, RESUME_CHANGEABLE, validate,
                                                  ROLLOUT_FLOATS)
    env, batched_env, networks, optimisers = make_training(args)  # (an env error: no folder)
    metrics = run_utils.run_training(
        args, mesh, report, logger=Logger, cpu_command=CPU_COMMAND,
        init=lambda: init_train_state(args, batched_env, networks, optimisers, mesh),
        make_step=lambda sharding: make_train_step(args, batched_env, networks, optimisers,
                                                   sharding),
        save_policy=lambda path, train_state: save_policy(path, train_state, args, env))
    if metrics:
        report(f"last iteration: task reward {show(metrics['charts/task_reward'], '.3f')}, cost "
               f"{show(metrics['charts/cost'], '.3f')}, mean force "
               f"{show(metrics['hinf/force_N'], '.1f')} N, eta {show(metrics['hinf/eta'], '.3f')}"
               f", lambda {show(metrics['hinf/lambda'], '.3f')}", flush=True)
    return metrics


def cli(argv: Optional[list[str]] = None) -> int:
    return run_utils.run_cli(main, Args, argv, variants=(VARIANTS, VARIANT_FIELDS))


if __name__ == "__main__":
    sys.exit(cli())
