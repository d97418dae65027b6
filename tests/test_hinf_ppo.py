"""hinf_ppo_aliengo.py: advantage estimation, the H-infinity pieces against hand values, a
disturber that learns, and the script end to end (the ours variant, checkpoint, resume,
determinism, NaN and bad input; the other variants in test_hinf_ppo_variants.py)."""

import json
import os
import signal
import subprocess
import sys
import time
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import State

from envs import AliengoEnv

import hinf_ppo_a1_biped as hp_biped
import hinf_ppo_aliengo as hp
import run_utils
from tests.golden import read_log
from tests.helpers import assert_resume_matches_an_uninterrupted_run, fresh_main, gae_reference

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# ------------------------------------------------------------------------------- GAE


def test_gae_matches_a_python_loop_with_falls_and_time_outs():
    rng = np.random.default_rng(0)
    T, N = 9, 4
    rewards = rng.normal(size=(T, N))
    values = rng.normal(size=(T, N))
    dones = np.zeros((T, N))
    dones[3, 0] = dones[6, 1] = dones[2, 2] = dones[7, 2] = 1.0
    fell = np.zeros((T, N))
    fell[3, 0] = fell[7, 2] = 1.0  # the others are time-outs: they bootstrap
    final_values = rng.normal(size=(T, N))  # V of each step's own successor state
    next_values = final_values * (1.0 - fell)
    adv, returns = hp.gae(*map(jnp.asarray, (rewards, values, next_values, dones)), 0.99, 0.95)
    expected = gae_reference(rewards, values, next_values, dones, 0.99, 0.95)
    np.testing.assert_allclose(np.asarray(adv), expected, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(returns), expected + values, rtol=1e-5, atol=1e-5)
    # a fall: A = r - V(s); a time-out: A = r + gamma V(s_final) - V(s)
    assert float(adv[3, 0]) == pytest.approx(rewards[3, 0] - values[3, 0], rel=1e-5)
    assert float(adv[6, 1]) == pytest.approx(
        rewards[6, 1] + 0.99 * final_values[6, 1] - values[6, 1], rel=1e-5)
    # the same function serves the cost
    cost_adv, _ = hp.gae(*map(jnp.asarray, (rewards**2, values, next_values, dones)), 0.9, 0.95)
    np.testing.assert_allclose(
        np.asarray(cost_adv), gae_reference(rewards**2, values, next_values, dones, 0.9, 0.95),
        rtol=1e-5, atol=1e-5)


# ------------------------------------------------------------------------------- rollout


class WalkEnv:
    """Physics-free stand-in for the rollout: x moves by the action's first entry; an
    episode lasts 3 steps from a random start step and ends as a fall where x > 0 (else a
    time-out). The privileged observation [x, step, level] follows from the last one and the
    action, so the successor of every step is known. With the curriculum, a robot goes up a
    level where x > 0.5 and down where x < -0.5; reset draws start at x = level / 10."""

    action_size = 2
    observation_size = {"state": (2,), "privileged_state": (3,)}
    terrain_map = types.SimpleNamespace(num_levels=5)
    episode_steps = 3

    def __init__(self, curriculum):
        self.curriculum = curriculum

    def state_at(self, x, step, level):
        info = {"episode_step": step, "terrain_level": level, "terrain_column": jnp.int32(0),
                "disturbance": jnp.zeros(3), "fell": jnp.float32(0.0),
                "cost": jnp.float32(0.0), "task_reward": jnp.float32(0.0),
                "stood_up": jnp.float32(0.0)}  # the biped script logs it
        obs = {"state": jnp.stack([x, step]), "privileged_state": jnp.stack([x, step, level])}
        return State(pipeline_state=x, obs=obs, reward=jnp.float32(0.0),
                     done=jnp.float32(0.0), metrics={}, info=info)

    def reset_on_tile(self, rng, level, column):
        start = jax.random.randint(rng, (), 0, 3).astype(jnp.float32)
        return self.state_at(level / 10.0, start, jnp.asarray(level, jnp.float32))

    def reset(self, rng):
        return self.reset_on_tile(rng, jax.random.randint(rng, (), 0, 5), 0)

    def step(self, state, action):
        x = state.pipeline_state + action[0]
        step = state.info["episode_step"] + 1.0
        new = self.state_at(x, step, state.info["terrain_level"])
        done = (step >= 3.0).astype(jnp.float32)
        info = {**new.info, "fell": done * (x > 0.0), "cost": jnp.abs(x),
                "disturbance": state.info["disturbance"]}  # the force it was given, as logged
        return new.replace(reward=x, done=done, info=info)

    def curriculum_move(self, state):
        x = state.pipeline_state
        return jnp.where(x > 0.5, 1, jnp.where(x < -0.5, -1, 0))

    # the Aliengo env's reset pool and its pick by curriculum move, on this env's levels
    CURRICULUM_MOVES = AliengoEnv.CURRICULUM_MOVES
    reset_pool = AliengoEnv.reset_pool
    restart_states = AliengoEnv.restart_states


@pytest.mark.parametrize("script, curriculum",
                         [(hp, False), (hp, True), (hp_biped, False)],
                         ids=["aliengo-flat", "aliengo-curriculum", "a1-biped"])
def test_rollout_values_are_the_critics_of_each_state_and_its_successor(script, curriculum):
    """V(s_t+1) of each step is reused as the next step's V(s_t), and where an episode ends
    the fresh draw's values are used: every stored V and V_cost must still equal the critics
    of the stored state, and next values those of the step's own successor (after a fall: V 0,
    V_cost the absorbing maximum).
    Both training scripts (the biped's has no curriculum)."""
    env = WalkEnv(curriculum)
    args = script.Args(num_envs=6, rollout_length=9, actor_hidden=(8,), critic_hidden=(8,),
                       init_action_std=1.0, num_devices=1)
    batched = script.BatchedEnv(env, args.num_envs)
    networks = script.make_networks(args, env)
    optimiser = script.make_optimiser()(learning_rate=1e-3)
    ts, _ = script.init_train_state(args, batched, networks, (optimiser, optimiser),
                                    run_utils.make_mesh(args.num_devices, args.num_envs))
    start = ts.env_state  # its observation shows the clock: match the spread starts
    ts = ts.replace(env_state=jax.vmap(env.state_at)(
        start.pipeline_state, start.info["episode_step"], start.info["terrain_level"]))
    ts = ts.replace(privileged_stats=ts.privileged_stats.update(  # a non-trivial normaliser
        jax.random.normal(jax.random.PRNGKey(3), (2, 6, 3)) * 2.0 + 1.0))
    _, tr, _ = jax.jit(lambda ts: script.rollout(args, batched, networks, ts))(ts)

    def critics(privileged_obs):
        privileged_obs_norm = ts.privileged_stats.normalise(privileged_obs)
        return (networks.critic.apply(ts.params["critic"], privileged_obs_norm),
                script.worst_cost_to_go(args)
                * networks.cost_critic.apply(ts.params["cost_critic"], privileged_obs_norm))

    done, fell = np.asarray(tr.done), np.asarray(tr.reward > 0) * np.asarray(tr.done)
    assert 0 < fell.sum() < done.sum()  # falls and time-outs both occur
    value, cost_value = critics(tr.privileged_obs)
    np.testing.assert_allclose(tr.value, value, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(tr.cost_value, cost_value, rtol=1e-5, atol=1e-6)
    successor = tr.privileged_obs + jnp.stack(
        [tr.action[..., 0], jnp.ones_like(tr.reward), jnp.zeros_like(tr.reward)], axis=-1)
    next_value, next_cost_value = critics(successor)
    np.testing.assert_allclose(tr.next_value, next_value * (1 - fell), rtol=1e-5, atol=1e-6)
    # a fall: the absorbing state of maximum cost, C_max / (1 - gamma_2) = 1.5 / 0.01
    np.testing.assert_allclose(tr.next_cost_value,
                               np.where(fell > 0, 150.0, next_cost_value), rtol=1e-5, atol=1e-4)
    # a step after an episode end starts from a fresh draw (step count and x jump)
    restarted = done[:-1] > 0
    assert np.all(np.asarray(tr.privileged_obs[1:, :, 1])[restarted] < 3.0)
    if curriculum:  # the draw on the level the episode earned (from the rollout's first level)
        x_end = np.asarray(successor[:-1, :, 0])[restarted]
        level_start = np.broadcast_to(np.asarray(tr.privileged_obs[0, :, 2]), restarted.shape)
        level_next = np.asarray(tr.privileged_obs[1:, :, 2])[restarted]
        move = np.where(x_end > 0.5, 1, np.where(x_end < -0.5, -1, 0))
        expected = np.maximum(level_start[restarted] + move, 0)
        on_map = expected < 5  # clearing the top level sends a robot to a random level
        np.testing.assert_array_equal(level_next[on_map], expected[on_map])


# ------------------------------------------------------------------------------- H-infinity


def test_hinf_term_and_its_clipped_surrogate_by_hand():
    h = hp.hinf_term(eta=2.0, force_norm=jnp.array([0.5, 0.1]), cost=jnp.array([0.3, 1.0]),
                     cost_value=jnp.array([1.0, 2.0]), next_cost_value=jnp.array([0.8, 0.0]))
    # 2 x 0.5 - 0.3 + 1.0 - 0.8 = 0.9;  2 x 0.1 - 1.0 + 2.0 - 0.0 = 1.2
    np.testing.assert_allclose(np.asarray(h), [0.9, 1.2], rtol=1e-6)
    # ratios 1.5 and 0.5 clip to 1.2 and 0.8: mean(min(1.35, 1.08), min(0.6, 0.96)) = 0.84
    l_hinf = hp.hinf_surrogate(jnp.array([1.5, 0.5]), h, 0.2)
    assert float(l_hinf) == pytest.approx(0.84, rel=1e-6)
    # at ratio 1 the surrogate is the plain mean of h_t (what the dual step uses)
    assert float(hp.hinf_surrogate(jnp.ones(2), h, 0.2)) == pytest.approx(1.05, rel=1e-6)


def cost_transitions(script=hp, T=6, N=3, seed=0):
    """A rollout's cost fields, (T, N) each, with an episode end; the rest is left empty."""
    rng = np.random.default_rng(seed)
    done = np.zeros((T, N), np.float32)
    done[2, 0] = done[4, 1] = 1.0
    fields = dict(cost=rng.uniform(0, 1.5, (T, N)), cost_value=rng.uniform(0, 150, (T, N)),
                  next_cost_value=rng.uniform(0, 150, (T, N)),
                  force_norm=rng.uniform(0, 1, (T, N)), done=done)
    empty = {name: None for name in script.Transition._fields if name not in fields}
    arrays = {name: jnp.asarray(value, jnp.float32) for name, value in fields.items()}
    return script.Transition(**arrays, **empty)


@pytest.mark.parametrize("script", [hp, hp_biped], ids=["aliengo", "a1-biped"])
def test_hinf_term_gae_is_h_at_lambda_zero_and_sums_the_cost_differences_above(script):
    tr, eta = cost_transitions(script), 2.0
    args = script.Args(cost_gamma=0.99, hinf_gae_lambda=0.0)
    h = script.hinf_term(eta, tr.force_norm, tr.cost, tr.cost_value, tr.next_cost_value)
    np.testing.assert_allclose(script.hinf_term_gae(eta, tr, args), h, rtol=1e-5, atol=1e-4)
    # lambda 0.9, by hand: h_t = eta ||d_t|| - (1 - g) V(s_t+1) - sum_k (g l)^k delta_t+k,
    # the sum stopping at the episode's end
    g, lam = 0.99, 0.9
    c, v, v_next, d, done = (np.asarray(x, np.float64) for x in (
        tr.cost, tr.cost_value, tr.next_cost_value, tr.force_norm, tr.done))
    delta = c + g * v_next - v
    expected = np.zeros_like(c)
    T, N = c.shape
    for n in range(N):
        for t in range(T):
            total, weight = 0.0, 1.0
            for k in range(t, T):
                total += weight * delta[k, n]
                if done[k, n]:
                    break
                weight *= g * lam
            expected[t, n] = eta * d[t, n] - (1 - g) * v_next[t, n] - total
    got = script.hinf_term_gae(eta, tr, script.Args(cost_gamma=g, hinf_gae_lambda=lam))
    np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-3)
    assert not np.allclose(expected, h, atol=1.0)  # the sum changes it


@pytest.mark.parametrize("script", [hp, hp_biped], ids=["aliengo", "a1-biped"])
def test_actor_sees_the_gae_term_while_lambda_keeps_the_per_step_h(script):
    tr = cost_transitions(script)
    zeros = jnp.zeros_like(tr.cost)
    tr = tr._replace(reward=zeros, value=zeros, next_value=zeros, obs=zeros, privileged_obs=zeros,
                     action=zeros, log_prob=zeros, action_mean=zeros)
    batch_0, h_0, _ = script.training_batch(
        script.Args(disturber="curriculum", hinf_gae_lambda=0.0), tr, 2.0)
    batch_g, h_g, _ = script.training_batch(
        script.Args(disturber="curriculum", hinf_gae_lambda=0.95), tr, 2.0)
    np.testing.assert_allclose(h_g, h_0)  # the dual step's raw h_t is unchanged
    np.testing.assert_allclose(batch_0.h, script.standardise(h_0), rtol=1e-5, atol=1e-5)
    expected = script.standardise(script.hinf_term_gae(2.0, tr,
                                                       script.Args(hinf_gae_lambda=0.95)))
    np.testing.assert_allclose(batch_g.h, expected, rtol=1e-5, atol=1e-5)
    assert not np.allclose(batch_g.h, batch_0.h, atol=0.1)


def test_the_aliengo_actor_sees_the_gae_term_by_default():
    """The Aliengo script's default actor term is the GAE form at 0.95 (docs/paper-readings.md,
    6); the biped's stays the paper's one-step h_t until measured there."""
    tr = cost_transitions(hp)
    zeros = jnp.zeros_like(tr.cost)
    tr = tr._replace(reward=zeros, value=zeros, next_value=zeros, obs=zeros, privileged_obs=zeros,
                     action=zeros, log_prob=zeros, action_mean=zeros)
    batch, h, _ = hp.training_batch(hp.Args(disturber="curriculum"), tr, 2.0)
    gae_term = hp.hinf_term_gae(2.0, tr, hp.Args(hinf_gae_lambda=0.95))
    np.testing.assert_allclose(batch.h, hp.standardise(gae_term), rtol=1e-5, atol=1e-5)
    batch_biped, h_biped, _ = hp_biped.training_batch(
        hp_biped.Args(disturber="curriculum"), tr._replace(
            obs=zeros, privileged_obs=zeros), 2.0)
    np.testing.assert_allclose(batch_biped.h, hp_biped.standardise(h_biped), rtol=1e-5,
                               atol=1e-5)


@pytest.mark.parametrize("script", [hp, hp_biped], ids=["aliengo", "a1-biped"])
def test_lambda_dual_step_stays_in_zero_to_lambda_max(script):
    assert float(script.dual_update(1.0, 0.5, 0.1, 10.0)) == pytest.approx(0.95)  # holds
    assert float(script.dual_update(1.0, -1.0, 0.1, 10.0)) == pytest.approx(1.1)  # violated
    assert float(script.dual_update(1.0, 20.0, 0.1, 10.0)) == 0.0  # clipped at zero
    assert float(script.dual_update(9.9, -5.0, 0.1, 10.0)) == 10.0  # and at lambda_max


def test_eta_moves_towards_cost_over_force_and_skips_without_force():
    eta, skipped = hp.eta_update(1.0, cost_sum=30.0, force_norm_sum=10.0, num_steps=100,
                                 min_mean_force_norm=1e-3)
    assert float(eta) == pytest.approx(0.9 * 1.0 + 0.1 * 3.0) and not bool(skipped)
    eta, skipped = hp.eta_update(1.0, 30.0, 0.0, 100, 1e-3)
    assert float(eta) == 1.0 and bool(skipped)
    # repeated updates converge to sum(C) / sum(||d||)
    eta = 1.0
    for _ in range(100):
        eta, _ = hp.eta_update(eta, 30.0, 10.0, 100, 1e-3)
    assert float(eta) == pytest.approx(3.0, rel=1e-3)


def tiny_loss_inputs(hinf):
    args = hp.Args(actor_hidden=(8,), critic_hidden=(8,), hinf_loss=hinf, num_envs=4,
                   num_minibatches=1, velocity_estimator=False)  # (its loss: its own tests)
    env_sizes = {"state": 6, "privileged_state": 5}

    class Env:  # just what make_networks reads
        action_size = 2

    networks = hp.make_networks(args, Env())
    k = jax.random.split(jax.random.PRNGKey(0), 8)
    params = {"actor": networks.actor.init(k[0], jnp.zeros((1, 6))),
              "critic": networks.critic.init(k[1], jnp.zeros((1, 5))),
              "cost_critic": networks.cost_critic.init(k[2], jnp.zeros((1, 5)))}
    B = 16
    batch = hp.Batch(
        obs=jax.random.normal(k[3], (B, 6)), privileged_obs=jax.random.normal(k[4], (B, 5)),
        action=jax.random.normal(k[5], (B, 2)), log_prob=-2.0 * jnp.ones(B),
        action_mean=jnp.zeros((B, 2)), action_log_std=jnp.zeros((B, 2)),
        value=jnp.zeros(B), returns=jnp.ones(B), advantage=jax.random.normal(k[6], (B,)),
        cost_value=jnp.zeros(B), cost_returns=jnp.ones(B), h=jax.random.normal(k[7], (B,)))
    stats = (hp.RunningStats.create(env_sizes["state"]),
             hp.RunningStats.create(env_sizes["privileged_state"]))
    return params, batch, networks, stats, args


def test_hinf_term_is_absent_with_no_hinf_loss():
    def loss(hinf, lam):
        params, batch, networks, stats, args = tiny_loss_inputs(hinf)
        return float(hp.actor_critic_loss(params, batch, networks, stats, lam, args)[0])

    assert loss(False, 0.0) == loss(False, 100.0)
    assert loss(True, 0.0) != pytest.approx(loss(True, 100.0))


# ------------------------------------------------------------------------------- end to end

# Flat floor: each configuration compiles for about a minute here, the map adds 20% to that;
# one run below trains on the curriculum map.
TINY = dict(num_envs=8, rollout_length=4, num_minibatches=2, update_epochs=2,
            actor_hidden=(16,), critic_hidden=(16,), save_every=1, log_every=1, terrain="flat")


def tiny(name, iterations=2, **overrides):
    return hp.Args(**{**TINY, "run_name": name, "iterations": iterations, **overrides})


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    path = tmp_path_factory.mktemp("runs")
    old = os.getcwd()
    os.chdir(path)
    yield path
    os.chdir(old)


# the Aliengo env end to end (each variant's semantics on WalkEnv: test_hinf_ppo_variants.py)
VARIANT_FLAGS = {
    "ours": {"variant": "ours"},
    "ours-on-the-map": {"variant": "ours", "terrain": "curriculum"},
}


def check_variant_run(name):
    """A 2-iteration run of VARIANT_FLAGS[name] wrote its files and logged what it should."""
    checkpoint = os.path.join("runs", name, "checkpoint.npz")
    policy = os.path.join("runs", name, "policy.npz")
    assert os.path.isfile(checkpoint) and os.path.isfile(policy)
    with np.load(policy, allow_pickle=False) as data:
        meta = json.loads(str(data["__meta__"]))
        assert meta["iteration"] == 2 and data["obs_mean"].shape == (270,)
    log = read_log(name)
    assert [r["iteration"] for r in log] == [1, 2]
    assert all(r["hinf/force_N"] > 1.0 for r in log)  # the learned disturber pushes
    assert log[-1]["hinf/lambda"] != 1.0  # and lambda takes its dual steps
    levels = [r["charts/terrain_level"] for r in log]  # the mean curriculum level, logged
    if VARIANT_FLAGS[name].get("terrain") == "curriculum":
        assert all(0.0 <= level <= 9.0 for level in levels) and max(levels) > 0.0
    else:
        assert levels == [0.0, 0.0]
    return checkpoint


def test_ours_trains_checkpoints_resumes_and_matches_an_uninterrupted_run(workdir):
    """The other variants: test_hinf_ppo_variants.py. Same seed, same metrics: a run stopped
    at 2 and resumed to 3 logs what an uninterrupted 3-iteration run logs. That run is this
    host's golden record (tests/golden.py, to float32 round-off); on a host without one it is
    run here and must match exactly."""
    fresh_main(hp.main, tiny("ours", **VARIANT_FLAGS["ours"]))
    checkpoint = check_variant_run("ours")
    with open(os.path.join("runs", "ours", "args.json")) as f:
        started_with = f.read()
    # a setting the checkpoint's run cannot honour is refused, not silently ignored
    with pytest.raises(hp.UserError, match="--num-envs 16 differs from the checkpoint's 8"):
        hp.main(hp.Args(resume=checkpoint, iterations=3, num_envs=16))
    fresh_main(hp.main, hp.Args(resume=checkpoint, iterations=3))
    with open(os.path.join("runs", "ours", "args.json")) as f:
        assert f.read() == started_with  # the run's record of how it started is kept
    resumed = read_log("ours")
    assert [r["iteration"] for r in resumed] == [1, 2, 3]
    assert_resume_matches_an_uninterrupted_run("aliengo_ours_flat", resumed, lambda: fresh_main(
        hp.main, tiny("straight", iterations=3, variant="ours")))


def test_another_seed_trains_another_run():
    """The seed reaches every draw (initial networks, env starts, actions, pushes): one
    iteration of `ours` on WalkEnv logs other numbers with another seed, the same with the
    same seed."""
    def first_iteration(seed):
        args = hp.validate(hp.Args(variant="ours", seed=seed, iterations=1, num_envs=16,
                                   rollout_length=4, num_minibatches=2, update_epochs=1,
                                   actor_hidden=(8,), critic_hidden=(8,),
                                   velocity_estimator=False, num_devices=1, run_name="seed"))
        batched, networks, optimisers, ts, _ = walk_training(args)
        _, metrics = jax.jit(lambda ts: hp.train_step(args, batched, networks, optimisers, ts))(ts)
        return {k: float(v) for k, v in jax.device_get(metrics).items()}

    one, again, other = first_iteration(1), first_iteration(1), first_iteration(2)
    assert one == again
    for key in ("losses/value_loss", "losses/ppo_objective", "hinf/force_N", "charts/reward"):
        assert one[key] != other[key], key


def test_nan_stops_with_the_iteration_and_keeps_the_last_good_checkpoint(workdir, monkeypatch):
    """main's loop on WalkEnv (the handling is the script's, not the env's): a non-finite
    iteration 2 stops the run naming it, and the checkpoint stays at iteration 1."""
    monkeypatch.setattr(hp, "make_training", walk_make_training(hp))
    real_make_train_step = hp.make_train_step

    def make_failing_train_step(*a):
        step = real_make_train_step(*a)

        def failing(ts):
            ts, metrics = step(ts)
            if int(ts.iteration) == 2:
                metrics = dict(metrics, finite=jnp.array(False))
            return ts, metrics

        return failing

    monkeypatch.setattr(hp, "make_train_step", make_failing_train_step)
    with pytest.raises(FloatingPointError, match="iteration 2"):
        fresh_main(hp.main, tiny("nan_run", iterations=3, variant="ours",
                                 velocity_estimator=False))
    with np.load(os.path.join("runs", "nan_run", "checkpoint.npz"), allow_pickle=False) as data:
        assert int(data[".iteration"]) == 1


def test_bad_input_is_one_clear_line(workdir):
    def error_of(**overrides):
        with pytest.raises(hp.UserError) as info:
            hp.validate(hp.Args(**{**TINY, **overrides}))
        return str(info.value)

    assert "--eta" in error_of(eta=0.0)
    assert "--eta" in error_of(eta=-1.0)
    assert "--max-force" in error_of(max_force=-5.0)
    assert "--num-minibatches" in error_of(rollout_length=5)  # T / M steps per minibatch
    assert "--num-devices" in error_of(num_devices=-1)
    assert "--variant" in error_of(variant="best")
    assert "--disturber" in error_of(disturber="wind")
    assert "--terrain" in error_of(terrain="moon")
    assert "--terrain-difficulty" in error_of(terrain_difficulty=-0.1)
    with open("corrupt.npz", "wb") as f:
        f.write(b"not a checkpoint")
    with pytest.raises(hp.UserError, match="not a checkpoint"):
        hp.main(hp.Args(resume="corrupt.npz"))
    with pytest.raises(hp.UserError, match="no checkpoint"):
        hp.main(hp.Args(resume="missing.npz"))

    # and the command line turns them into one line on stderr, exit code 2
    for flags in (["--eta", "0"], ["--resume", "corrupt.npz"]):
        result = subprocess.run([sys.executable, os.path.join(REPO, "hinf_ppo_aliengo.py"),
                                 *flags], capture_output=True, text=True, timeout=120)
        assert result.returncode == 2
        assert result.stderr.strip().startswith("error:") and len(result.stderr.strip().splitlines()) == 1
        assert "Traceback" not in result.stderr + result.stdout


def test_a_signal_during_the_compile_ends_the_run_at_once(workdir):
    """Before the first iteration has finished nothing is trained, and a Python handler would
    run only when XLA's compile returns (minutes at the paper's size): SIGTERM ends the process
    within seconds (a watcher thread), with one line, exit code 128 + 15, and no run folder."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    flags = ["--num-envs", "6", "--rollout-length", "4", "--num-minibatches", "2",
             "--actor-hidden", "16", "--critic-hidden", "16", "--terrain", "flat",
             "--run-name", "compile_stop"]
    process = subprocess.Popen([sys.executable, os.path.join(REPO, "hinf_ppo_aliengo.py"), *flags],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                               env={**env, "TF_CPP_MIN_LOG_LEVEL": "3",
                                    "HINF_LOCO_COMPILE_CACHE": "0"})
    try:
        for line in process.stdout:
            if line.startswith("compiling"):
                break
        time.sleep(1.0)  # well inside the compile (about a minute)
        sent = time.time()
        process.send_signal(signal.SIGTERM)
        rest = process.communicate(timeout=60)[0]
        ended_after = time.time() - sent
    finally:
        process.kill()
    assert process.returncode == 128 + signal.SIGTERM
    assert ended_after < 5.0, ended_after
    assert rest.strip().splitlines() == [
        "stopped by SIGTERM before the first iteration finished; nothing was trained, and "
        "runs/compile_stop is removed"], rest
    assert not os.path.exists(os.path.join("runs", "compile_stop"))


def test_sigterm_saves_a_checkpoint_before_exit(workdir):
    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=os.path.join(REPO, ".jax_cache"),
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="1", TF_CPP_MIN_LOG_LEVEL="3")
    flags = []
    for key, value in {**TINY, "variant": "ours", "iterations": 1000, "save_every": 1000,
                       "run_name": "sigterm"}.items():
        values = value if isinstance(value, tuple) else (value,)
        flags += ["--" + key.replace("_", "-"), *map(str, values)]
    process = subprocess.Popen([sys.executable, os.path.join(REPO, "hinf_ppo_aliengo.py"), *flags],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    try:
        for line in process.stdout:
            if line.startswith("it "):
                break
        process.send_signal(signal.SIGTERM)
        output = process.communicate(timeout=120)[0]
    finally:
        process.kill()
    assert process.returncode == 0, output
    assert "checkpoint saved" in output
    with np.load(os.path.join("runs", "sigterm", "checkpoint.npz"), allow_pickle=False) as data:
        assert 1 <= int(data[".iteration"]) < 1000


def test_velocity_error_is_the_planar_speed_error_in_m_per_s():
    """charts/velocity_error from the privileged frame: command (1.0, 0) against a true base
    velocity of (1.3, 0.4, 0.1) m/s is |(0.3, 0.4)| = 0.5 m/s, whatever the observation scales."""
    from envs import aliengo, legged
    privileged = np.zeros((2, 260), np.float32)
    privileged[:, :3] = np.array([1.0, 0.0, 0.5]) * legged.COMMAND_SCALE
    privileged[:, aliengo.privileged_slice("lin_vel")] = (
        np.array([1.3, 0.4, 0.1]) * legged.OBS_SCALES["lin_vel"])
    privileged[1, aliengo.privileged_slice("lin_vel")] = 0.0  # standing still: 1.0 m/s short
    np.testing.assert_allclose(aliengo.velocity_error(jnp.asarray(privileged)), [0.5, 1.0],
                               rtol=1e-6)


# ------------------------------------------------------------------------------- action noise


def walk_make_training(script):
    """A stand-in for script.make_training (a training script's): the run's env is WalkEnv,
    both learning rates 1e-3."""
    def make_training(args):
        env = WalkEnv(False)
        env.dt = 0.02  # what train_step's metrics read
        env.config = types.SimpleNamespace(history_length=1, action_scale=0.5)  # save_policy's
        optimisers = (script.make_optimiser()(learning_rate=1e-3),) * 2
        return (env, script.BatchedEnv(env, args.num_envs), script.make_networks(args, env),
                optimisers)

    return make_training


def walk_training(args):
    """(batched env, networks, optimisers, initial state, its layout) of a run on WalkEnv, on
    args.num_devices devices."""
    _, batched, networks, optimisers = walk_make_training(hp)(args)
    ts, sharding = hp.init_train_state(args, batched, networks, optimisers,
                                       run_utils.make_mesh(args.num_devices, args.num_envs))
    return batched, networks, optimisers, ts, sharding


def test_action_std_bound_falls_log_linearly_over_its_schedule():
    args = hp.validate(hp.Args(final_action_std=0.2, iterations=500, init_action_std=0.5,
                               disturber="none", hinf_loss=False))
    assert args.action_std_schedule == (250, 350)  # the default: 50% to 70% of the run
    bound = [float(np.exp(hp.action_log_std_cap(args, i))) for i in (0, 249, 250, 300, 350, 499)]
    assert bound[:2] == [np.inf, np.inf]  # no bound before the schedule: the learned std
    np.testing.assert_allclose(bound[2:], [0.5, np.sqrt(0.5 * 0.2), 0.2, 0.2], rtol=1e-6)
    assert float(hp.action_log_std_cap(hp.validate(hp.Args()), 10**6)) == np.inf  # no flag


def test_a_bound_on_the_action_std_bounds_rollout_loss_and_policy_file(tmp_path):
    """With the bound below the learned std (1.0 -> 0.25 over iterations 1..3), each
    iteration's rollout draws its actions with the bounded std and records it as pi_old's; the
    loss uses it too (its entropy) and gives the learned parameter no gradient; the policy
    file stores the bound."""
    args = hp.validate(hp.Args(num_envs=64, rollout_length=8, num_minibatches=2, update_epochs=1,
                               actor_hidden=(8,), critic_hidden=(8,), init_action_std=1.0,
                               final_action_std=0.25, action_std_schedule=(1, 3),
                               disturber="none", hinf_loss=False, velocity_estimator=False,
                               num_devices=1, iterations=4, run_name="std_bound"))
    batched, networks, optimisers, ts, _ = walk_training(args)
    env = batched.env
    rollout = jax.jit(lambda ts: hp.rollout(args, batched, networks, ts))
    step = jax.jit(lambda ts: hp.train_step(args, batched, networks, optimisers, ts))
    for iteration, expected_std in enumerate([None, 1.0, 0.5, 0.25]):
        learned_std = np.exp(np.asarray(ts.params["actor"]["params"]["log_std"]))
        _, tr, _ = rollout(ts)
        noise = np.asarray(tr.action - tr.action_mean).reshape(-1, env.action_size)
        ts, metrics = step(ts)
        std = learned_std if expected_std is None else np.minimum(learned_std, expected_std)
        assert np.all(learned_std > 0.9), learned_std  # the bound, not the parameter, binds
        np.testing.assert_allclose(noise.std(axis=0), std, rtol=0.12)  # 512 draws a dimension
        np.testing.assert_allclose(np.asarray(tr.log_prob), np.asarray(hp.gaussian_log_prob(
            tr.action, tr.action_mean, jnp.log(jnp.asarray(std)))), rtol=1e-5, atol=1e-5)
        if iteration >= 2:  # bound far below the learned std: the loss's entropy is the bound's
            entropy = 2 * (np.log(expected_std) + 0.5 * np.log(2 * np.pi * np.e))
            assert float(metrics["losses/entropy"]) == pytest.approx(entropy, rel=1e-5)
    assert int(ts.iteration) == 4

    params, batch, networks, stats, loss_args = tiny_loss_inputs(False)  # learned std 0.5
    grad = jax.grad(lambda p, cap: hp.actor_critic_loss(p, batch, networks, stats, 0.0,
                                                        loss_args, cap)[0])
    assert np.all(np.asarray(grad(params, jnp.inf)["actor"]["params"]["log_std"]) != 0)
    assert np.all(np.asarray(grad(params, np.log(0.25))["actor"]["params"]["log_std"]) == 0)

    file_env = types.SimpleNamespace(
        observation_size=env.observation_size, action_size=env.action_size, dt=env.dt,
        config=types.SimpleNamespace(history_length=1, action_scale=0.5))
    path = str(tmp_path / "policy.npz")
    hp.save_policy(path, ts, args, file_env)
    with np.load(path, allow_pickle=False) as data:
        np.testing.assert_allclose(np.exp(data["actor['params']['log_std']"]), 0.25, rtol=1e-6)


def test_action_std_schedule_flags_are_checked():
    def error(**flags):
        with pytest.raises(run_utils.UserError) as raised:
            hp.validate(hp.Args(disturber="none", hinf_loss=False, **flags))
        return str(raised.value)

    assert "--final-action-std" in error(action_std_schedule=(1, 2))
    assert "--final-action-std: must be > 0" in error(final_action_std=0.0)
    assert "first <= last" in error(final_action_std=0.2, action_std_schedule=(5, 2))
    assert "first <= last" in error(final_action_std=0.2, action_std_schedule=(-1, 2))
