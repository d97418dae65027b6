"""Throughput of Brax's own PPO (`brax.training.agents.ppo.train`, brax 0.14.2) on the Aliengo env.

A reference point for benchmarks/training_throughput.py: the same env, at sizes matched to one
iteration of hinf_ppo_aliengo.py (N envs x T steps collected, then E passes over M minibatches).

    python benchmarks/brax_ppo.py --num-envs 64 --rollout-length 20 --iterations 4

Sizes. Brax's training step collects batch_size * num_minibatches * unroll_length env steps;
with batch_size = N / M that is N x T, as one iteration of ours. Brax cuts the batch into M
minibatches of N / M whole trajectories (ours: of N T / M single transitions; the same number
of samples) and makes num_updates_per_batch = E passes. Networks: policy MLP (512, 256, 128)
on obs["state"], value MLP (512, 256, 128) on obs["privileged_state"], ELU, a diagonal Gaussian
with a state-independent std ("normal", "log"), running observation normalisation of both keys.
PPO constants follow hinf_ppo_aliengo.py (lr 1e-3 with the adaptive-KL schedule at KL 0.01,
gamma 0.99, lambda 0.95, clip 0.2, entropy 0.01, value coefficient 1, grad-norm clip 1).

Timing. Brax runs `num_evals - 1` training epochs, each a jitted scan of
ceil(num_timesteps / ((num_evals - 1) N T)) training steps, and calls progress_fn after each
(policy_params_fn just before the first and after each). With num_evals = iterations + 1 and
num_timesteps = iterations N T, every epoch is exactly one training step, so the time between
consecutive callbacks (time.perf_counter) is one training step: the rollout of N x T env steps
through brax's wrappers, the normaliser update and the E x M SGD steps, plus a few host-side
microseconds (a key split, reading env_steps, the callbacks). "first_iteration_s" is the first
epoch: its compile plus its run. Quirk (brax 0.14.2, jax 0.9.2, one CPU device): the second
epoch compiles the pmapped epoch function again (a full XLA compile, as long as the first;
identical shapes and shardings in JAX_LOG_COMPILES, no tracing-cache miss), so it is reported
apart as "second_iteration_s" and "iteration_s" is the median of the epochs after those two
(iterations >= 3). Not timed: env construction, brax's reset of the N envs
(compiled and run before the first epoch), and the Evaluator brax builds even when
run_evals=False (it jits and runs a reset of num_eval_envs envs; we set that to 1).
Brax's own 'training/sps' is measured the same way per epoch (time.time() around the epoch
call, blocking on its metrics), so with one step per epoch it is also per training step; the
first one includes the compile. It is returned as "brax_iteration_s" for comparison.

Brax's wrappers (envs.training.wrap: VmapWrapper, EpisodeWrapper, AutoResetWrapper). Every
step, AutoResetWrapper selects, per env, between the stepped state and the env's first state
(cached at reset: pipeline_state and obs only), so each step pays a select over the whole MJX
data whether or not any env is done; there are no fresh resets after the first. The env fits
these wrappers unchanged: its reset already puts zeros in info["disturbance"] (brax writes no
force there, and the env carries the clipped force forward, so every step applies none), its
step passes unknown info keys through, and EpisodeWrapper overwrites its info["truncation"].
What the stock wrappers get wrong for this env: they do not reset `state.info`, so the env's
episode_step, command, action history, observation history and per-episode randomisation run
on across resets; once an env has made `episode_steps` (1000) steps, the env's own time-out
fires on every step, and the robot is put back to its first state every step. A time-out is
also never a truncation for brax (the env has set done itself, so EpisodeWrapper's truncation
is 0), and nothing bootstraps. The throughput cost is the same either way (the select runs
every step); `reset_env_info=True` (--reset-env-info) adds, in a subclass of AutoResetWrapper,
the same per-env select over the env's own info entries (except its rng), which makes episodes
restart properly, at the price of that extra select.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import statistics
import sys
import time
from typing import Optional

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import run_utils  # noqa: E402
from run_utils import UserError, check_bounds  # noqa: E402


@dataclasses.dataclass
class Args:
    """Throughput of Brax's own PPO (brax.training.agents.ppo.train) on the Aliengo env."""

    num_envs: int = 64
    """N, environments stepped together"""
    rollout_length: int = 20
    """T, env steps of each env per training step"""
    num_minibatches: int = 4
    """M, minibatches of N / M whole trajectories each (must divide --num-envs)"""
    update_epochs: int = 5
    """E, passes over the batch per training step"""
    iterations: int = 4
    """training steps, timed each; at least 3 (brax compiles in the first two)"""
    terrain: str = "flat"
    """AliengoConfig.terrain: flat, curriculum or one tile type"""
    reset_env_info: bool = False
    """also reset the env's own state.info on auto-reset"""


def validate(args: Args) -> Args:
    """Every bad flag as one readable error, before the env is built; the terrain's name last
    (it imports JAX)."""
    check_bounds(args, ("num_envs", "rollout_length", "num_minibatches", "update_epochs"), 1)
    if args.iterations < 3:
        raise UserError(f"--iterations: must be >= 3 (brax compiles in the first two), "
                        f"got {args.iterations}")
    if args.num_envs % args.num_minibatches:
        raise UserError(f"--num-minibatches: {args.num_minibatches} does not divide "
                        f"--num-envs {args.num_envs}")
    from envs.terrain import TERRAIN_NAMES

    run_utils.check_choice(args.terrain, TERRAIN_NAMES, "terrain", "terrain")
    return args


if __name__ == "__main__":  # a mistaken flag is answered before the heavy imports below
    if code := run_utils.run_cli(validate, Args):  # (cli() parses them again: milliseconds)
        sys.exit(code)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from brax.envs.wrappers import training as brax_wrappers  # noqa: E402
from brax.training.agents.ppo import networks as ppo_networks  # noqa: E402
from brax.training.agents.ppo import train as ppo  # noqa: E402
from flax import linen  # noqa: E402

from envs import AliengoConfig, AliengoEnv  # noqa: E402


def device_put_replicated(tree, devices):
    """One stacked copy of every leaf per device, for pmapped functions to take. Brax 0.14.2's
    PPO calls jax.device_put_replicated, which JAX 0.10 removed (the GPU machines lent here
    have JAX 0.11), so this stands in for it there."""
    return jax.tree.map(lambda x: jnp.stack([jnp.asarray(x)] * len(devices)), tree)


if not hasattr(jax, "device_put_replicated"):
    jax.device_put_replicated = device_put_replicated


HIDDEN = (512, 256, 128)  # hinf_ppo_aliengo.py's actor_hidden and critic_hidden
INIT_ACTION_STD = 0.5  # hinf_ppo_aliengo.py's init_action_std
# info entries that brax's EpisodeWrapper / AutoResetWrapper own, and the env's rng, which
# must keep advancing: never reset by the optional info reset.
_NOT_RESET = ("steps", "truncation", "episode_done", "episode_metrics",
              "first_pipeline_state", "first_obs", "first_info", "rng")


class AutoResetWithInfo(brax_wrappers.AutoResetWrapper):
    """brax's AutoResetWrapper, plus the env's own `info` entries put back to their first
    values where an env is done (brax's resets only pipeline_state and obs)."""

    def reset(self, rng):
        state = super().reset(rng)
        state.info["first_info"] = {k: v for k, v in state.info.items() if k not in _NOT_RESET}
        return state

    def step(self, state, action):
        state = super().step(state, action)
        done = state.done  # (num_envs,)

        def select(first, current):
            return jnp.where(done.reshape(done.shape + (1,) * (current.ndim - 1)), first, current)

        restarted = jax.tree.map(select, state.info["first_info"],
                                 {k: state.info[k] for k in state.info["first_info"]})
        state.info.update(restarted)
        return state


def _wrap_with_info_reset(env, episode_length, action_repeat, randomization_fn=None):
    """Same as brax.envs.training.wrap (no domain-randomisation function) with the
    info-resetting auto-reset; passed to ppo.train as wrap_env_fn."""
    assert randomization_fn is None
    env = brax_wrappers.VmapWrapper(env)
    env = brax_wrappers.EpisodeWrapper(env, episode_length, action_repeat)
    return AutoResetWithInfo(env)


def measure_brax_ppo(num_envs: int, rollout_length: int, num_minibatches: int,
                     update_epochs: int, iterations: int, terrain: str = "flat",
                     reset_env_info: bool = False, seed: int = 0) -> dict:
    """Runs `iterations` brax PPO training steps of num_envs x rollout_length env steps each
    and returns their timings (see the module docstring)."""
    if iterations < 3:
        raise ValueError(f"iterations: need at least 3 (brax compiles in the first two), "
                         f"got {iterations}")
    if num_envs % num_minibatches:
        raise ValueError(f"num_minibatches: {num_minibatches} does not divide num_envs {num_envs}")
    env = AliengoEnv(AliengoConfig(terrain=terrain))
    steps_per_iteration = num_envs * rollout_length

    network_factory = functools.partial(
        ppo_networks.make_ppo_networks,
        policy_hidden_layer_sizes=HIDDEN,
        value_hidden_layer_sizes=HIDDEN,
        activation=linen.elu,
        policy_obs_key="state",
        value_obs_key="privileged_state",
        distribution_type="normal",
        noise_std_type="log",
        init_noise_std=INIT_ACTION_STD,
    )

    # Host-side timestamps: policy_params_fn runs just before the first epoch and after each
    # epoch; progress_fn runs after each epoch with brax's metrics.
    stamps, brax_sps, env_steps = [], [], []

    def policy_params_fn(step, make_policy, params):
        stamps.append(time.perf_counter())

    def progress_fn(step, metrics):
        env_steps.append(int(step))
        brax_sps.append(float(metrics["training/sps"]))

    t_start = time.perf_counter()
    ppo.train(
        environment=env,
        num_timesteps=iterations * steps_per_iteration,
        num_evals=iterations + 1,  # iterations epochs of one training step each
        run_evals=False,
        num_eval_envs=1,  # the Evaluator is built (and its reset run) even without evals
        wrap_env_fn=_wrap_with_info_reset if reset_env_info else None,
        num_envs=num_envs,
        episode_length=env.episode_steps,  # 20 s / env.dt; the env also ends episodes on falls
        action_repeat=1,
        unroll_length=rollout_length,
        batch_size=num_envs // num_minibatches,
        num_minibatches=num_minibatches,
        num_updates_per_batch=update_epochs,
        normalize_observations=True,
        learning_rate=1e-3,
        learning_rate_schedule="ADAPTIVE_KL",
        desired_kl=0.01,
        entropy_cost=0.01,
        discounting=0.99,
        gae_lambda=0.95,
        clipping_epsilon=0.2,
        vf_loss_coefficient=1.0,
        max_grad_norm=1.0,
        network_factory=network_factory,
        seed=seed,
        policy_params_fn=policy_params_fn,
        progress_fn=progress_fn,
    )
    total_s = time.perf_counter() - t_start

    # One stamp before the first epoch and one after each; each epoch is N x T env steps.
    assert len(stamps) == iterations + 1, stamps
    assert env_steps == [steps_per_iteration * (i + 1) for i in range(iterations)], env_steps
    epoch_s = [b - a for a, b in zip(stamps, stamps[1:])]
    iteration_s = statistics.median(epoch_s[2:])  # the first two epochs compile
    brax_epoch_s = [steps_per_iteration / sps for sps in brax_sps]
    return {
        "num_envs": num_envs, "rollout_length": rollout_length,
        "num_minibatches": num_minibatches, "update_epochs": update_epochs,
        "iterations": iterations, "terrain": terrain, "reset_env_info": reset_env_info,
        "setup_s": stamps[0] - t_start,  # env, networks, brax's resets, the Evaluator
        "first_iteration_s": epoch_s[0],
        "second_iteration_s": epoch_s[1],  # recompiles (see the module docstring)
        "iteration_s": iteration_s,
        "env_steps_per_s": steps_per_iteration / iteration_s,
        "brax_first_iteration_s": brax_epoch_s[0],
        "brax_iteration_s": statistics.median(brax_epoch_s[2:]),
        "iteration_s_all": epoch_s,
        "total_s": total_s,
    }


def main(args: Args):
    args = validate(args)
    print(measure_brax_ppo(args.num_envs, args.rollout_length, args.num_minibatches,
                           args.update_epochs, args.iterations, args.terrain,
                           args.reset_env_info))


def cli(argv: Optional[list[str]] = None) -> int:
    """The command line: argv (default sys.argv[1:]) -> exit code, 0, or 2 after one stderr
    line `error: ...` (tyro's own parse errors keep its format)."""
    return run_utils.run_cli(main, Args, argv)


if __name__ == "__main__":
    sys.exit(cli())
