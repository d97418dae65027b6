"""Export a trained policy for a robot's computer: plain arrays and a JSON manifest, no JAX.

    python export_policy.py runs/NAME/policy.npz                 # -> runs/NAME/export/
    python export_policy.py runs/NAME/policy.npz --out-dir deploy_aliengo

Writes `policy.npz` (layer_0_kernel, layer_0_bias, ..., obs_mean, obs_var: float32 arrays) and
`policy.json`, the contract a robot-side controller implements: the observation layout (names,
sizes, scales, order, history), the action scale and clip, default joint positions in the
joint order, Kp / Kd, and the control rate. `deploy/numpy_policy.py` runs the pair with NumPy
only. Not ONNX: an MLP this small is clearer, and checkable by anyone, as plain arrays with
a ten-line forward pass, and the robot then needs nothing but NumPy.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

from envs import legged
from envs.policy import PolicyFileError, load_policy


def manifest(policy_meta: dict, layers) -> dict:
    """The controller contract for the policy's robot (its env module's constants)."""
    robot = policy_meta["robot"]
    if robot == "aliengo":
        from envs import aliengo as module
        config = module.AliengoConfig()
    else:
        from envs import a1_biped as module
        config = module.A1BipedConfig()
    frame = [
        {"name": "command", "size": 3, "scale": legged.COMMAND_SCALE.tolist(),
         "what": "vx, vy (m/s), yaw rate (rad/s), as commanded"},
        {"name": "base_ang_vel", "size": 3, "scale": legged.OBS_SCALES["ang_vel"],
         "what": "rad/s, base (IMU) frame"},
        {"name": "projected_gravity", "size": 3, "scale": 1.0,
         "what": "unit gravity vector in the base frame ((0, 0, -1) when level)"},
        {"name": "joint_pos", "size": 12, "scale": legged.OBS_SCALES["joint_pos"],
         "what": "rad, minus default_joint_pos, in joint_names order"},
        {"name": "joint_vel", "size": 12, "scale": legged.OBS_SCALES["joint_vel"],
         "what": "rad/s, in joint_names order"},
        {"name": "last_action", "size": 12, "scale": 1.0,
         "what": "the previous step's action (after clipping), unscaled"},
    ]
    assert sum(part["size"] for part in frame) == legged.PROPRIO_SIZE
    return {
        "robot": robot,
        "source": policy_meta,
        "network": {"layers": [list(k.shape) for k, _ in layers], "activation": "elu",
                    "output": "action (the Gaussian's mean)"},
        "observation": {
            "frame": frame,
            "frame_size": legged.PROPRIO_SIZE,
            "history_length": policy_meta["history_length"],
            "order": "frames oldest first, newest last; at reset every frame is the first one",
            "normalise": "clip((obs - obs_mean) / sqrt(obs_var + 1e-8), -10, 10)",
            "noise": "none at deployment (training adds uniform noise, envs/legged.py NOISE)",
        },
        "action": {
            "size": policy_meta["action_size"],
            "clip": config.action_clip,
            "scale": policy_meta["action_scale"],
            "target": "q_target = default_joint_pos + scale * clip(action)",
        },
        "joint_names": list(module.JOINT_NAMES),
        "default_joint_pos": module.DEFAULT_JOINT_POS.tolist(),
        "pd": {"kp": config.kp, "kd": config.kd,
               "torque": "tau = kp (q_target - q) - kd qdot, clipped to the motor limits, at the "
                         "physics rate",
               "physics_dt": config.sim_dt, "substeps_per_action": config.decimation},
        "control_dt": policy_meta["control_dt"],
    }


def export(policy_path: str, out_dir: str) -> tuple[str, str]:
    policy = load_policy(policy_path)
    os.makedirs(out_dir, exist_ok=True)
    arrays = {"obs_mean": policy.obs_mean, "obs_var": policy.obs_var}
    for i, (kernel, bias) in enumerate(policy.layers):
        arrays[f"layer_{i}_kernel"], arrays[f"layer_{i}_bias"] = kernel, bias
    npz_path = os.path.join(out_dir, "policy.npz")
    json_path = os.path.join(out_dir, "policy.json")
    np.savez(npz_path, **arrays)
    with open(json_path, "w") as f:
        json.dump(manifest(policy.meta, policy.layers), f, indent=2)
    return npz_path, json_path


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("policy", help="a policy.npz written by a training script")
    parser.add_argument("--out-dir", default=None, help="default: export/ beside the policy")
    args = parser.parse_args(argv)
    out_dir = args.out_dir or os.path.join(os.path.dirname(os.path.abspath(args.policy)), "export")
    try:
        npz_path, json_path = export(args.policy, out_dir)
    except PolicyFileError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(f"wrote {npz_path} and {json_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
