"""benchmarks/learning_speed.py without training: its flag checks (one `error:` line, exit code
2, nothing written, as tests/test_bad_inputs.py checks the other programs), ours' curve read
from a hand-made metrics.jsonl, the brax-side task-reward tap on a physics-free toy env through
the same wrappers ppo.train gets, and the whole run with ours' process and brax's ppo.train
faked (the toy env stepped through the benchmark's wrappers as brax's epochs would)."""

import json
import os
import types

import jax
import jax.numpy as jnp
import pytest
from brax.envs.base import Env, State

import benchmarks.learning_speed as ls

BAD = [  # (flags, the words of the one error line)
    (["--num-envs", "0"], "--num-envs: must be >= 1, got 0"),
    (["--update-epochs", "-1"], "--update-epochs: must be >= 1, got -1"),
    (["--iterations", "2"], "--iterations: must be >= 3"),
    (["--seed", "-1"], "--seed: must be >= 0"),
    (["--rollout-length", "6"], "--num-minibatches: 4 does not divide --rollout-length 6"),
    (["--num-envs", "10"], "--num-minibatches: 4 does not divide --num-envs 10"),
    (["--terrain", "curriculum"], "--terrain: curriculum moves robots between levels"),
    (["--terrain", "moon"], "--terrain: unknown terrain 'moon'"),
    (["--out", "a_file.txt/out"], "a_file.txt is a file, not a folder"),
    (["--out", "full"], "--out: full is not empty"),
]


@pytest.mark.parametrize("flags,words", BAD, ids=[" ".join(f) for f, _ in BAD])
def test_a_mistake_is_one_line_exit_2_and_writes_nothing(flags, words, tmp_path, monkeypatch,
                                                         capfd):
    def started(*args, **kwargs):
        raise AssertionError(f"{flags} passed every check")

    monkeypatch.setattr(ls, "run_ours", started)
    monkeypatch.setattr(ls, "run_brax", started)
    monkeypatch.chdir(tmp_path)
    (tmp_path / "a_file.txt").write_text("x")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "something").write_text("x")
    before = sorted(p.name for p in tmp_path.rglob("*"))
    capfd.readouterr()
    code = ls.cli(flags)
    out, err = capfd.readouterr()
    assert code == 2, (out, err)
    assert "Traceback" not in out + err
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and words in lines[0], err
    assert sorted(p.name for p in tmp_path.rglob("*")) == before  # nothing written


def test_ours_curve_from_a_metrics_file(tmp_path):
    """Hand-computed: iterations of 30 (the compile), 2, 4 and 3 s; the median of the last
    three, 3 s, stands for the first when compiles are excluded; rewards as logged (None where
    the run logged none)."""
    rows = [(30.0, 0.1), (2.0, 0.2), (4.0, None), (3.0, 0.4)]
    path = tmp_path / "metrics.jsonl"
    path.write_text("".join(
        json.dumps({"iteration": i + 1, "env_steps": 64 * (i + 1), "charts/iteration_s": s,
                    "charts/task_reward": r, "charts/steps_per_s": 64 / s}) + "\n"
        for i, (s, r) in enumerate(rows)))
    c = ls.read_ours_curve(str(path), iterations=4, steps_per_iteration=64)
    assert c["env_steps"] == [64, 128, 192, 256]
    assert c["task_reward"] == [0.1, 0.2, None, 0.4]
    assert c["wall_s"] == [30.0, 32.0, 36.0, 39.0]
    assert c["wall_s_excluding_compiles"] == [3.0, 5.0, 9.0, 12.0]
    assert ls.curve([1, 2, 3, 4], [20, 10, 1, 3], [0, 0, 0, 0], 2)[
        "wall_s_excluding_compiles"] == [2.0, 4.0, 5.0, 8.0]  # brax's two compiling epochs
    assert ls.tail_mean([0.0] * 18 + [0.5, None]) == 0.5
    with pytest.raises(RuntimeError, match="expected iterations 1..5"):
        ls.read_ours_curve(str(path), iterations=5, steps_per_iteration=64)


class Toy(Env):
    """A physics-free env with the info entries the tap reads: task reward 0.1 x the step of
    its episode, a time-out (truncation, done) at the fourth step."""

    def reset(self, rng):
        info = {"rng": rng, "episode_step": jnp.int32(0), "task_reward": jnp.float32(0.0),
                "truncation": jnp.float32(0.0)}
        return State(jnp.zeros(2), {"state": jnp.zeros(2)}, jnp.float32(0.0), jnp.float32(0.0),
                     {"term": jnp.float32(0.0)}, info)

    def step(self, state, action):
        step = state.info["episode_step"] + 1
        done = (step >= 4).astype(jnp.float32)
        info = {**state.info, "episode_step": step, "task_reward": 0.1 * step,
                "truncation": done}
        return state.replace(pipeline_state=state.pipeline_state + 1.0, reward=jnp.float32(1.0),
                             done=done, info=info)

    observation_size = property(lambda self: {"state": (2,)})
    action_size = property(lambda self: 1)
    backend = property(lambda self: "toy")


def test_the_tap_reports_each_transitions_task_reward_through_the_auto_reset():
    """2 envs, unrolls of 4 steps: each env's task rewards are 0.1, 0.2, 0.3, 0.4 (its
    time-out), and the same again after the info reset: one report per unroll, of sum 2 x 1.0
    over 8 transitions; info["time_out"] stays 1 at the time-out step, through the reset."""
    sink = ls.TaskRewardSink()
    env = ls.make_wrap(sink, unroll_length=4)(Toy(), episode_length=1000, action_repeat=1)
    state = jax.jit(env.reset)(jax.random.split(jax.random.PRNGKey(0), 2))

    @jax.jit
    def unroll(state):
        def f(state, _):
            state = env.step(state, jnp.zeros((2, 1)))
            return state, (state.info["time_out"], state.info["episode_step"])
        return jax.lax.scan(f, state, None, length=4)

    for _ in range(2):
        state, (time_out, episode_step) = unroll(state)
        jax.effects_barrier()
        total, count = sink.take()
        assert count == 8 and total == pytest.approx(2.0, rel=1e-6)
        assert time_out[:, 0].tolist() == [0.0, 0.0, 0.0, 1.0]
        assert episode_step[:, 0].tolist() == [1, 2, 3, 0]  # the env's clock restarted
    # brax's episode bookkeeping sums the copy in state.metrics: the finished episode's 1.0
    assert state.info["episode_metrics"]["task_reward_per_step"][0] == pytest.approx(1.0)


def test_the_whole_run_with_ours_process_and_brax_train_faked(tmp_path, monkeypatch, capfd):
    """cli -> ours' command and curve, brax's settings, its epochs' task reward through the
    tap (toy env: 0.1 + 0.2 + 0.3 + 0.4 per env and unroll of 4: mean 0.25), the JSON and the
    figure."""
    import hinf_ppo_aliengo as hp

    commands, settings_seen = [], []

    def run_ours(args, report=print):
        commands.append(ls.ours_command(args))
        path = tmp_path / "metrics.jsonl"
        path.write_text("".join(json.dumps({
            "iteration": i, "env_steps": 8 * i, "charts/iteration_s": [9.0, 1.0, 1.0][i - 1],
            "charts/task_reward": 0.1 * i}) + "\n" for i in (1, 2, 3)))
        return ls.read_ours_curve(str(path), 3, 8)

    def train(environment, wrap_env_fn, episode_length, network_factory, progress_fn,
              policy_params_fn, **settings):
        settings_seen.append(settings)
        n, t = settings["num_envs"], settings["unroll_length"]
        env = wrap_env_fn(Toy(), episode_length=episode_length, action_repeat=1)
        state = env.reset(jax.random.split(jax.random.PRNGKey(0), n))
        unroll = jax.jit(lambda s: jax.lax.scan(
            lambda s, _: (env.step(s, jnp.zeros((n, 1))), None), s, None, length=t)[0])
        policy_params_fn(0, None, None)
        for epoch in range(1, settings["num_evals"]):
            state = unroll(state)
            policy_params_fn(epoch * n * t, None, None)
            progress_fn(epoch * n * t, {"training/sps": 16.0})

    monkeypatch.setattr(ls, "run_ours", run_ours)
    monkeypatch.setattr(ls.ppo, "train", train)
    monkeypatch.setattr(hp, "make_training", lambda args: (types.SimpleNamespace(
        episode_steps=1000),))
    monkeypatch.chdir(tmp_path)
    cache = jax.config.jax_enable_compilation_cache
    try:
        assert ls.cli(["--num-envs", "2", "--rollout-length", "4", "--num-minibatches", "2",
                       "--iterations", "3", "--out", "new/out"]) == 0
    finally:
        jax.config.update("jax_enable_compilation_cache", cache)
    command = commands[0][2:]
    for flag, value in [("--num-envs", "2"), ("--rollout-length", "4"),
                        ("--num-minibatches", "2"), ("--update-epochs", "5"),
                        ("--iterations", "3"), ("--terrain", "flat"), ("--disturber", "none"),
                        ("--run-name", ls.OURS_RUN_NAME)]:
        assert command[command.index(flag) + 1] == value
    assert {"--no-hinf-loss", "--no-velocity-estimator"} <= set(command)
    s = settings_seen[0]
    assert (s["batch_size"], s["num_minibatches"], s["num_updates_per_batch"]) == (1, 2, 5)
    assert (s["num_timesteps"], s["num_evals"], s["log_training_metrics"]) == (24, 4, False)
    assert (s["vf_loss_coefficient"], s["clipping_epsilon_value"], s["bootstrap_on_timeout"],
            s["learning_rate_schedule"]) == (2.0, 0.2, True, "ADAPTIVE_KL")
    result = json.loads((tmp_path / "new" / "out" / "learning_speed.json").read_text())
    assert result["ours"]["task_reward"] == pytest.approx([0.1, 0.2, 0.3])
    assert result["ours"]["wall_s_excluding_compiles"] == [1.0, 2.0, 3.0]
    assert result["brax"]["env_steps"] == [8, 16, 24]
    assert result["brax"]["task_reward"] == pytest.approx([0.25] * 3, rel=1e-6)
    assert result["brax"]["brax_reported_iteration_s"] == [0.5] * 3
    assert "logger_task_reward_per_step" not in result["brax"]
    assert result["versions"]["brax"] and result["args"]["num_envs"] == 2
    assert (tmp_path / "new" / "out" / "learning_speed.png").stat().st_size > 10_000
    assert "brax | it     3 | steps         24 | task 0.250" in capfd.readouterr().out
