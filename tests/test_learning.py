"""Slow learning check (python -m pytest --run-slow): PPO without a disturber on flat ground,
on this 2-core CPU (about 7 minutes), must lift the tracking (task) reward clearly above the
random policy's and keep the robot up far longer. The measured curve is in the README."""

import json
import os

import numpy as np
import pytest

import hinf_ppo_aliengo as hp


@pytest.mark.slow
def test_ppo_without_disturber_learns_to_track_on_flat_ground(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    hp.main(hp.Args(disturber="none", hinf_loss=False, terrain="flat", num_envs=64,
                    rollout_length=48, iterations=200, save_every=200, log_every=20,
                    run_name="learning"))
    with open(os.path.join("runs", "learning", "metrics.jsonl")) as f:
        log = [json.loads(line) for line in f]
    task = np.array([r["task_reward"] for r in log])
    length = np.array([r["episode_length_s"] or np.nan for r in log])
    first, last = task[:10].mean(), task[-20:].mean()  # the first iterations: a random policy
    assert last > first + 0.05, (first, last)
    assert np.nanmean(length[-20:]) > 2.0 * np.nanmean(length[:10])
