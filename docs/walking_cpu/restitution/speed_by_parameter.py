"""Which randomised parameter sets a walking policy's speed? The policy at a 1.0 m/s command,
64 randomised robots x 10 s on flat ground (mean action, not reset at a fall); per robot, the
mean forward speed over its standing steps after the first second, against each of its
episode's sampled parameters (correlation, and a linear fit's R^2 over all of them). Also the
walking test's figures over these robots (a fallen robot counts as standing still from its
fall on). Writes JSON to --out (about 3 min on the 2-core CPU).

    python docs/walking_cpu/restitution/speed_by_parameter.py \\
        docs/walking_cpu/noise_schedule/policy.npz --out speed_by_parameter.json
"""
import dataclasses
import json
import os
import sys

import tyro

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "tools"))


@dataclasses.dataclass
class Args:
    policy: tyro.conf.Positional[str]
    """a policy.npz of hinf_ppo_aliengo.py"""
    robots: int = 64
    seconds: float = 10.0
    seed: int = 1
    out: str = ""


def main(args: Args) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from envs import AliengoConfig, AliengoEnv
    from envs.policy import load_policy
    from estimator_check import trajectories

    policy = load_policy(args.policy)
    env = AliengoEnv(AliengoConfig(terrain="flat", fixed_command=(1.0, 0.0, 0.0)))
    steps = int(round(args.seconds / env.dt))
    _, velocity, fallen = trajectories(policy, env, args.robots, steps, args.seed)
    keys = jax.vmap(lambda s: jax.random.fold_in(jax.random.PRNGKey(args.seed), s))(
        jnp.arange(args.robots))  # trajectories' reset keys: the same episodes' parameters
    params = jax.device_get(jax.jit(jax.vmap(env.reset))(keys).info["randomisation"])
    params = {k: np.asarray(v, np.float64).reshape(args.robots, -1).mean(-1)  # joints: mean
              for k, v in params.items()}
    skip = int(round(1.0 / env.dt))
    standing = ~fallen[:, skip:]
    vx = velocity[:, skip:, 0]
    speed = np.array([vx[i][standing[i]].mean() if standing[i].any() else np.nan
                      for i in range(args.robots)])
    ok = ~np.isnan(speed)
    design = np.stack([params[k][ok] for k in params] + [np.ones(ok.sum())], 1)
    coef, *_ = np.linalg.lstsq(design, speed[ok], rcond=None)
    residual = design @ coef - speed[ok]
    stopped = np.where(fallen, 0.0, velocity[..., 0])  # (robots, T)
    result = {
        "policy": args.policy, "robots": args.robots, "seconds": args.seconds,
        "speed_mean": float(np.nanmean(speed)), "speed_std": float(np.nanstd(speed)),
        "correlation_with_speed": {k: float(np.corrcoef(params[k][ok], speed[ok])[0, 1])
                                   for k in params},
        "linear_fit_r2": float(1 - (residual ** 2).sum()
                               / ((speed[ok] - speed[ok].mean()) ** 2).sum()),
        "walking_test": {"mean_vx": float(stopped.mean()),
                         "tracking_error": float(np.abs(stopped - 1.0).mean()),
                         "fell": int(fallen[:, -1].sum())},
        "per_robot": {"speed": speed.tolist(), **{k: v.tolist() for k, v in params.items()}},
    }
    print(json.dumps({k: v for k, v in result.items() if k != "per_robot"}, indent=1))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)
    return result


if __name__ == "__main__":
    main(tyro.cli(Args))
