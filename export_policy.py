"""Export a trained policy for a robot's computer: plain arrays and a JSON manifest, no JAX.

    python export_policy.py runs/NAME/policy.npz                 # -> runs/NAME/export/
    python export_policy.py docs/FOLDER/policy.npz               # -> runs/export__FOLDER/
    python export_policy.py runs/NAME/policy.npz --out-dir deploy_aliengo

Writes `policy.npz` (layer_0_kernel, layer_0_bias, ..., obs_mean, obs_var: float32 arrays; with
a velocity estimator also estimator_layer_0_kernel, ...) and
`policy.json`, the contract a robot-side controller implements: the observation layout (names,
sizes, scales, order, history), the action scale and clip, default joint positions in the
joint order, Kp / Kd, and the control rate. `deploy/numpy_policy.py` runs the pair with NumPy
only. Not ONNX: an MLP this small is clearer, and checkable by anyone, as plain arrays with
a ten-line forward pass, and the robot then needs nothing but NumPy.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import tempfile
from typing import Annotated, Optional

import numpy as np
import tyro

from envs import legged
from envs.policy import PolicyFileError, load_policy
import run_utils
from run_utils import output_problem


def manifest(policy_meta: dict, layers, estimator=()) -> dict:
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
        **({"estimator": {
            "layers": [list(k.shape) for k, _ in estimator], "activation": "elu",
            "input": "the normalised observation",
            "output": "base linear velocity (base frame, m/s x 2.0), appended to the normalised "
                      "observation to form the network's input"}} if estimator else {}),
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


REQUIRED_META = ("history_length", "action_size", "action_scale", "control_dt")


def check_policy(policy, policy_path: str) -> None:
    """The training script's __meta__ entries the manifest states, positive and finite, and
    consistent with the network: PolicyFileError (one line) where not."""
    for key in REQUIRED_META:
        value = policy.meta.get(key)
        if (isinstance(value, bool) or not isinstance(value, (int, float))
                or not 0 < value < math.inf):
            raise PolicyFileError(f"{policy_path}: __meta__ {key} must be a positive number, "
                                  f"got {value!r}")
    expected = policy.meta["history_length"] * legged.PROPRIO_SIZE
    if policy.input_size != expected or policy.output_size != policy.meta["action_size"]:
        raise PolicyFileError(
            f"{policy_path} maps {policy.input_size} observations to {policy.output_size} "
            f"actions; its __meta__ says {expected} ({policy.meta['history_length']} frames of "
            f"{legged.PROPRIO_SIZE}) and {policy.meta['action_size']}")


def export(policy_path: str, out_dir: str) -> tuple[str, str]:
    """Writes out_dir/policy.npz and policy.json, each through a temporary file in out_dir
    renamed over the old one, so that a failed export leaves no half-written file."""
    policy = load_policy(policy_path)
    check_policy(policy, policy_path)
    arrays = {"obs_mean": policy.obs_mean, "obs_var": policy.obs_var}
    for i, (kernel, bias) in enumerate(policy.layers):
        arrays[f"layer_{i}_kernel"], arrays[f"layer_{i}_bias"] = kernel, bias
    for i, (kernel, bias) in enumerate(policy.estimator):
        arrays[f"estimator_layer_{i}_kernel"], arrays[f"estimator_layer_{i}_bias"] = kernel, bias
    text = json.dumps(manifest(policy.meta, policy.layers, policy.estimator), indent=2)
    os.makedirs(out_dir, exist_ok=True)
    npz_path = os.path.join(out_dir, "policy.npz")
    json_path = os.path.join(out_dir, "policy.json")
    umask = os.umask(0)
    os.umask(umask)
    written = []
    try:
        for path, write in ((npz_path, lambda f: np.savez(f, **arrays)),
                            (json_path, lambda f: f.write(text.encode()))):
            with tempfile.NamedTemporaryFile(dir=out_dir, prefix=".export.", suffix=".tmp",
                                             delete=False) as f:
                written.append(f.name)
                write(f)
            os.chmod(f.name, 0o666 & ~umask)  # as open() would create it, not mkstemp's 0600
        for tmp, path in zip(written, (npz_path, json_path)):
            os.replace(tmp, path)
    finally:
        for tmp in written:
            if os.path.exists(tmp):
                os.remove(tmp)
    return npz_path, json_path


@dataclasses.dataclass
class Args:
    policy: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="POLICY")]
    """a policy.npz written by a training script"""
    out_dir: Optional[str] = None
    """output folder (created with its parents); default export/ beside the policy, or
    runs/export__{folder} for a policy under the repository's docs/"""


class UserError(Exception):
    """A bad flag or file: reported as one line, exit code 2, no traceback."""


DOCS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "docs")


def default_out_dir(policy: str) -> str:
    """export/ beside the policy; for a policy committed under the repository's docs/,
    runs/export__{its folder} instead, so that an export leaves the working tree clean."""
    folder = os.path.dirname(os.path.abspath(policy))
    if os.path.commonpath([folder, DOCS]) == DOCS:
        return os.path.join("runs", f"export__{os.path.basename(folder)}")
    return os.path.join(folder, "export")


def main(args: Args) -> None:
    out_dir = default_out_dir(args.policy) if args.out_dir is None else args.out_dir
    problem = output_problem(out_dir, folder=True)
    if problem:
        raise UserError(f"--out-dir: {problem}")
    if os.path.abspath(os.path.join(out_dir, "policy.npz")) == os.path.abspath(args.policy):
        raise UserError(f"--out-dir: {out_dir} would overwrite the policy being exported; "
                        f"choose another folder")
    try:
        npz_path, json_path = export(args.policy, out_dir)
    except PolicyFileError as error:
        raise UserError(str(error)) from None
    print(f"wrote {npz_path} and {json_path}")


def cli(argv: Optional[list[str]] = None) -> int:
    """The command line: the flags in argv (default sys.argv[1:]) -> exit code, 0, or 2 after
    one stderr line `error: ...` (tyro exits 2 itself on a flag it cannot parse)."""
    args = run_utils.parse_flags(Args, argv, description=run_utils.description(__doc__))
    try:
        main(args)
    except UserError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(cli())
