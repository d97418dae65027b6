"""Slow learning check (python -m pytest --run-slow): PPO without a disturber on flat ground,
on this 2-core CPU (about 10 minutes), must lift the tracking (task) reward clearly above the
random policy's and keep the robot up far longer. The measured curve is in the README."""

import json
import os

import numpy as np
import pytest

import hinf_ppo_aliengo as hp


@pytest.mark.slow
def test_ppo_without_disturber_learns_to_track_on_flat_ground(tmp_path, monkeypatch):
    """Measured margins, last 25 iterations against the first 25: +0.13 and +0.19 (seeds 1
    and 2); +0.06 and +0.08 when the height samples repeated the base height (see
    envs/aliengo.py), which this threshold rejects."""
    monkeypatch.chdir(tmp_path)
    hp.main(hp.Args(disturber="none", hinf_loss=False, terrain="flat", num_envs=64,
                    rollout_length=48, iterations=300, save_every=300, log_every=25,
                    run_name="learning"))
    with open(os.path.join("runs", "learning", "metrics.jsonl")) as f:
        log = [json.loads(line) for line in f]
    task = np.array([r["charts/task_reward"] for r in log])
    length = np.array([r["charts/episode_length_s"] or np.nan for r in log])
    first, last = task[:25].mean(), task[-25:].mean()  # the first iterations: a random policy
    assert last > first + 0.1, (first, last)
    assert np.nanmean(length[-25:]) > 2.0 * np.nanmean(length[:25])
