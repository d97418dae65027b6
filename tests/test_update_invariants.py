"""Invariants of the training scripts' update that a refactor can break silently (before these
tests only the golden records, skipped on hosts without one, caught them):

- each network's gradient is clipped on its own inside `ppo_update`: the actor's step does not
  follow the critics' errors;
- --cost-critic-learning-rate gives V_cost its own fixed Adam step;
- the observation normalisers are updated after the update, so that the update normalises
  with the statistics the rollout's actions were taken under;
- training_batch's diagnostics against hand values;
- the attack's rollout bootstraps a time-out from its value function (a fall, not a time-out,
  is the absorbing worst case).

Small arrays and the physics-free stand-in envs only: no MJX compile here.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import attack_disturber as ad
import hinf_ppo_a1_biped as hb
import hinf_ppo_aliengo as hp
import run_utils
from tests.helpers import DelayedPushEnv, gae_reference, transition
from tests.test_adversarial_game import plain_actor, toy_attack, toy_training
from tests.test_hinf_ppo import walk_make_training

TRAINING_SCRIPTS = pytest.mark.parametrize("script", [hp, hb], ids=["aliengo", "a1-biped"])
SMALL = dict(num_envs=8, rollout_length=4, num_minibatches=2, update_epochs=2,
             actor_hidden=(8,), critic_hidden=(8,), num_devices=1, run_name="invariants")


def walk_state(script, **overrides):
    """(args, batched env, networks, optimisers, initial state) of a run on WalkEnv."""
    args = script.validate(script.Args(**{**SMALL, **plain_actor(script), **overrides}))
    _, batched, networks, optimisers = walk_make_training(script)(args)
    ts, _ = script.init_train_state(args, batched, networks, optimisers,
                                    run_utils.make_mesh(args.num_devices, args.num_envs))
    return args, batched, networks, optimisers, ts


def synthetic_transitions(script, T=4, N=8, seed=0):
    """A rollout of WalkEnv's sizes (obs 2, privileged obs 3, action 2) with random entries,
    a fall's absorbing V_cost, two episode ends and pi_old's log std at the initial std 0.5."""
    rng = np.random.default_rng(seed)

    def normal(*shape):
        return rng.standard_normal((T, N) + shape)

    done = np.zeros((T, N))
    done[1, 0] = done[3, 2] = 1.0
    next_cost_value = rng.uniform(0.0, 150.0, (T, N))
    next_cost_value[1, 0] = 150.0  # a fall
    fields = dict(
        obs=normal(2), privileged_obs=normal(3), action=normal(2), log_prob=-2.0 + 0.1 * normal(),
        action_mean=0.1 * normal(2), value=normal(), cost_value=rng.uniform(0.0, 150.0, (T, N)),
        next_value=normal(), next_cost_value=next_cost_value, reward=normal(),
        cost=rng.uniform(0.0, 1.5, (T, N)), done=done, force_norm=rng.uniform(0.0, 1.0, (T, N)),
        disturber_sample=0.2 * normal(3), disturber_log_prob=normal(),
        action_log_std=np.full((T, N, 2), np.log(0.5)))
    return transition(script, **{k: jnp.asarray(v, jnp.float32) for k, v in fields.items()})


def largest_step(before, after):
    return max(float(jnp.max(jnp.abs(a - b)))
               for a, b in zip(jax.tree.leaves(after), jax.tree.leaves(before)))


# ------------------------------------------------------------------------------- gradient clip


@TRAINING_SCRIPTS
def test_the_actors_update_does_not_depend_on_the_critics_gradient_size(script):
    """ppo_update clips each network's gradient on its own (clip_each_network). With one global
    clip, V's and V_cost's gradients (V_cost's was 220 against the actor's 1.6 at
    initialisation) would scale the actor's. Adam divides out a constant scale except through
    its eps, so the critics' targets are made absurd here (gradient norms ~1e8): a global clip
    then shrinks the actor's gradient below eps and its step with it."""
    args, _, networks, optimisers, ts = walk_state(script, variant="ours")
    batch, _, _ = script.training_batch(args, synthetic_transitions(script), ts.eta)
    loud = batch._replace(returns=batch.returns + 1e8, cost_returns=batch.cost_returns + 1e10)
    run = jax.jit(lambda batch: script.ppo_update(args, networks, optimisers, ts, batch))
    (quiet_ts, quiet), (loud_ts, louder) = run(batch), run(loud)
    for name in ("critic", "cost_critic"):
        assert float(louder[f"grad_norm_{name}"]) > 1e6 * float(quiet[f"grad_norm_{name}"])
    assert largest_step(ts.params["actor"], quiet_ts.params["actor"]) > 1e-4  # it does move
    for got, want in zip(jax.tree.leaves(loud_ts.params["actor"]),
                         jax.tree.leaves(quiet_ts.params["actor"])):
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-7)
    assert float(louder["grad_norm_actor"]) == pytest.approx(float(quiet["grad_norm_actor"]),
                                                             rel=1e-5)


# ------------------------------------------------------------------------------- V_cost's rate


@TRAINING_SCRIPTS
@pytest.mark.parametrize("cost_rate", [None, 1e-3], ids=["shared", "own"])
def test_v_cost_steps_at_its_own_fixed_rate_when_given_one(script, cost_rate):
    """--cost-critic-learning-rate: Adam's first step moves each parameter by about
    lr x sign(gradient), so the largest change of V_cost's parameters is its own rate (1e-3)
    while V and the actor move at the shared one (1e-5, held by desired_kl 0); without the flag
    V_cost moves at the shared rate too."""
    args, _, networks, optimisers, ts = walk_state(
        script, variant="ours", learning_rate=1e-5, desired_kl=0.0, update_epochs=1,
        num_minibatches=1, cost_critic_learning_rate=cost_rate)
    batch, _, _ = script.training_batch(args, synthetic_transitions(script), ts.eta)
    new_ts, _ = jax.jit(lambda ts: script.ppo_update(args, networks, optimisers, ts, batch))(ts)
    for name in ("actor", "critic"):
        assert largest_step(ts.params[name], new_ts.params[name]) == pytest.approx(1e-5, rel=0.02)
    assert largest_step(ts.params["cost_critic"], new_ts.params["cost_critic"]) == pytest.approx(
        1e-5 if cost_rate is None else cost_rate, rel=0.02)
    assert float(new_ts.learning_rate) == pytest.approx(1e-5)  # the shared rate is unchanged


# ------------------------------------------------------------------------------- normalisers


@TRAINING_SCRIPTS
def test_the_update_normalises_with_the_statistics_the_rollout_used(script, monkeypatch):
    """The rollout's log-probs and values were computed with the normalisers of before the
    rollout; the update must use those (the rollout's observations join them after it).
    Updated first, pi_old's ratio is not 1 at the first minibatch: with one epoch of one
    minibatch, KL and the clip fraction must be 0 and the value loss that of V_old's values.
    """
    toy, _ = toy_training(script, num_envs=8, rollout_length=4, num_minibatches=1,
                          update_epochs=1)  # DelayedPushEnv: the biped logs its r_ori
    args, batched, networks, optimisers, ts = (toy.args, toy.batched, toy.networks,
                                               toy.optimisers, toy.ts)
    seen = {}
    real_update = script.ppo_update

    def recording_update(args, networks, optimisers, train_state, batch):
        seen.update(stats=(train_state.obs_stats, train_state.privileged_stats), batch=batch)
        return real_update(args, networks, optimisers, train_state, batch)

    monkeypatch.setattr(script, "ppo_update", recording_update)

    def train_step(ts):  # with what the update saw, traced in the same jit
        new_ts, metrics = script.train_step(args, batched, networks, optimisers, ts)
        return new_ts, metrics, seen["stats"], seen["batch"]

    new_ts, metrics, seen["stats"], seen["batch"] = jax.jit(train_step)(ts)
    obs, privileged_obs = seen["batch"].obs, seen["batch"].privileged_obs
    for seen_stats, rollout_stats, new_stats, x in (
            (seen["stats"][0], ts.obs_stats, new_ts.obs_stats, obs),
            (seen["stats"][1], ts.privileged_stats, new_ts.privileged_stats, privileged_obs)):
        for got, want in zip(jax.tree.leaves(seen_stats), jax.tree.leaves(rollout_stats)):
            np.testing.assert_array_equal(got, want)  # the update sees the rollout's stats
        for got, want in zip(jax.tree.leaves(new_stats),
                             jax.tree.leaves(rollout_stats.update(x))):
            np.testing.assert_allclose(got, want, rtol=1e-6)  # and they include it after
        assert not np.allclose(new_stats.mean, rollout_stats.mean, atol=0.1)  # they do change
    assert float(metrics["losses/kl"]) < 1e-9
    assert float(metrics["losses/clip_fraction"]) == 0.0
    batch = seen["batch"]
    assert float(metrics["losses/value_loss"]) == pytest.approx(
        float(jnp.mean(jnp.square(batch.value - batch.returns))), rel=1e-4)


# ------------------------------------------------------------------------------- diagnostics


@TRAINING_SCRIPTS
@pytest.mark.parametrize("hinf_gae_lambda", [0.0, 0.9])
def test_training_batch_diagnostics_by_hand(script, hinf_gae_lambda):
    """hinf/cost_value_rmse is V_cost's error against its targets (the cost's GAE returns),
    hinf/h_actor_std the spread of the raw term the actor sees (what its normalisation divides
    by) and hinf/h_advantage_corr the correlation of that term with the reward's advantage,
    each written out here with numpy; without V_cost or the H-infinity term they are absent."""
    gamma, lam, cost_gamma, eta = 0.9, 0.8, 0.95, 0.7
    tr = synthetic_transitions(script, seed=1)
    args = script.Args(gamma=gamma, gae_lambda=lam, cost_gamma=cost_gamma,
                       hinf_gae_lambda=hinf_gae_lambda)
    _, _, diagnostics = script.training_batch(args, tr, eta)
    r, v, v_next, c, vc, vc_next, d, done = (np.asarray(x, np.float64) for x in (
        tr.reward, tr.value, tr.next_value, tr.cost, tr.cost_value, tr.next_cost_value,
        tr.force_norm, tr.done))
    cost_return = gae_reference(c, vc, vc_next, done, cost_gamma, lam) + vc
    if hinf_gae_lambda == 0.0:
        h_actor = eta * d - c + vc - vc_next
    else:
        h_actor = (eta * d - (1 - cost_gamma) * vc_next
                   - gae_reference(c, vc, vc_next, done, cost_gamma, hinf_gae_lambda))
    advantage = gae_reference(r, v, v_next, done, gamma, lam)
    assert sorted(diagnostics) == ["cost_value_rmse", "h_actor_std", "h_advantage_corr"]
    assert float(diagnostics["cost_value_rmse"]) == pytest.approx(
        np.sqrt(np.mean(np.square(cost_return - vc))), rel=1e-4)
    assert float(diagnostics["h_actor_std"]) == pytest.approx(np.std(h_actor), rel=1e-4)
    corr = np.corrcoef(h_actor.ravel(), advantage.ravel())[0, 1]
    assert abs(corr) > 0.05  # a correlation the check can tell from 0
    assert float(diagnostics["h_advantage_corr"]) == pytest.approx(corr, rel=1e-3, abs=1e-5)
    # the learned disturber alone trains V_cost; plain PPO has neither
    _, _, only_v_cost = script.training_batch(script.Args(hinf_loss=False), tr, eta)
    assert sorted(only_v_cost) == ["cost_value_rmse"]
    _, _, none = script.training_batch(script.Args(hinf_loss=False, disturber="uniform"), tr, eta)
    assert none == {}


# ------------------------------------------------------------------------------- the attack


def test_the_attack_rollout_bootstraps_a_time_out_from_the_value_function():
    """A time-out ends the episode, not the robot's trouble: its step bootstraps from the value
    function's value of the final state; only a fall takes the absorbing worst cost-to-go
    C_max / (1 - gamma_2). DelayedPushEnv's final state follows from the step's own
    observation and push (tilt <- decay tilt + the delayed push, the delay line shifted, the
    clock one step on)."""
    env = DelayedPushEnv(delay=2, episode_steps=10)
    toy, _ = toy_attack(env=env, num_envs=16, rollout_length=12)
    _, tr, stats = jax.jit(lambda ts: ad.rollout(toy.args, toy.batched, toy.policy, toy.frozen,
                                                 toy.networks, ts))(toy.ts)
    fell, done = np.asarray(stats["fell"]) > 0, np.asarray(tr.done) > 0
    time_out = done & ~fell
    assert time_out.sum() >= 10  # 16 envs of 10-step episodes over 12 steps
    obs = np.asarray(tr.privileged_obs)[time_out]  # [tilt, delay line (2), clock]
    push_x = np.asarray(ad.disturbance.clip_force_norm(tr.disturber_sample, 1.0))[time_out][:, 0]
    clock = np.ones_like(push_x)  # it ran out (the first step's observation shows 0: the
    # spread starts set the clock, not the observation)
    final = np.stack([env.decay * obs[:, 0] + obs[:, 1], obs[:, 2], push_x, clock], axis=-1)
    worst = ad.worst_cost_to_go(toy.args, env)
    expected = worst * toy.networks.critic.apply(toy.ts.critic_params,
                                                 toy.ts.privileged_stats.normalise(final))
    np.testing.assert_allclose(np.asarray(tr.next_value)[time_out], expected, rtol=1e-4,
                               atol=1e-3)
    assert np.all(np.abs(expected - worst) > 1.0)  # the absorbing value would not pass
