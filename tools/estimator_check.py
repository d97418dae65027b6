"""How well a policy's velocity estimator tracks the true base velocity on the policy's own
trajectories: the Aliengo on flat ground at a fixed command, Table 3 randomisation on, one
episode per seed. Prints the mean true and estimated forward velocity over the second half of
the episodes, and the estimate's bias and RMS error, per component (m/s, base frame).

    python tools/estimator_check.py docs/walking_cpu/policy.npz --command-vx 1.0 --seeds 32

`trajectories` (the policy's normalised observations and true velocities) also serves
docs/walking_cpu/offline_estimator.py.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys

import tyro

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@dataclasses.dataclass
class Args:
    policy: tyro.conf.Positional[str]
    """a policy.npz with a velocity estimator (hinf_ppo_aliengo.py)"""
    command_vx: float = 1.0
    """commanded forward velocity, m/s"""
    seeds: int = 32
    """episodes, one per seed"""
    seconds: float = 20.0
    """episode length, s (the robot is not reset at a fall: steps after one are left out)"""
    out: str = ""
    """also write the figures as JSON here"""
    sample_actions: bool = False
    """drive the robot with draws from the policy's Gaussian, as in training, not its mean"""


def trajectories(policy, env, num_envs: int, steps: int, seed: int = 0, sample: bool = False):
    """One episode of `steps` per env, from env.reset with key fold_in(PRNGKey(seed), env index),
    driven by the policy's deterministic action (or, with sample, draws from its Gaussian with
    keys of their own) and not reset at a fall. Returns numpy
    (normalised observations (N, T, obs), true base-frame velocity (N, T, 3) m/s, fallen (N, T)
    from the step whose outcome was a fall on), each step's entries read before its action."""
    import jax
    import jax.numpy as jnp

    from envs import aliengo, legged

    lin_vel = aliengo.privileged_slice("lin_vel")

    def episode(key):
        def step(carry, _):
            state, fallen, action_key = carry
            obs = state.obs["state"]
            true = state.obs["privileged_state"][lin_vel] / legged.OBS_SCALES["lin_vel"]
            action_key, draw = jax.random.split(action_key)
            state = env.step(state, policy.sample(obs, draw) if sample else policy.mean(obs))
            fallen = fallen | (state.info["fell"] > 0)
            return (state, fallen, action_key), (policy.normalise(obs), true, fallen)

        start = (env.reset(key), jnp.array(False), jax.random.fold_in(key, 1))
        return jax.lax.scan(step, start, None, length=steps)[1]

    keys = jax.vmap(lambda s: jax.random.fold_in(jax.random.PRNGKey(seed), s))(
        jnp.arange(num_envs))
    return jax.device_get(jax.jit(jax.vmap(episode))(keys))


def main(args: Args) -> dict:
    import numpy as np

    from envs import AliengoConfig, AliengoEnv, legged
    from envs.policy import load_policy, mlp_forward

    policy = load_policy(args.policy)
    if not policy.estimator:
        sys.exit(f"error: {args.policy} has no velocity estimator")
    env = AliengoEnv(AliengoConfig(terrain="flat", fixed_command=(args.command_vx, 0.0, 0.0)))
    steps = int(round(args.seconds / env.dt))
    obs_norm, true, fallen = trajectories(policy, env, args.seeds, steps,
                                          sample=args.sample_actions)
    keep = ~fallen[:, steps // 2:]  # (seeds, T/2): the second half, standing
    obs_norm, true = obs_norm[:, steps // 2:][keep], true[:, steps // 2:][keep]  # (n, ...)
    estimate = mlp_forward(policy.estimator, obs_norm, np) / legged.OBS_SCALES["lin_vel"]
    error = estimate - true
    result = {"policy": args.policy, "command_vx": args.command_vx, "seeds": args.seeds,
              "sample_actions": args.sample_actions,
              "samples": int(keep.sum()), "true_mean": true.mean(0).tolist(),
              "estimate_mean": estimate.mean(0).tolist(), "bias": error.mean(0).tolist(),
              "rms_error": np.sqrt((error ** 2).mean(0)).tolist(),
              "vx_slope": float(np.polyfit(true[:, 0], estimate[:, 0], 1)[0])}
    print(json.dumps(result, indent=1))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)
    return result


if __name__ == "__main__":
    main(tyro.cli(Args))
