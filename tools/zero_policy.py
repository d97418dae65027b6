"""A policy.npz whose action is always 0: the Aliengo stands on its PD controller at the nominal
pose. The weakest policy there is, a reference target for attack_disturber.py and evaluate.py.

    python tools/zero_policy.py runs/zero_policy.npz
"""

from __future__ import annotations

import json
import os
import sys

import numpy as np

OBS_SIZE, ACTION_SIZE, HIDDEN = 270, 12, 16  # the Aliengo's actor observation and joints


def main(path: str) -> int:
    prefix = "actor['params']"
    arrays = {
        f"{prefix}['MLP_0']['Dense_0']['kernel']": np.zeros((OBS_SIZE, HIDDEN), np.float32),
        f"{prefix}['MLP_0']['Dense_0']['bias']": np.zeros(HIDDEN, np.float32),
        f"{prefix}['MLP_0']['Dense_1']['kernel']": np.zeros((HIDDEN, ACTION_SIZE), np.float32),
        f"{prefix}['MLP_0']['Dense_1']['bias']": np.zeros(ACTION_SIZE, np.float32),
        f"{prefix}['log_std']": np.full(ACTION_SIZE, np.log(0.5), np.float32),
        "obs_mean": np.zeros(OBS_SIZE, np.float32),
        "obs_var": np.ones(OBS_SIZE, np.float32),
        "__meta__": np.array(json.dumps({
            "script": "tools/zero_policy.py", "robot": "aliengo", "obs_size": OBS_SIZE,
            "action_size": ACTION_SIZE, "action_scale": 0.5, "actor_hidden": [HIDDEN],
            "activation": "elu", "history_length": 6, "control_dt": 0.02,
            "normaliser_clip": 10.0})),
    }
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    np.savez(path, **arrays)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    if len(sys.argv) != 2 or not sys.argv[1].endswith(".npz"):
        print("usage: python tools/zero_policy.py OUT.npz", file=sys.stderr)
        sys.exit(2)
    sys.exit(main(sys.argv[1]))
