"""hinf_ppo_aliengo.py in the paper's four training settings. What a variant changes (who
pushes, and whether lambda and V_cost move) is checked on the physics-free WalkEnv, where
each variant compiles in seconds; the Aliengo env end to end: `ours` on the flat floor
(resume, determinism: test_hinf_ppo.py) and `ours` on the curriculum map here (a file of its
own so that the suite's two processes share the end-to-end runs). And pieces of the game the
variants switch on, in all three scripts (the attack's too): the disturber's PPO clip and the
sign of its objective, and eta's guard against rollouts of tiny forces."""

import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import attack_disturber as ad
import hinf_ppo_a1_biped as hb
import hinf_ppo_aliengo as hp
from tests import golden
from tests.helpers import fresh_main
from tests.test_adversarial_game import toy_training
from tests.test_attack_disturber import attack_step_on, fake_update_inputs, one_step_transitions
from tests.test_hinf_ppo import (VARIANT_FLAGS, check_variant_run, tiny,  # noqa: F401
                                 walk_training, workdir)
from tests.test_update_invariants import synthetic_transitions

ALL_SCRIPTS = pytest.mark.parametrize("script", [hp, hb, ad], ids=["aliengo", "a1-biped", "attack"])
TRAINING_SCRIPTS = pytest.mark.parametrize("script", [hp, hb], ids=["aliengo", "a1-biped"])


@pytest.mark.parametrize("variant", list(hp.VARIANTS))
def test_each_variant_pushes_and_moves_lambda_as_the_paper_says(variant):
    """Two iterations: the learned disturber pushes from the start and learns; the force
    curriculum's bound is 0 N in the first iteration and 50 N (100 N x 1 / 2) in the second;
    lambda takes its dual step only with the H-infinity loss, and V_cost is trained only where
    the H-infinity term or the learned disturber uses it."""
    args = hp.validate(hp.Args(variant=variant, iterations=2, num_envs=16, rollout_length=4,
                               num_minibatches=2, update_epochs=2, actor_hidden=(8,),
                               critic_hidden=(8,), velocity_estimator=False, num_devices=1,
                               run_name="variant"))
    disturber, hinf = hp.VARIANTS[variant]
    assert (args.disturber, args.hinf_loss) == (disturber, hinf)
    batched, networks, optimisers, ts, _ = walk_training(args)
    disturber_start = jax.device_get(ts.disturber_params)
    step = jax.jit(lambda ts: hp.train_step(args, batched, networks, optimisers, ts))
    log = []
    for _ in range(2):
        ts, metrics = step(ts)
        log.append({k: float(v) for k, v in jax.device_get(metrics).items()})

    forces = [r["hinf/force_N"] for r in log]
    disturber_moved = any(np.any(a != b) for a, b in zip(
        jax.tree.leaves(disturber_start), jax.tree.leaves(jax.device_get(ts.disturber_params))))
    if disturber == "curriculum":
        assert forces[0] == 0.0 and 0.0 < forces[1] <= 50.0, forces
        assert not disturber_moved and "hinf/push_N" not in log[-1]
    else:
        assert all(f > 1.0 for f in forces), forces
        assert disturber_moved and "hinf/push_N" in log[-1]
    lambdas = [r["hinf/lambda"] for r in log]
    assert (lambdas[-1] != 1.0) == hinf, lambdas
    assert ("losses/cost_value_loss" in log[-1]) == (hinf or disturber == "learned")


def test_ours_on_the_curriculum_map_trains_and_checkpoints(workdir):  # noqa: F811
    name = "ours-on-the-map"
    fresh_main(hp.main, tiny(name, **VARIANT_FLAGS[name]))
    check_variant_run(name)
    # as when recorded (tests/golden.py): refactors keep the numbers
    golden.assert_matches("aliengo_ours_map", golden.read_log(name))


# ------------------------------------------------------------------------------- the disturber


def disturber_of(script, hidden=(8,)):
    """(the script's disturber network, its parameters for 3-D observations, args, a function
    (params, batch) -> (loss, metrics) of the script's disturber_loss, the attack's
    attack_loss)."""
    if script is ad:
        args = ad.Args(hidden=hidden)
        disturber = ad.make_networks(args).disturber
    else:
        args = script.Args(critic_hidden=hidden)
        disturber = script.make_networks(args, types.SimpleNamespace(action_size=2)).disturber
    params = disturber.init(jax.random.PRNGKey(0), jnp.zeros((1, 3)))
    stats = script.RunningStats.create(3)

    disturber_loss = ad.attack_loss if script is ad else script.disturber_loss

    def loss(params, batch):
        return disturber_loss(params, batch, disturber, stats, args)

    def log_prob(params, batch):
        mean, log_std = disturber.apply(params, stats.normalise(batch.privileged_obs))
        return script.gaussian_log_prob(batch.disturber_sample, mean, log_std)

    return params, args, loss, log_prob


def batch_of(script, **fields):
    """script.Batch of fields, those not given None (the losses here read only the
    disturber's)."""
    return script.Batch(**{**dict.fromkeys(script.Batch._fields), **fields})


def disturber_batch(script, params, log_prob, advantage, ratio):
    """A batch of len(advantage) pushes whose ratio d(sample|s) / d_old(sample|s) is `ratio`."""
    k_obs, k_sample = jax.random.split(jax.random.PRNGKey(1))
    B = len(advantage)
    fields = dict(privileged_obs=jax.random.normal(k_obs, (B, 3)),
                  disturber_sample=0.3 * jax.random.normal(k_sample, (B, 3)),
                  disturber_advantage=jnp.asarray(advantage, jnp.float32))
    fields["disturber_log_prob"] = log_prob(params, batch_of(script, **fields)) - (
        jnp.log(jnp.asarray(ratio, jnp.float32)))
    return batch_of(script, **fields)


@ALL_SCRIPTS
def test_the_disturbers_ratio_is_clipped(script):
    """PPO's clip in the disturber's surrogate: ratios 3 and 0.2 with clip 0.2, by hand:
    min(3 x 1, 1.2 x 1) = 1.2, min(0.2 x -1, 0.8 x -1) = -0.8, min(3 x -1, 1.2 x -1) = -3,
    min(0.2 x 1, 0.8 x 1) = 0.2: objective -0.6 (unclipped it would be 0). The clipped pushes
    (the first two) get no gradient: the gradient is that of the last two alone."""
    params, args, loss, log_prob = disturber_of(script)
    assert args.clip_coef == 0.2 and args.disturber_ent_coef == 0.0
    batch = disturber_batch(script, params, log_prob, [1.0, -1.0, -1.0, 1.0], [3.0, 0.2, 3.0, 0.2])
    value, metrics = loss(params, batch)
    assert float(metrics["disturber_objective"]) == pytest.approx(-0.6, rel=1e-5)
    assert float(value) == pytest.approx(0.6, rel=1e-5)

    def unclipped_part(params):  # -(1/4) sum over the last two of r A
        ratio = jnp.exp(log_prob(params, batch) - batch.disturber_log_prob)
        return -jnp.sum((ratio * batch.disturber_advantage)[2:]) / 4

    for got, want in zip(jax.tree.leaves(jax.grad(lambda p: loss(p, batch)[0])(params)),
                         jax.tree.leaves(jax.grad(unclipped_part)(params))):
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-7)


@ALL_SCRIPTS
@pytest.mark.parametrize("advantage", [2.0, -2.0])
def test_a_disturber_step_makes_a_good_push_likelier(script, advantage):
    """The disturber maximises C - eta ||d||: one gradient step on its loss, at ratio 1, with
    one push of high (low) advantage and the others 0, must raise (lower) that push's
    log-prob: to first order its change is lr |grad log d(push)|^2 A / B."""
    params, _, loss, log_prob = disturber_of(script)
    batch = disturber_batch(script, params, log_prob, [advantage, 0.0, 0.0, 0.0], [1.0] * 4)
    grads = jax.grad(lambda p: loss(p, batch)[0])(params)
    stepped = jax.tree.map(lambda p, g: p - 1e-3 * g, params, grads)
    change = float(log_prob(stepped, batch)[0] - log_prob(params, batch)[0])
    assert change * np.sign(advantage) > 1e-5, change


# ------------------------------------------------------------------------------- eta's guard


@ALL_SCRIPTS
def test_eta_skips_a_rollout_of_tiny_forces(script):
    """Mean ||d|| 0.01 < --eta-min-force-norm 0.05: sum C / sum ||d|| (here 30 / 1) measures
    cost the pushes did not cause, so eta stays; at mean 0.06 it moves to 0.9 + 0.1 x 30 / 6."""
    min_force = script.Args(**({"policy": "p.npz"} if script is ad else {})).eta_min_force_norm
    assert min_force == 0.05
    eta, skipped = script.eta_update(1.0, 30.0, 1.0, 100, min_force)
    assert float(eta) == 1.0 and bool(skipped)
    eta, skipped = script.eta_update(1.0, 30.0, 6.0, 100, min_force)
    assert float(eta) == pytest.approx(1.4) and not bool(skipped)


@TRAINING_SCRIPTS
def test_the_training_step_honours_the_eta_guard(script, monkeypatch):
    """train_step with its rollout replaced by one whose every push has the same ||d||: at
    0.01, below the guard's 0.05, eta stays at 1.5 and hinf/eta_update_skipped is 1; at 0.2
    eta = 0.9 x 1.5 + 0.1 x sum C / sum ||d||."""
    toy, _ = toy_training(script, num_envs=8, rollout_length=4, num_minibatches=2, eta=1.5)
    assert toy.args.eta_min_force_norm == 0.05
    zeros = jnp.zeros((4, 8))
    ends = script.EpisodeEnds(**{field: zeros for field in script.EpisodeEnds._fields
                                 if field != "reward_terms"}, reward_terms={"orientation": zeros})
    rollout = {}  # the transitions of the step being traced
    monkeypatch.setattr(script, "rollout",
                        lambda args, batched, networks, ts: (ts, rollout["tr"], ends))

    def train_step(ts, tr):
        rollout["tr"] = tr
        return script.train_step(toy.args, toy.batched, toy.networks, toy.optimisers, ts)

    train_step = jax.jit(train_step)
    tr = synthetic_transitions(script, T=4, N=8)._replace(privileged_obs=jnp.zeros((4, 8, 7)))
    ts, metrics = train_step(toy.ts, tr._replace(force_norm=jnp.full((4, 8), 0.01)))
    assert float(ts.eta) == 1.5 and float(metrics["hinf/eta_update_skipped"]) == 1.0
    ts, metrics = train_step(toy.ts, tr._replace(force_norm=jnp.full((4, 8), 0.2)))
    expected = 0.9 * 1.5 + 0.1 * float(jnp.sum(tr.cost)) / (0.2 * tr.cost.size)
    assert float(ts.eta) == pytest.approx(expected, rel=1e-5)
    assert float(metrics["hinf/eta_update_skipped"]) == 0.0


def test_the_attack_step_honours_the_eta_guard():
    """attack_disturber.attack_step on one-step episodes of ||d|| = 0.01 each: eta stays (the
    existing attack test covers only ||d|| = 0)."""
    tr = one_step_transitions(jnp.zeros((8, 16, 5)), jnp.full((8, 16), 0.6),
                              jnp.full((8, 16), 0.01), jnp.zeros((8, 16, 3)), jnp.zeros((8, 16)))
    args, networks, optimisers, ts = fake_update_inputs()
    ts, metrics = attack_step_on(args, networks, optimisers, ts, tr)
    assert float(ts.eta) == 1.0 and bool(metrics["hinf/eta_update_skipped"])
