"""Run an exported policy (export_policy.py's policy.npz + policy.json) with NumPy only.

Copy this file and the two exported files to the robot's computer. The controller builds
each observation frame as policy.json's "observation" says, keeps the last history_length
frames, and calls `act`; the action maps to joint targets as its "action" entry says.

    policy = NumpyPolicy("export/policy.npz", "export/policy.json")
    action = policy.act(observation)          # (obs_size,) -> (12,)
    q_target = policy.joint_targets(action)   # rad, in policy.manifest["joint_names"] order
"""

from __future__ import annotations

import json

import numpy as np


class NumpyPolicy:
    def __init__(self, npz_path: str, json_path: str):
        with np.load(npz_path, allow_pickle=False) as data:
            arrays = {k: data[k].astype(np.float64) for k in data.files}
        with open(json_path) as f:
            self.manifest = json.load(f)
        self.layers = []
        while f"layer_{len(self.layers)}_kernel" in arrays:
            i = len(self.layers)
            self.layers.append((arrays[f"layer_{i}_kernel"], arrays[f"layer_{i}_bias"]))
        self.obs_mean, self.obs_std = arrays["obs_mean"], np.sqrt(arrays["obs_var"] + 1e-8)
        action = self.manifest["action"]
        self.action_clip, self.action_scale = action["clip"], action["scale"]
        self.default_joint_pos = np.asarray(self.manifest["default_joint_pos"])

    def act(self, observation: np.ndarray) -> np.ndarray:
        """The deterministic action for a raw (unnormalised) observation (..., obs_size)."""
        x = np.clip((np.asarray(observation, np.float64) - self.obs_mean) / self.obs_std,
                    -10.0, 10.0)
        for i, (kernel, bias) in enumerate(self.layers):
            x = x @ kernel + bias
            if i < len(self.layers) - 1:
                x = np.where(x > 0, x, np.expm1(np.minimum(x, 0.0)))  # ELU
        return x

    def joint_targets(self, action: np.ndarray) -> np.ndarray:
        return self.default_joint_pos + self.action_scale * np.clip(
            action, -self.action_clip, self.action_clip)
