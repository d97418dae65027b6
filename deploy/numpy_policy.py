"""Run an exported policy (export_policy.py's policy.npz + policy.json) with NumPy only.

Copy this file and the two exported files to the robot's computer. The controller builds
each observation frame as policy.json's "observation" says, keeps the last history_length
frames, and calls `act`; the action maps to joint targets as its "action" entry says.

    policy = NumpyPolicy("export/policy.npz", "export/policy.json")
    action = policy.act(observation)          # (obs_size,) -> (12,)
    q_target = policy.joint_targets(action)   # rad, in policy.manifest["joint_names"] order

As a program it checks an export on the robot's computer: it loads the pair, prints the
action for the start-up observation of a level robot standing still, and times the forward
pass (it writes nothing):

    python deploy/numpy_policy.py export/ --steps 1000
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
import zipfile
from typing import Annotated, Optional

import numpy as np

try:  # the command line only: NumpyPolicy needs NumPy alone
    import tyro
except ImportError:  # pragma: no cover
    tyro = None


class ExportFileError(ValueError):
    """A missing or malformed policy.npz / policy.json: the message names the file and why."""


def _read_arrays(npz_path: str) -> dict:
    """policy.npz's arrays as float64, each numeric and finite (allow_pickle=False: pickled
    entries are refused, as a file from elsewhere could run code when unpickled)."""
    if not os.path.isfile(npz_path):
        raise ExportFileError(f"no policy file at {npz_path} (run export_policy.py first)")
    if not zipfile.is_zipfile(npz_path):
        raise ExportFileError(f"{npz_path} is not a .npz archive")
    arrays = {}
    try:
        with np.load(npz_path, allow_pickle=False) as data:
            for key in data.files:
                try:
                    value = data[key]
                except ValueError as error:
                    if "pickle" not in str(error):
                        raise
                    raise ExportFileError(f"{npz_path}: entry {key!r} is a pickled object, "
                                          f"not a numeric array (not read)") from None
                if value.dtype.kind not in "fiu":
                    raise ExportFileError(f"{npz_path}: array {key!r} is not numeric "
                                          f"(dtype {value.dtype})")
                if not np.all(np.isfinite(value)):
                    raise ExportFileError(f"{npz_path}: array {key!r} holds NaN or infinite "
                                          f"values")
                arrays[key] = value.astype(np.float64)
    except ExportFileError:
        raise
    except Exception as error:
        raise ExportFileError(f"{npz_path} is not a readable .npz ({type(error).__name__})"
                              ) from None
    return arrays


def _read_manifest(json_path: str) -> dict:
    """policy.json, with the entries this runner and sim2sim.py use checked present and finite."""
    if not os.path.isfile(json_path):
        raise ExportFileError(f"no manifest at {json_path} (run export_policy.py first)")
    try:
        with open(json_path) as f:
            manifest = json.load(f)
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ExportFileError(f"{json_path} is not JSON ({type(error).__name__})") from None
    if not isinstance(manifest, dict):
        raise ExportFileError(f"{json_path} is not a JSON object")
    numbers = {("action", "clip"): True, ("action", "scale"): True, ("action", "size"): True,
               ("observation", "history_length"): True, ("observation", "frame_size"): True,
               ("pd", "kp"): True, ("pd", "kd"): False, ("control_dt",): True}
    for keys, positive in numbers.items():
        value = manifest
        for key in keys:
            value = value.get(key) if isinstance(value, dict) else None
        name = ".".join(keys)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ExportFileError(f"{json_path}: {name} is missing or not a number")
        if not math.isfinite(value) or value < 0 or (positive and value == 0):
            raise ExportFileError(f"{json_path}: {name} must be a finite "
                                  f"{'positive' if positive else 'non-negative'} number, got "
                                  f"{value}")
    joints = manifest.get("default_joint_pos")
    if (not isinstance(joints, list) or not all(
            isinstance(q, (int, float)) and not isinstance(q, bool) and math.isfinite(q)
            for q in joints)):
        raise ExportFileError(f"{json_path}: default_joint_pos is missing or not a list of "
                              f"finite numbers")
    if not isinstance(manifest.get("robot"), str):
        raise ExportFileError(f"{json_path}: robot is missing")
    return manifest


def _layers(arrays: dict, prefix: str, npz_path: str) -> list:
    """[(kernel, bias), ...] stored as {prefix}0_kernel, {prefix}0_bias, ...; [] if none."""
    layers = []
    while f"{prefix}{len(layers)}_kernel" in arrays:
        i = len(layers)
        kernel, bias = arrays[f"{prefix}{i}_kernel"], arrays.get(f"{prefix}{i}_bias")
        if bias is None:
            raise ExportFileError(f"{npz_path}: {prefix}{i}_bias is missing")
        inputs = layers[-1][0].shape[1] if layers else None
        if (kernel.ndim != 2 or bias.shape != (kernel.shape[1],)
                or inputs not in (None, kernel.shape[0])):
            raise ExportFileError(f"{npz_path}: {prefix}{i} has kernel {kernel.shape} and bias "
                                  f"{bias.shape}, which do not chain")
        layers.append((kernel, bias))
    return layers


def _forward(layers, x):
    for i, (kernel, bias) in enumerate(layers):
        x = x @ kernel + bias
        if i < len(layers) - 1:
            x = np.where(x > 0, x, np.expm1(np.minimum(x, 0.0)))  # ELU
    return x


class NumpyPolicy:
    def __init__(self, npz_path: str, json_path: str):
        """Raises ExportFileError (one line) for a missing or malformed file."""
        arrays = _read_arrays(npz_path)
        self.manifest = _read_manifest(json_path)
        self.layers = _layers(arrays, "layer_", npz_path)
        if not self.layers:
            raise ExportFileError(f"{npz_path}: no layer_0_kernel (not an exported policy)")
        # a velocity estimator, when the policy has one: its output joins the network's input
        self.estimator = _layers(arrays, "estimator_layer_", npz_path)
        if "obs_mean" not in arrays or "obs_var" not in arrays:
            raise ExportFileError(f"{npz_path}: obs_mean or obs_var is missing")
        self.obs_size, self.action_size = self.layers[0][0].shape[0], self.layers[-1][0].shape[1]
        if self.estimator:
            self.obs_size = self.estimator[0][0].shape[0]
            estimate_size = self.estimator[-1][0].shape[1]
            if self.layers[0][0].shape[0] != self.obs_size + estimate_size:
                raise ExportFileError(
                    f"{npz_path}: layer_0 reads {self.layers[0][0].shape[0]} inputs, not the "
                    f"{self.obs_size} observations plus the estimator's {estimate_size} outputs")
        for name in ("obs_mean", "obs_var"):
            if arrays[name].shape != (self.obs_size,):
                raise ExportFileError(f"{npz_path}: {name} has shape {arrays[name].shape}, the "
                                      f"network's input is {self.obs_size}")
        if np.any(arrays["obs_var"] < 0):
            raise ExportFileError(f"{npz_path}: obs_var has negative variances")
        self.obs_mean, self.obs_std = arrays["obs_mean"], np.sqrt(arrays["obs_var"] + 1e-8)
        observation, action = self.manifest["observation"], self.manifest["action"]
        expected = observation["frame_size"] * observation["history_length"]
        if self.obs_size != expected or self.action_size != action["size"]:
            raise ExportFileError(
                f"{npz_path} maps {self.obs_size} observations to {self.action_size} actions; "
                f"{json_path} says {expected} ({observation['history_length']} frames of "
                f"{observation['frame_size']}) and {action['size']}")
        if len(self.manifest["default_joint_pos"]) != self.action_size:
            raise ExportFileError(f"{json_path}: default_joint_pos has "
                                  f"{len(self.manifest['default_joint_pos'])} joints, the policy "
                                  f"{self.action_size} actions")
        self.action_clip, self.action_scale = action["clip"], action["scale"]
        self.default_joint_pos = np.asarray(self.manifest["default_joint_pos"])

    def act(self, observation: np.ndarray) -> np.ndarray:
        """The deterministic action for a raw (unnormalised) observation (..., obs_size)."""
        x = np.clip((np.asarray(observation, np.float64) - self.obs_mean) / self.obs_std,
                    -10.0, 10.0)
        if self.estimator:
            x = np.concatenate([x, _forward(self.estimator, x)], axis=-1)
        return _forward(self.layers, x)

    def joint_targets(self, action: np.ndarray) -> np.ndarray:
        return self.default_joint_pos + self.action_scale * np.clip(
            action, -self.action_clip, self.action_clip)

    def standing_observation(self) -> np.ndarray:
        """The start-up observation of a level robot standing still in the default pose with no
        command: gravity (0, 0, -1) in the base frame, every other entry 0, in every frame."""
        frame = np.zeros(self.manifest["observation"]["frame_size"])
        offset = 0
        for part in self.manifest["observation"].get("frame", []):
            if part.get("name") == "projected_gravity":
                frame[offset + 2] = -1.0
            offset += int(part.get("size", 0))
        return np.tile(frame, self.manifest["observation"]["history_length"])


# ------------------------------------------------------------------ the command line


@dataclasses.dataclass
class Args:
    export_dir: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="EXPORT_DIR")]
    """folder with export_policy.py's policy.npz and policy.json"""
    steps: int = 1000
    """forward passes to time (>= 1)"""


class UserError(Exception):
    """A bad flag or file: reported as one line, exit code 2, no traceback."""


def main(args: Args) -> None:
    if not 1 <= args.steps <= 10**7:
        raise UserError(f"--steps: must be in [1, 10^7], got {args.steps}")
    if not os.path.isdir(args.export_dir):
        raise UserError(f"export_dir: {args.export_dir} is not a folder (run export_policy.py)")
    try:
        policy = NumpyPolicy(os.path.join(args.export_dir, "policy.npz"),
                             os.path.join(args.export_dir, "policy.json"))
    except ExportFileError as error:
        raise UserError(str(error)) from None
    observation = policy.standing_observation()
    action = policy.act(observation)
    started = time.perf_counter()
    for _ in range(args.steps):
        policy.act(observation)
    per_step = (time.perf_counter() - started) / args.steps
    print(f"{policy.manifest['robot']}: {policy.obs_size} observations -> {policy.action_size} "
          f"actions, {len(policy.layers)} layers; standing start-up action max |a| "
          f"{np.abs(action).max():.3f}; forward pass {per_step * 1e6:.0f} us "
          f"({args.steps} timed)")


def cli(argv: Optional[list[str]] = None) -> int:
    """The command line: the flags in argv (default sys.argv[1:]) -> exit code, 0, or 2 after
    one stderr line `error: ...` (tyro exits 2 itself on a flag it cannot parse)."""
    args = tyro.cli(Args, args=argv, description=__doc__.splitlines()[0])
    try:
        main(args)
    except UserError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(cli())
