"""Small helpers for tests: editing states, reading MuJoCo quantities natively, a physics-free
env with a delayed push."""

import types

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import State

from envs import AliengoEnv, disturbance
from tests import golden


def fresh_main(main, args):
    """main(args), a training or attack script's, with JAX's in-memory caches cleared first.
    A second trace of the same program in one process lowers to a different module (JAX reuses
    the inner functions it traced before), so the persistent cache (.jax_cache/) misses and it
    recompiles; traced from cleared caches it lowers as in a fresh process, and every repeat of
    a configuration (a resume, a rerun, a subprocess) loads the first one's compile. Measured
    on this 2-core CPU: a tiny `ours` run's repeat took 47 s this way, 134 s without."""
    jax.clear_caches()
    return main(args)


def with_info(state, **updates):
    info = dict(state.info)
    info.update(updates)
    return state.replace(info=info)


def with_qpos(state, qpos, qvel=None):
    data = state.pipeline_state
    qvel = jnp.zeros_like(data.qvel) if qvel is None else qvel
    return state.replace(pipeline_state=data.replace(qpos=jnp.asarray(qpos), qvel=qvel))


def centre_of_mass(mj_model, qpos) -> np.ndarray:
    """Whole-robot centre of mass (world, m) for a configuration, with native MuJoCo."""
    data = mujoco.MjData(mj_model)
    data.qpos[:] = np.asarray(qpos)
    mujoco.mj_fwdPosition(mj_model, data)
    return data.subtree_com[mj_model.body("trunk").id].copy()


def body_rotation(qpos) -> np.ndarray:
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, np.asarray(qpos[3:7], np.float64))
    return rot.reshape(3, 3)


def gae_reference(rewards, values, next_values, dones, gamma, lam):
    """A_t = sum_k (gamma lam)^k delta_t+k up to and including the step that ends the episode."""
    T, N = rewards.shape
    advantages = np.zeros((T, N))
    for n in range(N):
        for t in range(T):
            total, weight = 0.0, 1.0
            for k in range(t, T):
                delta = rewards[k, n] + gamma * next_values[k, n] - values[k, n]
                total += weight * delta
                if dones[k, n]:
                    break
                weight *= gamma * lam
            advantages[t, n] = total
    return advantages


class DelayedPushEnv:
    """Physics-free stand-in for the robot in which a push's effect on the cost arrives late,
    as on the real one (a 100 N push on the standing Aliengo raises C by 0.03 after one step,
    0.49 after 5, 1.02 after 10, and it falls by step 25).

    The push's x component, in units of max force, enters a delay line and moves the "tilt"
    `delay` control steps later: tilt <- decay * tilt + f_x(t - delay). The cost is
    C = min(R_task_max, base_cost + |tilt|); |tilt| > fall_tilt is a fall; y and z pushes do
    nothing and actions do nothing. The privileged observation holds the tilt, the delay line
    and the episode clock, so the cost-to-go is a function of it. Brax-State-like, batched by
    vmap, with the state.info entries the training and attack scripts read."""

    action_size = 2
    dt = 0.02
    R_task_max = 1.5
    curriculum = False
    # the Aliengo env's reset pool (without the curriculum, one fresh draw per env)
    reset_pool = AliengoEnv.reset_pool
    restart_states = AliengoEnv.restart_states

    def __init__(self, delay=5, decay=0.5, base_cost=0.2, max_force=100.0, episode_steps=50,
                 fall_tilt=1.0):
        self.delay, self.decay, self.base_cost, self.fall_tilt = delay, decay, base_cost, fall_tilt
        self.max_force, self.episode_steps = max_force, episode_steps
        self.observation_size = {"state": (2,), "privileged_state": (delay + 2,)}
        self.config = types.SimpleNamespace(max_force=max_force, action_scale=0.5)

    def _state(self, tilt, pending, step, force, cost, fell, done, reward):
        clock = step / self.episode_steps
        info = {"episode_step": step, "disturbance": force, "cost": cost, "fell": fell,
                "task_reward": self.R_task_max - cost, "terrain_level": jnp.int32(0),
                "terrain_column": jnp.int32(0), "stood_up": jnp.float32(0.0)}
        obs = {"state": jnp.stack([tilt, clock]),
               "privileged_state": jnp.concatenate([tilt[None], pending, clock[None]])}
        return State(pipeline_state={"tilt": tilt, "pending": pending}, obs=obs, reward=reward,
                     done=done, metrics={"orientation": jnp.float32(0.0)}, info=info)

    def reset(self, rng):
        zero = jnp.float32(0.0)
        return self._state(zero, jnp.zeros(self.delay), jnp.int32(0), jnp.zeros(3),
                           jnp.float32(self.base_cost), zero, zero, zero)

    def step(self, state, action):
        force = disturbance.clip_force_norm(state.info["disturbance"], self.max_force)
        pending = state.pipeline_state["pending"]
        tilt = self.decay * state.pipeline_state["tilt"] + pending[0]  # the push of t - delay
        pending = jnp.concatenate([pending[1:], force[:1] / self.max_force])
        cost = jnp.minimum(self.R_task_max, self.base_cost + jnp.abs(tilt))
        step = state.info["episode_step"] + 1
        fell = (jnp.abs(tilt) > self.fall_tilt).astype(jnp.float32)
        done = jnp.maximum(fell, (step >= self.episode_steps).astype(jnp.float32))
        return self._state(tilt, pending, step, force, cost, fell, done,
                           jnp.maximum(0.0, 1.0 - jnp.abs(tilt)))

    def curriculum_move(self, state):
        return jnp.int32(0)


def random_actor_arrays(obs_size: int, hidden: int, seed: int = 0) -> dict:
    """A one-hidden-layer actor with its normaliser, in the training scripts' policy.npz key
    format (float32, small random weights); callers add __meta__."""
    rng = np.random.default_rng(seed)
    actor = "actor['params']"
    arrays = {
        f"{actor}['MLP_0']['Dense_0']['kernel']": 0.05 * rng.standard_normal((obs_size, hidden)),
        f"{actor}['MLP_0']['Dense_0']['bias']": np.zeros(hidden),
        f"{actor}['MLP_0']['Dense_1']['kernel']": 0.05 * rng.standard_normal((hidden, 12)),
        f"{actor}['MLP_0']['Dense_1']['bias']": np.zeros(12),
        f"{actor}['log_std']": np.full(12, np.log(0.5)),
        "obs_mean": np.zeros(obs_size), "obs_var": np.ones(obs_size),
    }
    return {k: v.astype(np.float32) for k, v in arrays.items()}


def assert_resume_matches_an_uninterrupted_run(golden_name, resumed, run_uninterrupted):
    """resumed (a log) against the golden record of the uninterrupted run, which also shows
    that refactors keep the numbers; without a record for this host, against the
    uninterrupted run itself (run_uninterrupted() writes runs/straight), exactly. The record
    saves the suite a third run of the configuration."""
    if golden.load(golden_name) is not None:
        golden.assert_matches(golden_name, resumed)
        return
    run_uninterrupted()
    assert golden.comparable(golden.read_log("straight")) == golden.comparable(resumed)
    golden.assert_matches(golden_name, resumed)  # warns that this host has no record


def transition(script, **fields):
    """script.Transition of fields, pi_old's log std zeros like the action mean unless given."""
    fields.setdefault("action_log_std", jnp.zeros_like(jnp.asarray(fields["action_mean"])))
    return script.Transition(**fields)
