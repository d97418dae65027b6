"""The Aliengo script's velocity estimator: it regresses the true base velocity, it learns from
that regression only, the actor reads its estimate, and every reader of the policy file
(envs/policy.py, the export, the NumPy controller) runs it before the actor."""

import types

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import export_policy
import hinf_ppo_aliengo as hp
from deploy.numpy_policy import NumpyPolicy
from envs import aliengo, legged
from envs.policy import PolicyFileError, load_policy

OBS, PRIVILEGED, ACTIONS, B = 270, 260, 12, 64
LIN_VEL = slice(legged.PROPRIO_SIZE, legged.PROPRIO_SIZE + 3)  # after the clean frame


def small_networks(**overrides):
    args = hp.validate(hp.Args(actor_hidden=(16,), critic_hidden=(16,), estimator_hidden=(32,),
                               num_devices=1, disturber="none", hinf_loss=False, **overrides))
    return args, hp.make_networks(args, types.SimpleNamespace(action_size=ACTIONS))


def init_params(networks, seed=0):
    k = jax.random.split(jax.random.PRNGKey(seed), 4)
    return {"actor": networks.actor.init(k[0], jnp.zeros((1, OBS + 3))),
            "critic": networks.critic.init(k[1], jnp.zeros((1, PRIVILEGED))),
            "cost_critic": networks.cost_critic.init(k[2], jnp.zeros((1, PRIVILEGED))),
            "estimator": networks.estimator.init(k[3], jnp.zeros((1, OBS)))}


def batch_of(seed=1):
    """A minibatch whose true velocity is a fixed linear function of the observation."""
    k = jax.random.split(jax.random.PRNGKey(seed), 4)
    obs = jax.random.normal(k[0], (B, OBS))
    privileged = jax.random.normal(k[1], (B, PRIVILEGED))
    privileged = privileged.at[:, LIN_VEL].set(obs[:, :3] * 0.7 - obs[:, 3:6] * 0.2)
    zeros = jnp.zeros(B)
    return hp.Batch(obs=obs, privileged_obs=privileged,
                    action=jax.random.normal(k[2], (B, ACTIONS)), log_prob=zeros,
                    advantage=jax.random.normal(k[3], (B,)), value=zeros, returns=zeros,
                    cost_value=zeros, cost_returns=zeros, h=zeros,
                    action_mean=jnp.zeros((B, ACTIONS)), action_log_std=jnp.zeros((B, ACTIONS)))


STATS = (hp.RunningStats.create(OBS), hp.RunningStats.create(PRIVILEGED))


def test_the_estimator_target_is_the_privileged_base_velocity():
    assert hp.LIN_VEL == aliengo.privileged_slice("lin_vel") == LIN_VEL


def test_the_loss_adds_the_estimators_squared_error():
    args, networks = small_networks()
    params, batch = init_params(networks), batch_of()
    loss, metrics = hp.actor_critic_loss(params, batch, networks, STATS, 0.0, args)
    without, _ = hp.actor_critic_loss(params, batch, networks, STATS, 0.0,
                                      hp.validate(hp.Args(**{**vars(args), "estimator_coef": 0.0})))
    estimate = networks.estimator.apply(params["estimator"], STATS[0].normalise(batch.obs))
    reference = jnp.mean(jnp.sum((estimate - batch.privileged_obs[:, LIN_VEL]) ** 2, -1))
    np.testing.assert_allclose(metrics["estimator_loss"], reference, rtol=1e-5)
    np.testing.assert_allclose(loss - without, reference, rtol=1e-4)


def test_the_estimator_learns_from_its_regression_only():
    """With estimator_coef 0 the policy's objective sends no gradient to the estimator (its
    estimate enters the actor with the gradient stopped); the actor does read the estimate."""
    args, networks = small_networks(estimator_coef=0.0)
    params, batch = init_params(networks), batch_of()
    grads = jax.grad(lambda p: hp.actor_critic_loss(p, batch, networks, STATS, 0.0, args)[0])(
        params)
    assert all(float(jnp.max(jnp.abs(g))) == 0.0 for g in jax.tree.leaves(grads["estimator"]))
    assert float(optax.global_norm(grads["actor"])) > 0
    obs_norm = STATS[0].normalise(batch.obs)
    actor_obs, estimate = hp.actor_input(networks, params, obs_norm)
    assert actor_obs.shape == (B, OBS + 3)
    np.testing.assert_array_equal(actor_obs[:, OBS:], estimate)
    other = {**params, "estimator": init_params(networks, seed=5)["estimator"]}
    mean = networks.actor.apply(params["actor"], actor_obs)[0]
    other_mean = networks.actor.apply(params["actor"], hp.actor_input(networks, other,
                                                                      obs_norm)[0])[0]
    assert float(jnp.max(jnp.abs(mean - other_mean))) > 1e-6


def test_gradient_steps_on_the_loss_fit_the_velocity():
    args, networks = small_networks()
    params, batch = init_params(networks), batch_of()
    optimiser = optax.adam(1e-3)
    opt_state = optimiser.init(params)

    @jax.jit
    def step(params, opt_state):
        grads, metrics = jax.grad(hp.actor_critic_loss, has_aux=True)(
            params, batch, networks, STATS, 0.0, args)
        updates, opt_state = optimiser.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, metrics["estimator_loss"]

    losses = []
    for _ in range(300):
        params, opt_state, loss = step(params, opt_state)
        losses.append(float(loss))
    assert losses[-1] < 0.05 * losses[0], (losses[0], losses[-1])


def test_no_estimator_leaves_the_actor_on_the_observation():
    args, networks = small_networks(velocity_estimator=False)
    assert networks.estimator is None
    obs_norm = jnp.ones((3, OBS))
    actor_obs, estimate = hp.actor_input(networks, {}, obs_norm)
    assert estimate is None and actor_obs is obs_norm


@pytest.fixture(scope="module")
def policy_file(tmp_path_factory):
    """save_policy's file for random networks with an estimator, and those networks."""
    args, networks = small_networks()
    params = init_params(networks)
    rng = np.random.default_rng(0)
    obs_stats = hp.RunningStats(jnp.asarray(rng.normal(size=OBS), jnp.float32),
                                jnp.asarray(rng.uniform(0.01, 4.0, OBS), jnp.float32),
                                jnp.float32(1000.0))
    train_state = types.SimpleNamespace(params=params, obs_stats=obs_stats, iteration=7)
    env = types.SimpleNamespace(observation_size={"state": (OBS,)}, action_size=ACTIONS,
                                config=aliengo.AliengoConfig(), dt=0.02)
    path = str(tmp_path_factory.mktemp("policy") / "policy.npz")
    hp.save_policy(path, train_state, args, env)
    obs = rng.normal(size=(128, OBS)).astype(np.float32) * 3.0
    obs_norm = obs_stats.normalise(jnp.asarray(obs))
    expected = networks.actor.apply(params["actor"], hp.actor_input(networks, params,
                                                                    obs_norm)[0])[0]
    return path, obs, np.asarray(expected)


def test_the_policy_file_runs_the_estimator_then_the_actor(policy_file):
    path, obs, expected = policy_file
    policy = load_policy(path)
    assert policy.meta["velocity_estimator"] is True
    assert policy.input_size == OBS and len(policy.estimator) == 2
    np.testing.assert_allclose(np.asarray(policy.mean(jnp.asarray(obs))), expected, atol=1e-5)
    np.testing.assert_allclose(policy.mean(obs, xp=np), expected, atol=1e-5)


def test_the_export_runs_the_estimator_with_numpy(policy_file, tmp_path):
    path, obs, expected = policy_file
    npz_path, json_path = export_policy.export(path, str(tmp_path))
    policy = NumpyPolicy(npz_path, json_path)
    assert policy.obs_size == OBS
    np.testing.assert_allclose(policy.act(obs), expected, atol=1e-5)
    assert NumpyPolicy(npz_path, json_path).manifest["estimator"]["layers"] == [[OBS, 32], [32, 3]]


def test_an_estimator_that_does_not_feed_the_actor_is_refused(policy_file, tmp_path):
    with np.load(policy_file[0]) as data:
        arrays = dict(data)
    arrays["estimator['params']['Dense_1']['kernel']"] = np.zeros((32, 5), np.float32)
    arrays["estimator['params']['Dense_1']['bias']"] = np.zeros(5, np.float32)
    bad = str(tmp_path / "bad.npz")
    np.savez(bad, **arrays)
    with pytest.raises(PolicyFileError, match="plus the estimator's 5 outputs"):
        load_policy(bad)


def test_an_estimator_blind_to_the_command_ignores_it_in_training_and_in_its_file(tmp_path):
    """--no-estimator-sees-command: the estimate does not change with the command entries of
    any frame, and the policy file (its first layer's weights for them zeroed) gives the
    training script's actions without knowing the mask."""
    env = types.SimpleNamespace(observation_size={"state": (OBS,)}, action_size=ACTIONS,
                                config=aliengo.AliengoConfig(), dt=0.02)
    args = hp.validate(hp.Args(actor_hidden=(16,), critic_hidden=(16,), estimator_hidden=(32,),
                               num_devices=1, estimator_sees_command=False))
    networks = hp.make_networks(args, env)
    params = init_params(networks)
    obs = jax.random.normal(jax.random.PRNGKey(3), (B, OBS))
    commands = np.zeros(OBS, bool)
    for start in range(0, OBS, legged.PROPRIO_SIZE):
        commands[start:start + 3] = True
    other = jnp.where(commands, obs + 5.0, obs)  # new commands, all else equal
    _, estimate = hp.actor_input(networks, params, obs)
    _, estimate_other = hp.actor_input(networks, params, other)
    np.testing.assert_array_equal(estimate, estimate_other)
    seeing = hp.make_networks(hp.validate(hp.Args(**{**vars(args),
                                                     "estimator_sees_command": True})), env)
    assert float(jnp.max(jnp.abs(hp.actor_input(seeing, params, obs)[1]
                                 - hp.actor_input(seeing, params, other)[1]))) > 1e-3
    stats = hp.RunningStats.create(OBS)
    path = str(tmp_path / "policy.npz")
    hp.save_policy(path, types.SimpleNamespace(params=params, obs_stats=stats, iteration=1),
                   args, env)
    policy = load_policy(path)
    assert policy.meta["estimator_sees_command"] is False
    expected = networks.actor.apply(params["actor"], hp.actor_input(networks, params, obs)[0])[0]
    np.testing.assert_allclose(np.asarray(policy.mean(obs)), np.asarray(expected), atol=1e-5)


def test_the_estimator_steps_at_its_own_learning_rate():
    """The KL schedule sets the actor's and critics' Adam step; the estimator's stays at
    --estimator-learning-rate. Adam's first step moves every parameter with a gradient by the
    step size (m / sqrt(v) = g / |g|), so one update shows each network's rate."""
    T, N = 4, 16
    args, networks = small_networks(num_envs=N, rollout_length=T, num_minibatches=1,
                                    update_epochs=1, learning_rate=1e-4, desired_kl=0.0,
                                    estimator_learning_rate=3e-3)  # no schedule: 1e-4 stays
    params = init_params(networks)
    optimiser = hp.make_optimiser()(learning_rate=args.learning_rate)
    train_state = hp.TrainState(
        params=params, opt_state=optimiser.init(params), disturber_params={},
        disturber_opt_state=(), obs_stats=STATS[0], privileged_stats=STATS[1],
        eta=jnp.float32(1.0), lagrange_lambda=jnp.float32(0.0), learning_rate=jnp.float32(1e-4),
        env_state=None, episode_return=None, episode_length=None, iteration=jnp.int32(0),
        rng=jax.random.PRNGKey(0))
    batch = jax.tree.map(lambda x: x.reshape((T, N) + x.shape[1:]), batch_of())
    batch = batch._replace(action_log_std=jnp.broadcast_to(  # pi_old's
        params["actor"]["params"]["log_std"], batch.action.shape))
    new_state, _ = hp.ppo_update(args, networks, (optimiser, optimiser), train_state, batch)

    def largest_step(name):
        return max(float(jnp.max(jnp.abs(a - b))) for a, b in zip(
            jax.tree.leaves(new_state.params[name]), jax.tree.leaves(params[name])))

    assert largest_step("estimator") == pytest.approx(3e-3, rel=1e-3)
    assert largest_step("actor") == pytest.approx(1e-4, rel=1e-3)
    assert largest_step("critic") == pytest.approx(1e-4, rel=1e-3)
