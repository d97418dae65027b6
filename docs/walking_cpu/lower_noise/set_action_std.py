"""Copies a hinf_ppo_aliengo.py checkpoint under a new run name with the actor's action std set
to one value for every joint, so that `--resume` continues the run under that exploration
noise. The experiment of this folder (README.md): does the mean action stop overshooting the
command once the policy is trained under less noise?

    python docs/walking_cpu/lower_noise/set_action_std.py runs/walk_estlr_s3/checkpoint.npz \
        --std 0.2 --run-name walk_estlr_std20_s3
    python hinf_ppo_aliengo.py --resume runs/walk_estlr_std20_s3/checkpoint.npz \
        --iterations 620 --save-every 20

Everything else is kept: parameters, optimiser state (Adam's moments of log_std included),
normalisers, RNG, the environments' state and the metrics so far (metrics.jsonl is copied, so
the resumed run's log continues it).
"""

import dataclasses
import json
import math
import os
import shutil
import sys

import numpy as np
import tyro

REPO = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..", ".."))
sys.path.insert(0, REPO)
import run_utils  # noqa: E402
from run_utils import UserError  # noqa: E402

LOG_STD = ".params['actor']['params']['log_std']"


@dataclasses.dataclass
class Args:
    checkpoint: tyro.conf.Positional[str]
    """a checkpoint.npz written by hinf_ppo_aliengo.py"""
    std: float = 0.2
    """the action std to set for every joint (in action units: times the action scale 0.5, rad)"""
    run_name: str = "walk_estlr_std20_s3"
    """the new run, runs/{run_name}/: must not exist yet"""


def main(args: Args) -> str:
    if not args.std > 0:
        raise UserError(f"--std must be positive, got {args.std}")
    if not os.path.isfile(args.checkpoint):
        raise UserError(f"{args.checkpoint}: no such file")
    run_utils.check_run_name(args.run_name)
    run_dir = os.path.join("runs", args.run_name)
    if os.path.exists(run_dir):
        raise UserError(f"{run_dir} exists; choose another --run-name")
    try:
        with np.load(args.checkpoint, allow_pickle=False) as data:
            arrays = {key: data[key] for key in data.files}
    except (OSError, ValueError) as error:
        raise UserError(f"{args.checkpoint}: not a readable .npz ({error})") from None
    if LOG_STD not in arrays or "__args__" not in arrays:
        raise UserError(f"{args.checkpoint}: not a hinf_ppo_aliengo.py checkpoint")
    source_dir = os.path.dirname(os.path.abspath(args.checkpoint))
    print(f"action std before: {np.round(np.exp(arrays[LOG_STD]), 3).tolist()}")
    arrays[LOG_STD] = np.full_like(arrays[LOG_STD], math.log(args.std))
    run_args = json.loads(str(arrays["__args__"]))
    run_args["run_name"] = args.run_name
    arrays["__args__"] = np.array(json.dumps(run_args))
    os.makedirs(run_dir)
    np.savez(os.path.join(run_dir, "checkpoint.npz"), **arrays)
    with open(os.path.join(run_dir, "args.json"), "w") as f:
        json.dump(run_args, f, indent=2)
    metrics = os.path.join(source_dir, "metrics.jsonl")
    if os.path.isfile(metrics):
        shutil.copy(metrics, os.path.join(run_dir, "metrics.jsonl"))
    print(f"wrote {run_dir}/checkpoint.npz (iteration {int(arrays['.iteration'])}, "
          f"action std {args.std} for every joint)")
    return run_dir


if __name__ == "__main__":
    sys.exit(run_utils.run_cli(main, Args))
