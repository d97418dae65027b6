"""attack_disturber.py: the attack step's eta handling and a toy learning check, an attacker that
learns to cause more cost than a random disturber of the same force budget against a fixed
policy, its output files, SIGTERM and resume, and bad input.

Two MJX programs are compiled here (the attack and the uniform reference, 40 to 60 s each on
a 2-core CPU); the SIGTERM and resume runs reuse the attack's (JAX's persistent cache).
"""

import json
import os
import signal
import subprocess
import sys
import types
from unittest import mock

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import attack_disturber as ad
from tests import golden
from tests.golden import read_log
from tests.helpers import fresh_main
from envs.policy import attacker_force, load_attacker

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def write_policy(path, obs_size=270, robot="aliengo", hidden=16):
    """A policy.npz in the training scripts' format with all-zero weights: its action is 0, so
    the Aliengo just stands on its PD controller at the default pose."""
    prefix = "actor['params']"
    arrays = {
        f"{prefix}['MLP_0']['Dense_0']['kernel']": np.zeros((obs_size, hidden), np.float32),
        f"{prefix}['MLP_0']['Dense_0']['bias']": np.zeros(hidden, np.float32),
        f"{prefix}['MLP_0']['Dense_1']['kernel']": np.zeros((hidden, 12), np.float32),
        f"{prefix}['MLP_0']['Dense_1']['bias']": np.zeros(12, np.float32),
        f"{prefix}['log_std']": np.full(12, np.log(0.5), np.float32),
        "obs_mean": np.zeros(obs_size, np.float32),
        "obs_var": np.ones(obs_size, np.float32),
        "__meta__": np.array(json.dumps({"robot": robot, "obs_size": obs_size, "action_size": 12,
                                         "action_scale": 0.5, "actor_hidden": [hidden]})),
    }
    np.savez(path, **arrays)
    return str(path)


# ------------------------------------------------------------------------------- the update


def fake_update_inputs(T=8, N=16, P=5, **overrides):
    args = ad.Args(**{"num_envs": N, "rollout_length": T, "num_minibatches": 2,
                      "update_epochs": 2, "hidden": (16,), "max_force": 100.0, **overrides})
    networks, optimisers = ad.make_networks(args), ad.make_optimisers(args)
    (net, critic), (optimiser, critic_optimiser) = networks, optimisers
    params = net.init(jax.random.PRNGKey(0), jnp.zeros((1, P)))
    critic_params = critic.init(jax.random.PRNGKey(2), jnp.zeros((1, P)))
    ts = ad.AttackState(disturber_params=params, disturber_opt_state=optimiser.init(params),
                        critic_params=critic_params,
                        critic_opt_state=critic_optimiser.init(critic_params),
                        privileged_stats=ad.RunningStats.create(P), eta=jnp.float32(args.eta),
                        env_state=None, episode_return=jnp.zeros(N),
                        episode_length=jnp.zeros(N), iteration=jnp.int32(0),
                        rng=jax.random.PRNGKey(1))
    return args, networks, optimisers, ts


def one_step_transitions(obs, cost, force_norm, sample, log_prob):
    """Every step its own episode (done, nothing to bootstrap): the advantage is one-step."""
    zeros = jnp.zeros(cost.shape)
    return ad.Transition(privileged_obs=obs, cost=cost, force_norm=force_norm,
                         done=jnp.ones(cost.shape), value=zeros, next_value=zeros,
                         disturber_sample=sample, disturber_log_prob=log_prob)


def fake_transitions(net, params, rng, cost_of_force, T=8, N=16, P=5):
    k_obs, k_noise = jax.random.split(rng)
    obs = jax.random.normal(k_obs, (T, N, P))
    mean, log_std = net.apply(params, obs)  # the stats are fresh: normalised obs = obs
    sample = mean + jnp.exp(log_std) * jax.random.normal(k_noise, mean.shape)
    force = ad.disturbance.clip_force_norm(sample, 1.0)
    return one_step_transitions(obs, cost_of_force(force), jnp.linalg.norm(force, axis=-1),
                                sample, ad.gaussian_log_prob(sample, mean, log_std))


SCALE = 150.0  # worst_cost_to_go: 1.5 / (1 - 0.99)
# what attack_step reads of the batched env when its rollout is replaced
FAKE_BATCHED_ENV = types.SimpleNamespace(env=types.SimpleNamespace(dt=0.02, R_task_max=1.5))


def attack_step_on(args, networks, optimisers, ts, tr):
    """ad.attack_step with its rollout replaced by one that returns the transitions tr:
    (state, metrics) after the update and the eta average."""
    zeros = jnp.zeros(tr.cost.shape)
    stats = {key: zeros for key in ("done", "episode_return", "episode_length", "fell",
                                    "task_reward", "reward")}

    def rollout(args, batched_env, policy, policy_params, networks, attack_state):
        return attack_state, tr, stats

    with mock.patch.object(ad, "rollout", rollout):
        return ad.attack_step(args, FAKE_BATCHED_ENV, None, networks, optimisers, ts, None)


def test_eta_follows_sum_cost_over_sum_force_unless_fixed():
    tr = one_step_transitions(jnp.zeros((8, 16, 5)), jnp.full((8, 16), 0.6),
                              jnp.full((8, 16), 0.2), jnp.zeros((8, 16, 3)), jnp.zeros((8, 16)))
    for fixed, expected in ((False, 0.9 * 1.0 + 0.1 * 3.0), (True, 1.0)):
        args, networks, optimisers, ts = fake_update_inputs(fixed_eta=fixed)
        ts, metrics = attack_step_on(args, networks, optimisers, ts, tr)
        assert float(ts.eta) == pytest.approx(expected, rel=1e-6)
        assert bool(metrics["hinf/eta_update_skipped"]) == fixed
    # no force: the guard keeps eta
    args, networks, optimisers, ts = fake_update_inputs()
    ts, metrics = attack_step_on(args, networks, optimisers, ts,
                                 tr._replace(force_norm=jnp.zeros((8, 16))))
    assert float(ts.eta) == 1.0 and bool(metrics["hinf/eta_update_skipped"])
    # the random references learn nothing and keep eta
    for reference in (dict(disturber="uniform"),
                      dict(disturber="uniform-direction", force_magnitude=30.0)):
        args, networks, optimisers, ts = fake_update_inputs(**reference)
        before = jax.tree.leaves((ts.disturber_params, ts.critic_params))
        ts, _ = attack_step_on(args, networks, optimisers, ts, tr)
        assert float(ts.eta) == 1.0
        after = jax.tree.leaves((ts.disturber_params, ts.critic_params))
        assert all(np.array_equal(a, b) for a, b in zip(before, after))


def test_update_moves_the_disturber_towards_the_costly_direction():
    """Toy cost C = 1 + f_x (f in units of max force): the update pushes the mean towards +x."""
    args, networks, optimisers, ts = fake_update_inputs(fixed_eta=True, eta=0.2,
                                                        disturber_learning_rate=3e-3)
    net, _ = networks
    step = jax.jit(lambda ts, tr: ad.ppo_update(args, networks, optimisers, SCALE, ts,
                                                ad.training_batch(args, tr, ts.eta))[0])
    probe = jax.random.normal(jax.random.PRNGKey(7), (256, 5))

    def mean_force_x(ts):
        mean, _ = net.apply(ts.disturber_params, ts.privileged_stats.normalise(probe))
        return float(jnp.mean(mean[:, 0]))

    before = mean_force_x(ts)
    for i in range(15):
        tr = fake_transitions(net, ts.disturber_params, jax.random.PRNGKey(100 + i),
                              lambda f: 1.0 + f[..., 0])
        ts = ts.replace(privileged_stats=ad.RunningStats.create(5))  # keep obs un-normalised
        ts = step(ts, tr)
    assert abs(before) < 0.05
    assert mean_force_x(ts) > 0.3


def test_the_fixed_magnitude_reference_pushes_at_its_magnitude_in_random_directions():
    args = ad.Args(policy="p.npz", disturber="uniform-direction", force_magnitude=37.0)
    force, _, _ = ad.disturbance_force(args, None, None, jnp.zeros((4000, 5)),
                                       jax.random.PRNGKey(0))
    np.testing.assert_allclose(np.linalg.norm(np.asarray(force), axis=-1), 37.0, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(force).mean(0), 0.0, atol=1.5)  # no preferred direction


# ------------------------------------------------------------------------------- end to end

# A CI-sized attack on MJX: 30 iterations of 32 envs x 32 steps against the zero-action policy.
# That budget is 5x below what the default attacker needs (README, "Attacking a policy": with the
# eta average and learning rate 1e-3 its falls rise over 50-100 iterations of 128 x 24 steps),
# so this test holds eta low (--fixed-eta --eta 0.05) and learns at 1e-2: it checks that the
# attack's pipeline, with its GAE over C - eta ||d|| and the value function, learns to cause cost
# on the real robot. The default dynamics are tested on the physics-free toy
# (tests/test_adversarial_game.py). At vx = 0.4 m/s the standing robot is on the steep part of
# the tracking kernel, so a push raises the cost quickly.
ATTACK = dict(num_envs=32, rollout_length=32, iterations=30, hidden=(32,),
              command=(0.4, 0.0, 0.0), fixed_eta=True, eta=0.05, disturber_learning_rate=1e-2,
              save_every=10, log_every=10)


def attack_args(name, policy, **overrides):
    return ad.Args(**{**ATTACK, "policy": policy, "run_name": name, **overrides})


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    path = tmp_path_factory.mktemp("attack")
    old = os.getcwd()
    os.chdir(path)
    write_policy(path / "zero_policy.npz")
    yield path
    os.chdir(old)


@pytest.fixture(scope="module")
def attack_runs(workdir):
    fresh_main(ad.main, attack_args("attack", "zero_policy.npz"))
    fresh_main(ad.main, attack_args("uniform", "zero_policy.npz", disturber="uniform"))
    return read_log("attack"), read_log("uniform")


def test_attacker_causes_more_cost_than_a_random_disturber_of_the_same_budget(attack_runs):
    attack, uniform = attack_runs
    assert [r["iteration"] for r in attack] == list(range(1, 31))

    def late_mean(log, key):
        return float(np.mean([r[key] for r in log[-10:]]))

    assert late_mean(uniform, "hinf/force_N") == pytest.approx(50.0, abs=3.0)  # U[0, 100] N
    assert late_mean(attack, "charts/cost") > late_mean(uniform, "charts/cost") + 0.1, (
        late_mean(attack, "charts/cost"), late_mean(uniform, "charts/cost"))
    assert all(0.0 < r["hinf/force_N"] <= 100.0 for r in attack)
    assert all(r["hinf/eta"] == pytest.approx(0.05) for r in attack)  # --fixed-eta
    for key in ("charts/cost", "hinf/force_N", "charts/episode_return", "charts/task_reward",
                "charts/fall_fraction", "hinf/cost_per_force", "hinf/disturber_std",
                "charts/steps_per_s"):
        assert key in attack[-1]
    # and as it did when recorded (tests/golden.py): refactors keep the numbers
    golden.assert_matches("attack_zero_policy", attack)


def test_the_attacker_file_loads_and_its_forces_respect_the_bound(attack_runs, workdir):
    attacker = load_attacker(os.path.join("runs", "attack", "attacker.npz"))
    meta = attacker.meta
    assert meta["robot"] == "aliengo" and meta["max_force"] == 100.0
    assert meta["policy"] == "zero_policy.npz" and meta["iteration"] == 30
    assert meta["eta"] == pytest.approx(0.05) and meta["hidden"] == [32]
    assert attacker.output_size == 3
    with open(os.path.join("runs", "attack", "args.json")) as f:
        assert json.load(f)["max_force"] == 100.0  # the robot's default, resolved
    obs = attacker.obs_mean + 3.0 * np.sqrt(attacker.obs_var) * np.random.default_rng(0).normal(
        size=(512, attacker.input_size)).astype(np.float32)
    for rng in (None, jax.random.PRNGKey(0)):
        force = np.asarray(attacker_force(attacker, jnp.asarray(obs), rng))
        assert force.shape == (512, 3) and np.isfinite(force).all()
        assert np.linalg.norm(force, axis=-1).max() <= 100.0 + 1e-3
    assert np.linalg.norm(force, axis=-1).mean() > 10.0  # it does push


def test_sigterm_saves_and_the_attack_resumes(attack_runs, workdir, monkeypatch):
    """A SIGTERM during the attack (sent to this process in its second iteration) stops it
    after that iteration with the checkpoint and attacker.npz saved; --resume continues it.
    (During the first iteration, the compile, a signal ends the process at once:
    tests/test_hinf_ppo.py.)"""
    real_make_attack_step = ad.make_attack_step

    def make_signalling_attack_step(*a):
        step = real_make_attack_step(*a)

        def signalling(ts, policy_params):
            ts, metrics = step(ts, policy_params)
            if int(ts.iteration) == 2:
                os.kill(os.getpid(), signal.SIGTERM)  # the script's handler asks it to stop
            return ts, metrics

        return signalling

    monkeypatch.setattr(ad, "make_attack_step", make_signalling_attack_step)
    previous = signal.getsignal(signal.SIGTERM)
    fresh_main(ad.main, attack_args("sigterm", "zero_policy.npz", iterations=1000,
                                    save_every=1000))
    assert signal.getsignal(signal.SIGTERM) is previous  # the handlers are restored
    checkpoint = os.path.join("runs", "sigterm", "checkpoint.npz")
    with np.load(checkpoint, allow_pickle=False) as data:
        assert int(data[".iteration"]) == 2
    assert load_attacker(os.path.join("runs", "sigterm", "attacker.npz")).meta["iteration"] == 2

    monkeypatch.setattr(ad, "make_attack_step", real_make_attack_step)
    fresh_main(ad.main, ad.Args(resume=checkpoint, iterations=3))
    assert [r["iteration"] for r in read_log("sigterm")] == [1, 2, 3]
    # the resumed run continues the uninterrupted one exactly
    timing = golden.TIMING_KEYS
    for resumed, straight in zip(read_log("sigterm"), attack_runs[0][:3]):
        assert ({k: v for k, v in resumed.items() if k not in timing}
                == {k: v for k, v in straight.items() if k not in timing})


# ------------------------------------------------------------------------------- bad input


def test_missing_or_mismatched_policy_is_one_clear_line(workdir):
    write_policy(workdir / "small_obs.npz", obs_size=100)
    write_policy(workdir / "biped.npz", robot="a1_biped")
    with open("corrupt.npz", "wb") as f:
        f.write(b"not a policy")

    def error_of(**overrides):
        with pytest.raises(ad.UserError) as info:
            ad.main(ad.Args(**{**ATTACK, "run_name": "bad", **overrides}))
        return str(info.value)

    assert "no policy file at missing.npz" in error_of(policy="missing.npz")
    assert "not a policy file" in error_of(policy="corrupt.npz")
    message = error_of(policy="small_obs.npz")
    assert "observations of size 100" in message and "270" in message
    assert "--terrain" in error_of(policy="biped.npz", terrain="stairs_up")
    assert "--policy" in error_of(policy=None)
    assert "--eta" in error_of(policy="zero_policy.npz", eta=0.0)
    assert "--max-force" in error_of(policy="zero_policy.npz", max_force=-1.0)
    assert "--disturber" in error_of(policy="zero_policy.npz", disturber="wind")
    assert "--terrain" in error_of(policy="zero_policy.npz", terrain="moon")
    assert "--num-minibatches" in error_of(policy="zero_policy.npz", num_minibatches=5)
    assert not os.path.exists(os.path.join("runs", "bad"))  # nothing written before the checks

    # the command line: one line on stderr, exit code 2, no traceback
    for policy in ("missing.npz", "small_obs.npz"):
        result = subprocess.run([sys.executable, os.path.join(REPO, "attack_disturber.py"),
                                 "--policy", policy], capture_output=True, text=True, timeout=180)
        assert result.returncode == 2
        assert result.stderr.strip().startswith("error: --policy:")
        assert len(result.stderr.strip().splitlines()) == 1
        assert "Traceback" not in result.stderr + result.stdout
