"""hinf_ppo_a1_biped.py end to end: the paper's biped defaults, "ours" training for two
iterations with checkpoint, policy export and an exact resume, the uniform baseline, NaN
handling and bad input.

The algorithm's pure functions (GAE, h_t, L_Hinf, the dual and eta updates, the disturber loss)
are the Aliengo script's, copied; tests/test_hinf_ppo.py checks them. Every distinct Args
configuration compiles its own jitted train step (about a minute on a 2-core CPU), so this file
uses two: "ours" and "baseline", both at the TINY sizes.
"""

import dataclasses
import json
import os
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest

import hinf_ppo_a1_biped as hb
from tests import golden
from tests.golden import read_log
from tests.helpers import assert_resume_matches_an_uninterrupted_run, fresh_main

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

TINY = dict(num_envs=8, rollout_length=4, num_minibatches=2, update_epochs=2,
            actor_hidden=(16,), critic_hidden=(16,), save_every=1, log_every=1)
TIMING_KEYS = golden.TIMING_KEYS


def tiny(name, iterations=2, **overrides):
    return hb.Args(**{**TINY, "run_name": name, "iterations": iterations, **overrides})


def comparable(record):
    return {k: v for k, v in record.items() if k not in TIMING_KEYS}


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    """One temporary folder for the module's runs (monkeypatch.chdir, module-wide)."""
    with pytest.MonkeyPatch.context() as patch:
        path = tmp_path_factory.mktemp("biped_runs")
        patch.chdir(path)
        yield path


# ------------------------------------------------------------------------------- defaults


def test_defaults_are_the_papers_biped_settings():
    args = hb.Args()
    assert args.iterations == 10000  # Section 5.4: "10000 epochs"
    assert args.max_force == 50.0  # Section 5.4: "from 0N to 50N"
    assert args.exp_name == "hinf_ppo_a1_biped"
    assert (args.disturber, args.hinf_loss) == ("learned", True)  # "ours" by default
    # the biped comparison: ours against a random disturber over the same 0-50 N range
    assert hb.VARIANTS == {"ours": ("learned", True), "baseline": ("uniform", False)}
    baseline = hb.validate(hb.Args(variant="baseline", run_name="x"))
    assert (baseline.disturber, baseline.hinf_loss, baseline.max_force) == ("uniform", False, 50.0)
    assert not hasattr(args, "terrain")  # flat ground only
    # the env is built from the flags
    env, batched_env, *_ = hb.make_training(hb.Args(**TINY, max_force=30.0, episode_length_s=5.0))
    assert isinstance(env, hb.A1BipedEnv) and batched_env.num_envs == 8
    assert env.config.max_force == 30.0 and env.config.episode_length_s == 5.0
    assert env.config.terrain == "flat"
    assert env.observation_size == {"state": (270,), "privileged_state": (74,)}


# ------------------------------------------------------------------------------- end to end


def test_ours_trains_checkpoints_and_resumes_exactly(workdir, capsys):
    """A run stopped at 2 and resumed to 3 logs what an uninterrupted 3-iteration run logs:
    this host's golden record of it, or (without one) the run itself, exactly
    (helpers.assert_resume_matches_an_uninterrupted_run)."""
    returned = fresh_main(hb.main, tiny("split", iterations=2, variant="ours"))

    checkpoint = os.path.join("runs", "split", "checkpoint.npz")
    policy = os.path.join("runs", "split", "policy.npz")
    with np.load(checkpoint, allow_pickle=False) as data:
        assert int(data[".iteration"]) == 2
        assert json.loads(str(data["__args__"]))["variant"] == "ours"
        assert data[".episode_stood_up"].shape == (8,)
    with np.load(policy, allow_pickle=False) as data:
        meta = json.loads(str(data["__meta__"]))
        assert meta["robot"] == "a1_biped" and meta["iteration"] == 2
        assert meta["obs_size"] == 270 and meta["action_size"] == 12
        assert data["obs_mean"].shape == (270,)

    log = read_log("split")
    assert [r["iteration"] for r in log] == [1, 2]
    assert comparable({"iteration": 2, **returned}) == comparable(log[-1])  # main's return
    for record in log:
        assert 0.0 <= record["charts/stood_up"] <= 1.0
        assert 0.0 <= record["charts/r_ori"] <= 1.0
        assert record["charts/r_ori"] == pytest.approx(
            record["reward_terms/orientation"] / 0.02, rel=1e-5)
        assert 0.0 < record["hinf/force_N"] <= 50.0  # the learned disturber, clipped at 50 N
        for key in ("charts/fall_fraction", "charts/episode_stood_up", "charts/episode_length_s",
                    "charts/task_reward", "charts/cost", "hinf/eta", "hinf/lambda",
                    "hinf/l_hinf", "reward_terms/front_feet_contact"):
            assert key in record
    assert log[-1]["hinf/lambda"] != 1.0  # lambda moves with the H-infinity loss

    fresh_main(hb.main, hb.Args(resume=checkpoint, iterations=3))
    assert "resumed from" in capsys.readouterr().out
    resumed = read_log("split")
    assert [r["iteration"] for r in resumed] == [1, 2, 3]
    assert_resume_matches_an_uninterrupted_run("biped_ours", resumed, lambda: fresh_main(
        hb.main, tiny("straight", iterations=3, variant="ours")))


def test_baseline_is_a_uniform_random_disturber_without_hinf(workdir):
    fresh_main(hb.main, tiny("baseline", variant="baseline"))
    log = read_log("baseline")
    # magnitudes uniform in [0, 50] N from the first iteration: mean 25 N (32 samples each)
    assert all(15.0 < r["hinf/force_N"] < 35.0 for r in log)
    assert all(r["hinf/lambda"] == 1.0 for r in log)  # no H-infinity loss: lambda stays
    assert log[-1]["hinf/eta"] != 1.0  # eta still follows sum(C) / sum(||d||)
    with np.load(os.path.join("runs", "baseline", "checkpoint.npz"), allow_pickle=False) as data:
        args = json.loads(str(data["__args__"]))
    assert (args["disturber"], args["hinf_loss"], args["max_force"]) == ("uniform", False, 50.0)


def test_nan_stops_with_the_iteration_and_keeps_the_last_good_checkpoint(workdir, monkeypatch):
    real_make_train_step = hb.make_train_step

    def make_failing_train_step(*a):
        step = real_make_train_step(*a)

        def failing(ts):
            ts, metrics = step(ts)
            if int(ts.iteration) == 2:
                metrics = dict(metrics, finite=jnp.array(False))
            return ts, metrics

        return failing

    monkeypatch.setattr(hb, "make_train_step", make_failing_train_step)
    with pytest.raises(FloatingPointError, match="iteration 2"):
        fresh_main(hb.main, tiny("nan_run", iterations=3, variant="ours"))
    with np.load(os.path.join("runs", "nan_run", "checkpoint.npz"), allow_pickle=False) as data:
        assert int(data[".iteration"]) == 1


# ------------------------------------------------------------------------------- bad input


def test_bad_input_is_one_clear_line(workdir):
    def error_of(**overrides):
        with pytest.raises(hb.UserError) as info:
            hb.validate(hb.Args(**{**TINY, **overrides}))
        return str(info.value)

    assert "--eta" in error_of(eta=0.0)
    assert "--max-force" in error_of(max_force=-5.0)
    assert "--max-force" in error_of(max_force=0.0)  # with a disturber on
    assert "--num-minibatches" in error_of(rollout_length=5)  # T / M steps per minibatch
    assert "--num-devices" in error_of(num_devices=-1)
    assert "--episode-length-s" in error_of(episode_length_s=0.0)
    assert "--disturber" in error_of(disturber="wind")
    # the quadruped's ablations are not biped variants (Section 5.4 compares two)
    message = error_of(variant="ours-no-hinf")
    assert "--variant" in message and "ours, baseline" in message

    with open("corrupt.npz", "wb") as f:
        f.write(b"not a checkpoint")
    with pytest.raises(hb.UserError, match="not a checkpoint"):
        hb.main(hb.Args(resume="corrupt.npz"))
    with pytest.raises(hb.UserError, match="no checkpoint"):
        hb.main(hb.Args(resume="missing.npz"))
    # an Aliengo run's checkpoint (its args have terrain flags) is refused, not misread
    aliengo_args = {**dataclasses.asdict(hb.Args()), "exp_name": "hinf_ppo_aliengo",
                    "terrain": "curriculum", "terrain_difficulty": 0.5}
    np.savez("aliengo.npz", __args__=np.array(json.dumps(aliengo_args)))
    with pytest.raises(hb.UserError, match="not a checkpoint written by this script"):
        hb.main(hb.Args(resume="aliengo.npz"))

    # and the command line turns them into one line on stderr, exit code 2
    for flags in (["--eta", "0"], ["--variant", "ours-no-disturber"]):
        result = subprocess.run([sys.executable, os.path.join(REPO, "hinf_ppo_a1_biped.py"),
                                 *flags], capture_output=True, text=True, timeout=120)
        assert result.returncode == 2
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: --")
        assert "Traceback" not in result.stderr + result.stdout
