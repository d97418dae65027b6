"""The adversarial game of Section 4, in both training scripts and in attack_disturber.py (their
algorithm code is copied, so each test runs on each copy):

- the disturber's credit assignment, on a physics-free env whose push takes effect 5 steps
  late: with a one-step advantage it shrinks its force, with Eq. 8's discounted sum it pushes;
- a fall is an absorbing state of maximum cost in h_t, in V_cost's targets and in the
  disturber's return, and the H-infinity term then prefers the action that does not fall;
- the actor-critic loss against a formula written out here, the lambda and eta steps fed the
  right quantities, each network's gradient clipped on its own;
- spread episode clocks, the force curriculum's horizon, eta and lambda in the NaN stop,
  finite flags, and a progress line that survives missing values.

Everything runs on small arrays or the physics-free DelayedPushEnv: no MJX compile here.
"""

import dataclasses
import math
import os
import subprocess
import sys
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import attack_disturber as ad
import hinf_ppo_a1_biped as hb
import hinf_ppo_aliengo as hp
import run_utils
from envs.policy import MLPFile
from tests.helpers import DelayedPushEnv, gae_reference, transition

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TRAINING_SCRIPTS = pytest.mark.parametrize("script", [hp, hb], ids=["aliengo", "a1-biped"])
ALL_SCRIPTS = pytest.mark.parametrize("script", [hp, hb, ad],
                                      ids=["aliengo", "a1-biped", "attack"])

# ------------------------------------------------------------------------------- the toy game

TOY_TRAINING = dict(num_envs=64, rollout_length=32, actor_hidden=(8,), critic_hidden=(32,),
                    num_devices=1, run_name="toy")
TOY_ATTACK = dict(policy="none", num_envs=64, rollout_length=32, hidden=(32,), max_force=100.0,
                  run_name="toy")


def zero_policy(obs_size, action_size):
    """A frozen policy whose action is 0 (the toy ignores actions anyway)."""
    layers = ((np.zeros((obs_size, 4), np.float32), np.zeros(4, np.float32)),
              (np.zeros((4, action_size), np.float32), np.zeros(action_size, np.float32)))
    return MLPFile(layers=layers, log_std=np.zeros(action_size, np.float32),
                   obs_mean=np.zeros(obs_size, np.float32),
                   obs_var=np.ones(obs_size, np.float32), meta={})


def plain_actor(script) -> dict:
    """Args for an actor without the Aliengo script's velocity estimator (the biped has none)."""
    fields = {field.name for field in dataclasses.fields(script.Args)}
    return {"velocity_estimator": False} if "velocity_estimator" in fields else {}


def toy_training(script, env=None, **overrides):
    """A training script's pieces on the physics-free env: (namespace, compiled train step)."""
    overrides = {**plain_actor(script), **overrides}  # the toy has no velocity to estimate
    args = script.validate(script.Args(**{**TOY_TRAINING, **overrides}))
    env = env or DelayedPushEnv(max_force=args.max_force)
    batched = script.BatchedEnv(env, args.num_envs)
    networks = script.make_networks(args, env)
    optimisers = (script.make_optimiser()(learning_rate=args.learning_rate),
                  script.make_optimiser()(learning_rate=args.disturber_learning_rate))
    mesh = run_utils.make_mesh(args.num_devices, args.num_envs)
    ts, sharding = script.init_train_state(args, batched, networks, optimisers, mesh)
    step = script.make_train_step(args, batched, networks, optimisers, sharding)
    return types.SimpleNamespace(args=args, env=env, batched=batched, networks=networks,
                                 optimisers=optimisers, ts=ts), step


def toy_attack(env=None, **overrides):
    args = ad.validate(ad.Args(**{**TOY_ATTACK, **overrides}))
    env = env or DelayedPushEnv(max_force=args.max_force)
    batched = ad.BatchedEnv(env, args.num_envs)
    networks, optimisers = ad.make_networks(args), ad.make_optimisers(args)
    ts = ad.init_attack_state(args, batched, networks, optimisers)
    policy = zero_policy(env.observation_size["state"][0], env.action_size)
    step = ad.make_attack_step(args, batched, policy, networks, optimisers)
    frozen = ad.policy_arrays(policy)
    return (types.SimpleNamespace(args=args, env=env, batched=batched, networks=networks,
                                  policy=policy, frozen=frozen, ts=ts),
            lambda ts: step(ts, frozen))


def play(script, iterations, **overrides):
    """Per-iteration metrics of the toy game, trained from scratch."""
    toy, step = (toy_attack if script is ad else
                 lambda **kw: toy_training(script, **kw))(**overrides)
    ts, log = toy.ts, []
    for _ in range(iterations):
        ts, metrics = step(ts)
        log.append({key: float(value) for key, value in metrics.items()})
    return log


def early_late(log, key, n=5):
    return (np.mean([r[key] for r in log[:n]]), np.mean([r[key] for r in log[-n:]]))


@ALL_SCRIPTS
def test_a_late_effect_is_credited_to_the_push_that_caused_it(script):
    """The push moves the cost 5 steps later. gamma_2 = 0 is the old one-step advantage
    C_t - eta ||d_t||: it sees only the penalty and the disturber backs off (eta, the average
    of sum C / sum ||d||, then climbs). Eq. 8's discounted sum learns that pushing along x pays,
    with the default eta dynamics and learning rates. Measured (Aliengo script, 40 iterations):
    myopic 31 -> 16 N, far-sighted 33 -> 53 N with the cost 0.39 -> 0.49."""
    myopic = play(script, 40, cost_gamma=0.0)
    far_sighted = play(script, 40, cost_gamma=0.99)
    force_before, force_after = early_late(myopic, "hinf/force_N")
    assert force_after < 0.75 * force_before, (force_before, force_after)
    assert myopic[-1]["hinf/eta"] > myopic[0]["hinf/eta"]
    force_before, force_after = early_late(far_sighted, "hinf/force_N")
    assert force_after > 1.25 * force_before, (force_before, force_after)
    cost_before, cost_after = early_late(far_sighted, "charts/cost")
    assert cost_after > cost_before + 0.05, (cost_before, cost_after)


# ------------------------------------------------------------------------------- a fall


def fall_and_time_out_rollout(script, rng, T=3, N=2):
    """Hand-made rollout arrays: env 0 falls at its last step, env 1 times out at step 1."""
    k = jax.random.split(rng, 5)
    done, fell = np.zeros((T, N), np.float32), np.zeros((T, N), np.float32)
    done[2, 0] = fell[2, 0] = 1.0
    done[1, 1] = 1.0
    cost = np.asarray(jax.random.uniform(k[0], (T, N), maxval=1.5))
    force_norm = np.asarray(jax.random.uniform(k[1], (T, N)))
    cost_value = np.asarray(jax.random.uniform(k[2], (T, N), maxval=5.0))
    final_cost_value = np.asarray(jax.random.uniform(k[3], (T, N), maxval=5.0))
    reward = np.asarray(jax.random.uniform(k[4], (T, N)))
    return done, fell, cost, force_norm, cost_value, final_cost_value, reward


@TRAINING_SCRIPTS
def test_a_fall_bootstraps_the_absorbing_maximum_cost_in_h_and_both_cost_targets(script):
    # the paper's one-step term for the actor, so that it is h_t itself (the GAE form's fall:
    # test_the_gae_term_carries_a_fall_to_the_steps_before_it)
    args = script.validate(script.Args(cost_gamma=0.9, gae_lambda=0.8, num_devices=1,
                                       hinf_gae_lambda=0.0))
    worst = script.worst_cost_to_go(args)
    assert worst == pytest.approx(1.5 / (1 - 0.9))  # C_max / (1 - gamma_2)
    T, N = 3, 2
    done, fell, cost, force_norm, cost_value, final_cost_value, reward = (
        fall_and_time_out_rollout(script, jax.random.PRNGKey(0)))
    final_value = np.ones((T, N), np.float32)
    next_value, next_cost_value = map(np.asarray, script.bootstrap_values(
        final_value, final_cost_value, fell, worst))
    assert (next_value[2, 0], next_cost_value[2, 0]) == (0.0, pytest.approx(worst))  # the fall
    assert next_cost_value[1, 1] == final_cost_value[1, 1]  # a time-out bootstraps
    assert next_value[1, 1] == 1.0
    zeros = np.zeros((T, N), np.float32)
    tr = transition(
        script, obs=np.zeros((T, N, 2)), privileged_obs=np.zeros((T, N, 3)),
        action=np.zeros((T, N, 2)),
        log_prob=zeros, action_mean=np.zeros((T, N, 2)), value=zeros, cost_value=cost_value,
        next_value=next_value, next_cost_value=next_cost_value, reward=reward, cost=cost,
        done=done, force_norm=force_norm, disturber_sample=np.zeros((T, N, 3)),
        disturber_log_prob=zeros)
    eta = 0.7
    batch, h, _ = script.training_batch(args, tr, eta)

    # h_t = eta ||d_t|| - C_t + V_cost(s_t) - V_cost(s_t+1): at the fall, V_cost(s_t+1) = worst
    np.testing.assert_allclose(h, eta * force_norm - cost + cost_value - next_cost_value,
                               rtol=1e-5, atol=1e-5)
    assert float(h[2, 0]) == pytest.approx(
        eta * force_norm[2, 0] - cost[2, 0] + cost_value[2, 0] - worst, rel=1e-5)
    h_n = np.asarray(batch.h)  # what the actor's gradient sees: h standardised
    np.testing.assert_allclose(h_n, (h - h.mean()) / (h.std() + 1e-8), rtol=1e-4, atol=1e-5)
    assert h_n[2, 0] == h_n.min()  # the fall is the worst step

    # V_cost's targets: GAE with gamma_2 over C; the fall step's is C + gamma_2 worst
    expected = gae_reference(cost, cost_value, next_cost_value, done, 0.9, 0.8) + cost_value
    np.testing.assert_allclose(batch.cost_returns, expected, rtol=1e-5, atol=1e-4)
    assert float(batch.cost_returns[2, 0]) == pytest.approx(cost[2, 0] + 0.9 * worst)

    # the disturber's return (Eq. 8): GAE with gamma_2 over C - eta ||d||, V_cost its value
    raw = np.asarray(script.disturber_advantage(tr, eta, args))
    expected = gae_reference(cost - eta * force_norm, cost_value, next_cost_value, done, 0.9, 0.8)
    np.testing.assert_allclose(raw, expected, rtol=1e-5, atol=1e-4)
    assert raw[2, 0] == pytest.approx(
        cost[2, 0] - eta * force_norm[2, 0] + 0.9 * worst - cost_value[2, 0], rel=1e-5)
    np.testing.assert_allclose(batch.disturber_advantage,
                               (expected - expected.mean()) / (expected.std() + 1e-8),
                               rtol=1e-4, atol=1e-4)


@TRAINING_SCRIPTS
def test_the_gae_term_carries_a_fall_to_the_steps_before_it(script):
    """With --hinf-gae-lambda > 0 the absorbing cost of a fall reaches the actor's term at the
    steps that led to it, discounted by gamma_2 lambda per step, and stops at the episode end of
    the env that timed out (its next episode's fall would not belong to it)."""
    done, fell, cost, force_norm, cost_value, final_cost_value, _ = fall_and_time_out_rollout(
        script, jax.random.PRNGKey(0))
    args = script.Args(cost_gamma=0.9, hinf_gae_lambda=0.8)
    worst = script.worst_cost_to_go(args)
    _, next_cost_value = map(np.asarray, script.bootstrap_values(
        np.ones_like(cost), final_cost_value, fell, worst))
    zeros = np.zeros_like(cost)
    tr = transition(
        script, obs=zeros, privileged_obs=zeros, action=zeros, log_prob=zeros, action_mean=zeros,
        value=zeros, cost_value=cost_value, next_value=zeros, next_cost_value=next_cost_value,
        reward=zeros, cost=cost, done=done, force_norm=force_norm, disturber_sample=zeros,
        disturber_log_prob=zeros)
    eta, discount = 0.7, 0.9 * 0.8
    with_fall = np.asarray(script.hinf_term_gae(eta, tr, args))
    # the same rollout with the fall's step bootstrapping its critic's value instead
    no_fall = np.asarray(script.hinf_term_gae(eta, tr._replace(
        next_cost_value=np.where(fell > 0, final_cost_value, next_cost_value)), args))
    # env 0 falls at its step 2: V_cost(s_3) rises by jump, so delta_2 by gamma_2 jump, which
    # reaches step t < 2 through the GAE weight (gamma_2 lambda)^(2 - t); at step 2 the term's
    # -(1 - gamma_2) V_cost(s_3) adds the rest, -jump in all
    jump = worst - final_cost_value[2, 0]
    expected = [-(discount ** 2) * 0.9 * jump, -discount * 0.9 * jump, -jump]
    np.testing.assert_allclose(with_fall[:, 0] - no_fall[:, 0], expected, rtol=1e-4)
    np.testing.assert_allclose(with_fall[:, 1], no_fall[:, 1])  # env 1 never falls


@pytest.mark.parametrize("critic_target", ["cost", "disturber-reward"])
def test_the_attackers_return_and_its_value_targets_by_hand(critic_target):
    args = ad.validate(ad.Args(**{**TOY_ATTACK, "cost_gamma": 0.9, "gae_lambda": 0.8,
                                  "critic_target": critic_target}))
    T, N = 3, 2
    done, fell, cost, force_norm, value, final_value, _ = fall_and_time_out_rollout(
        ad, jax.random.PRNGKey(1))
    worst = 1.5 / (1 - 0.9)
    next_value = np.where(fell > 0, worst, final_value)
    tr = ad.Transition(privileged_obs=np.zeros((T, N, 3)), cost=cost, force_norm=force_norm,
                       done=done, value=value, next_value=next_value,
                       disturber_sample=np.zeros((T, N, 3)), disturber_log_prob=np.zeros((T, N)))
    eta = 0.7
    advantage, returns = map(np.asarray, ad.disturber_advantage_and_targets(tr, eta, args))
    expected = gae_reference(cost - eta * force_norm, value, next_value, done, 0.9, 0.8)
    np.testing.assert_allclose(advantage, expected, rtol=1e-5, atol=1e-4)
    target_reward = cost if critic_target == "cost" else cost - eta * force_norm
    np.testing.assert_allclose(
        returns, gae_reference(target_reward, value, next_value, done, 0.9, 0.8) + value,
        rtol=1e-5, atol=1e-4)


def test_the_attack_rollout_bootstraps_a_fall_with_the_absorbing_value():
    env = DelayedPushEnv(fall_tilt=0.05, delay=1)  # the untrained disturber's noise knocks it over
    toy, _ = toy_attack(env=env, num_envs=16, rollout_length=16)
    _, tr, stats = jax.jit(lambda ts: ad.rollout(toy.args, toy.batched, toy.policy, toy.frozen,
                                                 toy.networks, ts))(toy.ts)
    fell = np.asarray(stats["fell"]) > 0
    assert 0 < fell.sum() < fell.size
    worst = ad.worst_cost_to_go(toy.args, env)
    np.testing.assert_allclose(np.asarray(tr.next_value)[fell], worst, rtol=1e-6)
    # mid-episode, the value function's value of the successor, in units of worst
    _, critic = toy.networks
    going_on = ~(np.asarray(tr.done[:-1]) > 0)
    successor = np.asarray(tr.privileged_obs[1:])[going_on]
    expected = worst * critic.apply(toy.ts.critic_params,
                                    toy.ts.privileged_stats.normalise(successor))
    np.testing.assert_allclose(np.asarray(tr.next_value[:-1])[going_on], expected, rtol=1e-4,
                               atol=1e-4)


@TRAINING_SCRIPTS
def test_the_hinf_term_prefers_the_action_that_does_not_fall(script):
    """One state, a Gaussian action: a > 0 falls, a < 0 does not, all else equal (cost,
    force, V_cost). A gradient step on lambda L_Hinf alone (the task advantage is 0) must move
    the mean action away from falling. With a fall bootstrapping V_cost = 0, as the code did,
    the same step moves it towards falling: the test tells the two apart."""
    args = script.validate(script.Args(actor_hidden=(8,), critic_hidden=(8,), num_devices=1,
                                       **plain_actor(script),
                                       init_action_std=1.0))
    networks = script.make_networks(args, types.SimpleNamespace(action_size=1))
    actor, critic, cost_critic = networks.actor, networks.critic, networks.cost_critic
    B = 2048
    k = jax.random.split(jax.random.PRNGKey(0), 5)
    obs = jax.random.normal(k[0], (B, 3))
    params = {"actor": actor.init(k[1], obs[:1]), "critic": critic.init(k[2], obs[:1]),
              "cost_critic": cost_critic.init(k[3], obs[:1])}
    stats = (script.RunningStats.create(3), script.RunningStats.create(3))
    mean, log_std = actor.apply(params["actor"], stats[0].normalise(obs))
    action = mean + jnp.exp(log_std) * jax.random.normal(k[4], mean.shape)
    fell = (action[:, 0] > 0).astype(jnp.float32)[None]  # (T = 1, N = B)
    worst = script.worst_cost_to_go(args)

    def mean_action_after_a_step(next_cost_value):
        zeros = jnp.zeros((1, B))
        tr = transition(
            script, obs=obs[None], privileged_obs=obs[None], action=action[None],
            log_prob=script.gaussian_log_prob(action, mean, log_std)[None], action_mean=mean[None],
            action_log_std=jnp.broadcast_to(log_std, mean.shape)[None], value=zeros,
            cost_value=jnp.full((1, B), 60.0),
            next_value=zeros, next_cost_value=next_cost_value, reward=zeros,
            cost=jnp.full((1, B), 0.5), done=fell, force_norm=jnp.full((1, B), 0.3),
            disturber_sample=jnp.zeros((1, B, 3)), disturber_log_prob=zeros)
        batch, _, _ = script.training_batch(args, tr, 1.0)
        batch = jax.tree.map(lambda x: x[0], batch)

        def loss(actor_params):
            return script.actor_critic_loss({**params, "actor": actor_params}, batch, networks,
                                            stats, 1.0, args)[0]

        grads = jax.grad(loss)(params["actor"])
        stepped = jax.tree.map(lambda p, g: p - 0.02 * g, params["actor"], grads)
        return float(jnp.mean(actor.apply(stepped, stats[0].normalise(obs))[0]))

    before = float(jnp.mean(mean))
    _, absorbing = script.bootstrap_values(jnp.zeros((1, B)), jnp.full((1, B), 60.0), fell, worst)
    assert mean_action_after_a_step(absorbing) < before - 1e-3
    assert mean_action_after_a_step(jnp.full((1, B), 60.0) * (1.0 - fell)) > before + 1e-3


# ------------------------------------------------------------------------------- the loss


def reference_actor_critic_loss(params, batch, networks, stats, lam, args, worst):
    """Eq. 12's actor objective and the value losses, written out independently of the script:
    -(L_PPO + lambda L_Hinf) + vf (V loss + V_cost loss) - ent H."""
    actor, critic, cost_critic = networks.actor, networks.critic, networks.cost_critic
    obs_n = jnp.clip((batch.obs - stats[0].mean) / jnp.sqrt(stats[0].var + 1e-8), -10, 10)
    priv_n = jnp.clip((batch.privileged_obs - stats[1].mean)
                      / jnp.sqrt(stats[1].var + 1e-8), -10, 10)
    mean, log_std = actor.apply(params["actor"], obs_n)
    std = jnp.exp(log_std)
    log_prob = jnp.sum(-0.5 * ((batch.action - mean) / std) ** 2 - log_std
                       - 0.5 * jnp.log(2 * jnp.pi), axis=-1)
    ratio = jnp.exp(log_prob - batch.log_prob)
    clipped = jnp.clip(ratio, 1 - args.clip_coef, 1 + args.clip_coef)
    advantage, h = batch.advantage, batch.h
    l_ppo = jnp.mean(jnp.minimum(ratio * advantage, clipped * advantage))
    l_hinf = jnp.mean(jnp.minimum(ratio * h, clipped * h))

    def value_loss(v, old, target):
        v_clipped = old + jnp.clip(v - old, -args.clip_coef, args.clip_coef)
        return jnp.mean(jnp.maximum((v - target) ** 2, (v_clipped - target) ** 2))

    v = critic.apply(params["critic"], priv_n)
    v_cost = cost_critic.apply(params["cost_critic"], priv_n)  # in units of worst
    losses = (value_loss(v, batch.value, batch.returns)
              + value_loss(v_cost, batch.cost_value / worst, batch.cost_returns / worst))
    entropy = jnp.sum(log_std + 0.5 * jnp.log(2 * jnp.pi * jnp.e))
    return -(l_ppo + lam * l_hinf) + args.vf_coef * losses - args.ent_coef * entropy


@TRAINING_SCRIPTS
def test_the_actor_critic_loss_and_its_gradient_match_the_formula(script):
    args = script.validate(script.Args(actor_hidden=(8,), critic_hidden=(8,), num_devices=1,
                                       **plain_actor(script),
                                       cost_gamma=0.95))
    networks = script.make_networks(args, types.SimpleNamespace(action_size=2))
    actor, critic, cost_critic = networks.actor, networks.critic, networks.cost_critic
    k = jax.random.split(jax.random.PRNGKey(2), 12)
    B = 32
    params = {"actor": actor.init(k[0], jnp.zeros((1, 6))),
              "critic": critic.init(k[1], jnp.zeros((1, 5))),
              "cost_critic": cost_critic.init(k[2], jnp.zeros((1, 5)))}
    worst = script.worst_cost_to_go(args)
    batch = script.Batch(
        obs=jax.random.normal(k[3], (B, 6)), privileged_obs=jax.random.normal(k[4], (B, 5)),
        action=jax.random.normal(k[5], (B, 2)),
        log_prob=-2.0 + 0.5 * jax.random.normal(k[6], (B,)),  # ratios far from 1: clipping
        action_mean=jnp.zeros((B, 2)), action_log_std=jnp.zeros((B, 2)),
        value=jax.random.normal(k[7], (B,)), returns=jax.random.normal(k[8], (B,)),
        advantage=jax.random.normal(k[9], (B,)), h=jax.random.normal(k[10], (B,)),
        cost_value=worst * jax.random.uniform(k[11], (B,)),
        cost_returns=worst * jax.random.uniform(k[0], (B,)))
    stats = (script.RunningStats.create(6).update(jax.random.normal(k[1], (50, 6))),
             script.RunningStats.create(5).update(jax.random.normal(k[2], (50, 5))))
    lam = 0.7

    def ours(p):
        return script.actor_critic_loss(p, batch, networks, stats, lam, args)[0]

    def reference(p):
        return reference_actor_critic_loss(p, batch, networks, stats, lam, args, worst)

    assert float(ours(params)) == pytest.approx(float(reference(params)), rel=1e-5)
    for got, want in zip(jax.tree.leaves(jax.grad(ours)(params)),
                         jax.tree.leaves(jax.grad(reference)(params))):
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-6)
    # the H-infinity term reaches the actor: with no task advantage its gradient is not zero
    no_task = batch._replace(advantage=jnp.zeros(B))
    actor_grad = jax.grad(lambda a: script.actor_critic_loss(
        {**params, "actor": a}, no_task, networks, stats, lam, args)[0])(params["actor"])
    assert float(jnp.abs(actor_grad["params"]["MLP_0"]["Dense_0"]["kernel"]).max()) > 1e-4


# ------------------------------------------------------------------------------- the dual steps


@TRAINING_SCRIPTS
def test_train_step_takes_the_lambda_and_eta_steps_of_algorithm_1(script, monkeypatch):
    """lambda <- clip(lambda - alpha mean(h)), eta <- 0.9 eta + 0.1 sum C / sum ||d||, with h,
    sum C and sum ||d|| computed here from the rollout arrays (the rollout replaced by them)."""
    toy, _ = toy_training(script, num_envs=8, rollout_length=4, num_minibatches=2,
                          alpha=0.3, lambda_init=2.0, eta=1.5)
    T, N = 4, 8
    k = jax.random.split(jax.random.PRNGKey(3), 8)
    cost = jax.random.uniform(k[0], (T, N), maxval=1.5)
    force_norm = jax.random.uniform(k[1], (T, N), minval=0.1)
    cost_value = jax.random.uniform(k[2], (T, N), maxval=20.0)
    next_cost_value = cost_value + jax.random.normal(k[3], (T, N))
    tr = transition(
        script, obs=jax.random.normal(k[4], (T, N, 2)),
        privileged_obs=jax.random.normal(k[5], (T, N, 7)),
        action=jax.random.normal(k[6], (T, N, 2)), log_prob=jnp.zeros((T, N)),
        action_mean=jnp.zeros((T, N, 2)), value=jnp.zeros((T, N)), cost_value=cost_value,
        next_value=jnp.zeros((T, N)), next_cost_value=next_cost_value,
        reward=jax.random.uniform(k[7], (T, N)), cost=cost, done=jnp.zeros((T, N)),
        force_norm=force_norm, disturber_sample=jnp.zeros((T, N, 3)),
        disturber_log_prob=jnp.zeros((T, N)))
    zeros = jnp.zeros((T, N))
    ends = script.EpisodeEnds(**{field: zeros for field in script.EpisodeEnds._fields
                                 if field != "reward_terms"}, reward_terms={"orientation": zeros})
    monkeypatch.setattr(script, "rollout", lambda args, batched, networks, ts: (ts, tr, ends))

    def train_step(toy):
        return jax.jit(lambda ts: script.train_step(toy.args, toy.batched, toy.networks,
                                                    toy.optimisers, ts))(toy.ts)

    ts, metrics = train_step(toy)
    h = 1.5 * force_norm - cost + cost_value - next_cost_value
    assert float(metrics["hinf/l_hinf"]) == pytest.approx(float(jnp.mean(h)), rel=1e-5)
    lam = min(max(2.0 - 0.3 * float(jnp.mean(h)), 0.0), toy.args.lambda_max)
    assert 0.0 < lam < toy.args.lambda_max  # not at a bound: the step itself is checked
    assert float(ts.lagrange_lambda) == pytest.approx(lam, rel=1e-5)
    eta = 0.9 * 1.5 + 0.1 * float(jnp.sum(cost)) / float(jnp.sum(force_norm))
    assert float(ts.eta) == pytest.approx(eta, rel=1e-5)
    # --fixed-eta holds it (Eq. 7's "for a given eta"); lambda still steps
    toy, _ = toy_training(script, num_envs=8, rollout_length=4, num_minibatches=2,
                          alpha=0.3, lambda_init=2.0, eta=1.5, fixed_eta=True)
    ts, _ = train_step(toy)
    assert float(ts.eta) == 1.5
    assert float(ts.lagrange_lambda) == pytest.approx(lam, rel=1e-5)


@TRAINING_SCRIPTS
def test_each_networks_gradient_is_clipped_on_its_own(script):
    grads = {"actor": {"w": jnp.array([3.0, 4.0])}, "cost_critic": {"w": jnp.array([300.0, 400.0])},
             "critic": {"w": jnp.array([0.3, 0.4])}}
    clipped, norms = script.clip_each_network(grads, 1.0)
    np.testing.assert_allclose(clipped["actor"]["w"], [0.6, 0.8], rtol=1e-5)
    np.testing.assert_allclose(clipped["cost_critic"]["w"], [0.6, 0.8], rtol=1e-5)
    np.testing.assert_allclose(clipped["critic"]["w"], [0.3, 0.4], rtol=1e-6)  # within bound
    assert {name: float(n) for name, n in norms.items()} == pytest.approx(
        {"actor": 5.0, "cost_critic": 500.0, "critic": 0.5})
    # the actor's step does not depend on how wrong V_cost is
    louder = dict(grads, cost_critic={"w": jnp.array([3e5, 4e5])})
    np.testing.assert_allclose(script.clip_each_network(louder, 1.0)[0]["actor"]["w"],
                               clipped["actor"]["w"], rtol=1e-6)


# ------------------------------------------------------------------------------- bookkeeping


@ALL_SCRIPTS
def test_episode_clocks_start_spread_over_the_episode(script):
    """legged_gym's init_at_random_ep_len: without it every env times out (and resamples its
    command) in the same control step."""
    toy, _ = toy_attack() if script is ad else toy_training(script)
    clock = np.asarray(toy.ts.env_state.info["episode_step"])
    assert clock.min() >= 0 and clock.max() < toy.env.episode_steps
    assert len(np.unique(clock)) > 20  # of 64 envs, 50 possible starts


@TRAINING_SCRIPTS
def test_the_force_curriculum_keeps_its_horizon_when_iterations_are_raised(script):
    args = script.validate(script.Args(disturber="curriculum", hinf_loss=False, iterations=100,
                                       max_force=80.0, num_devices=1))
    assert args.force_curriculum_iterations == 100  # fixed at the start, stored in args.json
    resumed = script.validate(script.Args(**{**vars(args), "iterations": 400}))
    privileged_n = jnp.zeros((4000, 3))
    force, _, _ = script.disturbance_force(resumed, None, None, privileged_n, jnp.int32(50),
                                           jax.random.PRNGKey(0))
    magnitude = np.linalg.norm(np.asarray(force), axis=-1)
    assert 38.0 < magnitude.max() <= 40.0 + 1e-4  # half of 80 N at iteration 50 of 100


@TRAINING_SCRIPTS
def test_a_nan_eta_or_lambda_stops_the_run(script):
    """Plain PPO uses neither, so a NaN in them leaves every network finite: only the check of
    eta and lambda themselves can stop the run."""
    plain = dict(num_envs=8, rollout_length=4, num_minibatches=2, disturber="none",
                 hinf_loss=False)
    toy, step = toy_training(script, **plain)
    assert bool(step(toy.ts)[1]["finite"])
    for name in ("eta", "lagrange_lambda"):
        toy, step = toy_training(script, **plain)
        ts, metrics = step(toy.ts.replace(**{name: jnp.float32(jnp.nan)}))
        assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(ts.params))
        assert not bool(metrics["finite"]), name


@TRAINING_SCRIPTS
def test_the_progress_line_shows_missing_values_as_a_dash(script, tmp_path, capsys):
    args = script.validate(script.Args(num_devices=1, log_every=1, iterations=5))
    logger = script.Logger(args, str(tmp_path))
    metrics = {name: None for name in (
        "charts/episode_return", "charts/episode_length_s", "charts/task_reward", "charts/cost",
        "hinf/force_N", "hinf/eta", "hinf/lambda", "hinf/l_hinf", "losses/kl",
        "charts/terrain_level", "charts/stood_up", "charts/r_ori", "charts/steps_per_s")}
    logger.log(1, {**metrics, "env_steps": 100})
    logger.close()
    line = capsys.readouterr().out
    assert line.startswith("it     1") and "task   -  " in line and "eta   -  " in line


# ------------------------------------------------------------------------------- flags

NON_FINITE_FLAGS = [("alpha", math.nan), ("eta", math.inf), ("lambda_init", math.nan),
                    ("max_force", math.nan), ("learning_rate", math.inf), ("gamma", -math.inf)]
OUT_OF_RANGE_FLAGS = [("gamma", -2.0), ("gae_lambda", 5.0), ("cost_gamma", 1.0),
                      ("lambda_max", 0.5), ("ent_coef", -0.1), ("max_grad_norm", 0.0),
                      ("actor_hidden", (0,)), ("force_curriculum_iterations", 0)]


@TRAINING_SCRIPTS
@pytest.mark.parametrize("name, value", NON_FINITE_FLAGS + OUT_OF_RANGE_FLAGS)
def test_bad_numbers_are_refused_naming_the_flag(script, name, value):
    with pytest.raises(script.UserError, match="--" + name.replace("_", "-")):
        script.validate(script.Args(**{name: value}))


@pytest.mark.parametrize("overrides, flag", [
    (dict(eta=math.inf), "--eta"), (dict(max_grad_norm=math.nan), "--max-grad-norm"),
    (dict(cost_gamma=1.0), "--cost-gamma"), (dict(command=(math.nan, 0.0, 0.0)), "--command"),
    (dict(disturber="uniform-direction"), "--force-magnitude"),
    (dict(force_magnitude=20.0), "--force-magnitude"),
    (dict(critic_target="reward"), "--critic-target")])
def test_bad_attack_flags_are_refused_naming_the_flag(overrides, flag):
    with pytest.raises(ad.UserError, match=flag):
        ad.validate(ad.Args(**{**TOY_ATTACK, **overrides}))


@ALL_SCRIPTS
def test_a_nan_flag_on_the_command_line_is_one_line_and_exit_code_2(script, tmp_path):
    flags = ["--alpha", "nan"] if script is not ad else ["--policy", "p.npz", "--eta", "nan"]
    result = subprocess.run([sys.executable, os.path.join(REPO, script.__name__ + ".py"), *flags],
                            capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert result.returncode == 2, result.stderr
    assert result.stderr.strip().startswith("error: --") and "finite" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert "Traceback" not in result.stderr + result.stdout
    assert not (tmp_path / "runs").exists()
