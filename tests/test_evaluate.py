"""evaluate.py: the protocols' force schedules (pure functions, and as recorded in a rollout),
fall counting and the after-fall rule on constructed trajectories, the Student t interval
against table values, end-to-end runs writing JSON and figures, and the one-line errors.

Three programs are compiled (Aliengo scheduled forces, Aliengo attack, A1 biped impulses); the
CLI run with --video reuses the first from the persistent cache.
"""

import json
import math
import os
import re
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import evaluate
from envs.policy import save_attacker

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
T_EPISODE = 1000  # 20 s of 0.02 s control steps
OBS_SIZE = 270
PRIVILEGED_SIZE = {"aliengo": 260}
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


# ---------------------------------------------------------------------------------------------
# files
# ---------------------------------------------------------------------------------------------


def write_policy(path, robot="aliengo", obs_size=OBS_SIZE, hidden=(8,)):
    """A zero-weight actor in the training scripts' policy.npz format: action 0 always."""
    sizes = [obs_size, *hidden, 12]
    arrays = {}
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        arrays[f"actor['params']['MLP_0']['Dense_{i}']['kernel']"] = np.zeros((a, b), np.float32)
        arrays[f"actor['params']['MLP_0']['Dense_{i}']['bias']"] = np.zeros(b, np.float32)
    arrays["actor['params']['log_std']"] = np.full(12, math.log(0.5), np.float32)
    arrays["obs_mean"] = np.zeros(obs_size, np.float32)
    arrays["obs_var"] = np.ones(obs_size, np.float32)
    meta = {"script": "test", "robot": robot, "iteration": 0, "actor_hidden": list(hidden),
            "variant": None}
    arrays["__meta__"] = np.array(json.dumps(meta))
    np.savez(path, **arrays)
    return str(path)


def write_attacker(path, output_bias, robot="aliengo", max_force=100.0, inputs=260):
    """An attacker whose output is the constant output_bias (units of max_force)."""
    params = {"params": {
        "MLP_0": {"Dense_0": {"kernel": np.zeros((inputs, 4), np.float32),
                              "bias": np.zeros(4, np.float32)},
                  "Dense_1": {"kernel": np.zeros((4, 3), np.float32),
                              "bias": np.asarray(output_bias, np.float32)}},
        "log_std": np.zeros(3, np.float32)}}
    save_attacker(str(path), params, np.zeros(inputs), np.ones(inputs),
                  {"robot": robot, "max_force": max_force, "policy": "test"})
    return str(path)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("evaluate")
    return {
        "a": write_policy(d / "a.npz"),
        "b": write_policy(d / "b.npz"),
        "biped": write_policy(d / "biped.npz", robot="a1_biped"),
        "small": write_policy(d / "small.npz", obs_size=100),
        "attacker": write_attacker(d / "attacker.npz", [0.5, 0.0, 0.0]),
        "dir": d,
    }


def schedule(schedule_id, num_seeds, num_steps=T_EPISODE, heading=None, axis=0):
    """(T, n, 3) forces of a scheduled protocol over an episode, through the rollout's switch."""
    _, rngs = evaluate.seed_keys(0, num_seeds)
    heading = jnp.zeros(num_seeds) if heading is None else heading
    fn = jax.jit(jax.vmap(
        lambda t: evaluate.scheduled_force(jnp.int32(schedule_id), t, rngs, heading,
                                           jnp.int32(axis)), ))
    return np.asarray(fn(jnp.arange(num_steps)))


def active_steps(period, duration, num_steps=T_EPISODE):
    t = np.arange(num_steps)
    return (t // period >= 1) & (t % period < duration)


# ---------------------------------------------------------------------------------------------
# force schedules
# ---------------------------------------------------------------------------------------------


def test_none_applies_nothing():
    assert not np.any(schedule(evaluate.SCHEDULE_IDS["none"], 4, 50))


def test_continuous_forces_every_step_uniform_magnitude_and_direction():
    forces = schedule(evaluate.SCHEDULE_IDS["continuous"], 64)  # (1000, 64, 3)
    magnitude = np.linalg.norm(forces, axis=-1)
    assert magnitude.min() >= 0.0 and magnitude.max() <= 100.0 + 1e-3
    # uniform in [0, 100]: mean 50, quartiles at 25 / 50 / 75
    assert abs(magnitude.mean() - 50.0) < 1.0
    for q, expected in ((25, 25.0), (50, 50.0), (75, 75.0)):
        assert abs(np.percentile(magnitude, q) - expected) < 1.5
    # direction uniform on the sphere: mean ~0, each coordinate uniform in [-1, 1]
    unit = forces / magnitude[..., None]
    assert np.all(np.abs(unit.reshape(-1, 3).mean(0)) < 0.02)
    for k in range(3):
        assert abs(np.mean(unit[..., k] > 0.5) - 0.25) < 0.01
    # a new draw every control step, and for every seed
    assert np.all(np.linalg.norm(forces[1:] - forces[:-1], axis=-1) > 0)
    assert np.all(np.linalg.norm(forces[:, 0] - forces[:, 1], axis=-1) > 0)


def test_sudden_150N_for_half_a_second_every_four_seconds():
    n = 256
    forces = schedule(evaluate.SCHEDULE_IDS["sudden"], n)
    magnitude = np.linalg.norm(forces, axis=-1)
    active = active_steps(200, 25)  # 4 s and 0.5 s at 50 Hz; first push at 4 s
    assert np.flatnonzero(active)[[0, -1]].tolist() == [200, 824] and active.sum() == 100
    np.testing.assert_allclose(magnitude[active], 150.0, rtol=1e-5)
    assert np.all(forces[~active] == 0.0)
    starts = [200, 400, 600, 800]
    for s in starts:  # one direction for the whole push
        np.testing.assert_allclose(forces[s:s + 25], np.broadcast_to(forces[s], (25, n, 3)),
                                   atol=1e-4)
    first = forces[starts] / 150.0  # (4 pushes, n, 3) unit vectors
    assert np.all(np.linalg.norm(first[1:] - first[:-1], axis=-1) > 1e-3)  # new each push
    assert np.all(np.abs(first.reshape(-1, 3).mean(0)) < 0.07)  # uniform on the sphere
    for k in range(3):
        assert abs(np.mean(first[..., k] > 0.5) - 0.25) < 0.04
    assert evaluate.force_events("sudden", T_EPISODE) == [
        (4.0, 4.5), (8.0, 8.5), (12.0, 12.5), (16.0, 16.5)]


@pytest.mark.parametrize("axis", [0, 1])
def test_biped_impulses_every_five_seconds_along_one_axis(axis):
    n = 128
    forces = schedule(evaluate.SCHEDULE_IDS["biped-impulse"], n, axis=axis)
    active = active_steps(250, 10)  # 5 s and 0.2 s; pushes at 5, 10, 15 s
    assert np.flatnonzero(active)[[0, -1]].tolist() == [250, 759] and active.sum() == 30
    assert np.all(forces[~active] == 0.0)
    other = [k for k in range(3) if k != axis]
    assert np.all(forces[..., other] == 0.0)  # along +-x or +-y of the heading only
    along = forces[active][..., axis]  # (30, n)
    assert np.all((np.abs(along) >= 100.0 - 1e-3) & (np.abs(along) <= 150.0 + 1e-3))
    assert np.abs(along).min() < 105 and np.abs(along).max() > 145  # spread over [100, 150]
    assert 0.4 < np.mean(along > 0) < 0.6  # both signs
    for s in (250, 500, 750):  # constant during a push (the heading does not turn here)
        np.testing.assert_array_equal(forces[s:s + 10], np.broadcast_to(forces[s], (10, n, 3)))
    assert evaluate.force_events("biped-impulse", T_EPISODE) == [
        (5.0, 5.2), (10.0, 10.2), (15.0, 15.2)]


def test_biped_impulse_follows_the_heading():
    n = 16
    local = schedule(evaluate.SCHEDULE_IDS["biped-impulse"], n, axis=0)
    turned = schedule(evaluate.SCHEDULE_IDS["biped-impulse"], n, axis=0,
                      heading=jnp.full(n, np.pi / 2))  # facing world +y
    np.testing.assert_allclose(turned[..., 1], local[..., 0], atol=1e-3)
    np.testing.assert_allclose(turned[..., 0], 0.0, atol=1e-3)


def test_attack_force_is_the_attackers_clipped_mean(files, tmp_path):
    privileged = jnp.asarray(np.random.default_rng(0).normal(size=(5, 260)), jnp.float32)
    attacker = evaluate.load_attacker(files["attacker"])
    forces = np.asarray(evaluate.attack_force(attacker, privileged))
    np.testing.assert_allclose(forces, np.tile([50.0, 0.0, 0.0], (5, 1)), atol=1e-4)
    big = evaluate.load_attacker(write_attacker(tmp_path / "big.npz", [3.0, 4.0, 0.0]))
    np.testing.assert_allclose(np.asarray(evaluate.attack_force(big, privileged)),
                               np.tile([60.0, 80.0, 0.0], (5, 1)), atol=1e-3)  # norm 1 x 100 N


# ---------------------------------------------------------------------------------------------
# falls, metrics, confidence intervals
# ---------------------------------------------------------------------------------------------


def test_sudden_sweep_pushes_every_magnitude_the_same_ways():
    """--push-force: each magnitude's pushes come at the same steps and in the same directions
    (per push and seed) as the paper's 150 N, only their size differs; 150 N itself stays on
    the constant-magnitude branch."""
    n, steps = 64, 430  # two pushes (4 s and 8 s)
    _, rngs = evaluate.seed_keys(0, n)
    heading = jnp.zeros(n)

    def forces(schedule_id, magnitude):
        fn = jax.jit(jax.vmap(lambda t: evaluate.scheduled_force(
            jnp.int32(schedule_id), t, rngs, heading, jnp.int32(0), evaluate.CONTROL_DT,
            jnp.float32(magnitude))))
        return np.asarray(fn(jnp.arange(steps)))

    paper = forces(evaluate.SCHEDULE_IDS["sudden"], 150.0)
    active = active_steps(200, 25, steps)
    for magnitude in (50.0, 75.0, 125.0, 150.0):
        swept = forces(evaluate.SUDDEN_AT_MAGNITUDE_ID, magnitude)
        assert np.all(swept[~active] == 0.0)
        np.testing.assert_allclose(np.linalg.norm(swept[active], axis=-1), magnitude, rtol=1e-5)
        np.testing.assert_allclose(swept / magnitude, paper / 150.0, atol=1e-6)
    # the constant branch ignores the runtime magnitude
    np.testing.assert_array_equal(forces(evaluate.SCHEDULE_IDS["sudden"], 50.0), paper)


def test_time_to_first_fall_on_a_hand_made_case():
    """(step of the first fall + 1) x dt; the episode length without a fall; the first of
    several falls (the biped); a fall on the first and on the last step."""
    dt, steps = 0.02, 6
    fell = np.zeros((steps, 4))
    fell[0, 0] = 1.0  # on the first step: 0.02 s
    fell[2, 1] = fell[4, 1] = 1.0  # twice: the first, at step 2, counts (0.06 s)
    fell[5, 2] = 1.0  # on the last step: 0.12 s, the episode length, but a fall
    records = {"vx": np.ones((steps, 4)), "cost": np.zeros((steps, 4)),
               "task_reward": np.zeros((steps, 4)), "fell": fell,
               "stood_up": np.zeros((steps, 4)), "force": np.zeros((steps, 4, 3))}
    for stop_at_fall in (True, False):
        per_seed, _ = evaluate.episode_metrics(records, 1.0, dt, 1.0, stop_at_fall)
        np.testing.assert_allclose(per_seed["time_to_first_fall_s"], [0.02, 0.06, 0.12, 0.12])
        np.testing.assert_array_equal(per_seed["fell"], [1.0, 1.0, 1.0, 0.0])
    np.testing.assert_array_equal(per_seed["falls"], [1.0, 2.0, 1.0, 0.0])


def test_fall_counting_on_a_constructed_trajectory():
    fell = np.array([
        [0, 0, 0],
        [0, 0, 0],
        [1, 0, 0],  # seed 0 falls at step 2
        [0, 0, 0],
        [0, 0, 1],  # seed 2 falls at step 4 and the flag stays up 2 steps: one fall
        [1, 0, 1],
        [0, 0, 0],
        [1, 0, 1],
    ])
    np.testing.assert_array_equal(evaluate.count_falls(fell), [3, 0, 2])
    np.testing.assert_array_equal(evaluate.first_fall_step(fell), [2, 8, 4])
    mask = evaluate.after_fall_mask(fell)
    np.testing.assert_array_equal(mask[:, 0], [0, 0, 1, 1, 1, 1, 1, 1])
    assert not mask[:, 1].any()


def test_metrics_after_a_fall():
    dt, steps = 0.02, 10
    fell = np.zeros((steps, 2))
    fell[4, 0] = 1.0  # seed 0 falls on step 4, seed 1 never
    records = {"vx": np.ones((steps, 2)), "cost": np.full((steps, 2), 0.2),
               "task_reward": np.full((steps, 2), 1.3), "fell": fell,
               "stood_up": np.zeros((steps, 2)), "force": np.zeros((steps, 2, 3))}
    records["force"][..., 0] = 30.0
    per_seed, vx = evaluate.episode_metrics(records, 1.0, dt, 1.5, stop_at_fall=True)
    np.testing.assert_allclose(per_seed["mean_vx"], [0.4, 1.0])  # 0 m/s from the fall on
    np.testing.assert_allclose(per_seed["tracking_error"], [0.6, 0.0])
    np.testing.assert_allclose(per_seed["fell"], [1.0, 0.0])
    np.testing.assert_allclose(per_seed["time_to_first_fall_s"], [0.1, 0.2])  # censored at T
    np.testing.assert_allclose(per_seed["mean_cost"], [(4 * 0.2 + 6 * 1.5) / 10, 0.2])
    np.testing.assert_allclose(per_seed["mean_task_reward"], [0.4 * 1.3, 1.3])
    np.testing.assert_allclose(per_seed["mean_force_N"], [30.0, 30.0])
    assert vx[5, 0] == 0.0 and vx[5, 1] == 1.0
    # the biped runs on after a fall: nothing masked, every fall counted
    fell[7, 0] = 1.0
    per_seed, _ = evaluate.episode_metrics(records, 1.0, dt, 1.5, stop_at_fall=False)
    np.testing.assert_allclose(per_seed["mean_vx"], [1.0, 1.0])
    np.testing.assert_allclose(per_seed["falls"], [2.0, 0.0])


def test_confidence_interval_is_student_t():
    # t_{0.975, dof} from a printed table: 12.706 (1), 2.776 (4), 2.042 (30), 2.040 (31)
    for dof, table in ((1, 12.706), (4, 2.776), (30, 2.042), (31, 2.040)):
        assert evaluate.t_quantile(0.975, dof) == pytest.approx(table, abs=6e-4)
    ci = evaluate.confidence_interval([1.0, 2.0, 3.0, 4.0, 5.0])
    # mean 3, s = sqrt(2.5), half width 2.7764 * 1.5811 / sqrt(5) = 1.9632
    assert ci["mean"] == pytest.approx(3.0)
    assert ci["std"] == pytest.approx(math.sqrt(2.5))
    assert ci["ci95"] == pytest.approx(1.9632, abs=1e-4)
    assert (ci["low"], ci["high"]) == pytest.approx((3.0 - 1.9632, 3.0 + 1.9632), abs=1e-4)
    values = np.random.default_rng(1).normal(2.0, 0.5, 32)
    ci = evaluate.confidence_interval(values)
    assert ci["ci95"] == pytest.approx(2.0395 * values.std(ddof=1) / math.sqrt(32), rel=1e-4)
    assert evaluate.confidence_interval([4.0])["ci95"] is None
    curve = np.stack([values, values + 1.0])  # (T=2, n=32)
    mean, low, high = evaluate.curve_interval(curve)
    assert high[1] - mean[1] == pytest.approx(ci["ci95"])
    assert mean[1] == pytest.approx(values.mean() + 1.0)


def test_fall_bar_chart_is_written(tmp_path):
    runs = [{"label": label, "axis": axis,
             "aggregate": {"falls": {"mean": m, "ci95": 0.3}}}
            for label, m0 in (("ours", 0.5), ("baseline", 1.5)) for axis, m in
            (("x", m0), ("y", m0 + 0.5))]
    plt = evaluate._pyplot()
    fig, ax = plt.subplots()
    evaluate.draw_fall_bars(ax, runs, "falls")
    path = str(tmp_path / "bars.png")
    evaluate.save_figure(fig, path)
    assert open(path, "rb").read(8) == PNG_MAGIC


# ---------------------------------------------------------------------------------------------
# end to end
# ---------------------------------------------------------------------------------------------


def check_outputs(out_dir, names):
    for name in names:
        path = os.path.join(out_dir, name)
        assert os.path.isfile(path), name
        assert os.path.getsize(path) > 2000, name
        if name.endswith(".png"):
            assert open(path, "rb").read(8) == PNG_MAGIC
    with open(os.path.join(out_dir, "metrics.json")) as f:
        return json.load(f)


def test_sudden_end_to_end_records_the_schedule(files, tmp_path):
    out = str(tmp_path / "sudden")
    result = evaluate.main(evaluate.Args(
        policy=(files["a"], files["b"]), labels=("zero-a", "zero-b"), protocol="sudden",
        seeds=3, episode_s=4.6, out_dir=out))
    saved = check_outputs(out, ["metrics.json", "tracking_zero-a.png", "tracking_zero-b.png",
                                "comparison.png"])
    assert [r["label"] for r in saved["runs"]] == ["zero-a", "zero-b"]
    assert saved["force_events_s"] == [[4.0, 4.5]]
    # what made it: the checkout's commit and the date, also in every figure's footer
    assert re.fullmatch(r"[0-9a-f]{7,}(\+changes)?|unknown", saved["commit"]), saved["commit"]
    assert re.fullmatch(r"\d{4}-\d\d-\d\d \d\d:\d\d UTC", saved["date"])
    assert evaluate.footer(saved).startswith(f"evaluate.py at {saved['commit']}, "
                                             f"{saved['date']}: 3 episodes x 4.6 s, --seed 0")
    assert len(saved["time_s"]) == 230 and saved["command_vx"] == 1.0
    for run in saved["runs"]:
        assert len(run["per_seed"]["mean_vx"]) == 3
        agg = run["aggregate"]["tracking_error"]
        assert agg["n"] == 3 and agg["low"] <= agg["mean"] <= agg["high"]
        assert len(run["curve"]["vx_mean"]) == 230
    # the recorded (applied) forces follow the schedule: nothing before 4 s, 150 N for 0.5 s
    force = np.linalg.norm(result["runs"][0]["records"]["force"], axis=-1)  # (230, 3)
    assert np.all(force[:200] == 0.0) and np.all(force[225:] == 0.0)
    np.testing.assert_allclose(force[200:225], 150.0, rtol=1e-4)
    # identical seeds and forces for both policies (same weights: same episodes)
    np.testing.assert_array_equal(result["runs"][0]["records"]["force"],
                                  result["runs"][1]["records"]["force"])
    np.testing.assert_allclose(saved["runs"][0]["per_seed"]["mean_vx"],
                               saved["runs"][1]["per_seed"]["mean_vx"])


def test_sudden_sweep_end_to_end(files, tmp_path):
    """A sweep of two magnitudes: a run per policy and magnitude on the same seeds and push
    directions, time to first fall per episode, files named by magnitude, sweep.png; the
    150 N runs equal the paper's default run."""
    out = str(tmp_path / "sweep")
    result = evaluate.main(evaluate.Args(
        policy=(files["a"],), labels=("zero",), protocol="sudden", push_force=(50.0, 150.0),
        seeds=3, episode_s=4.6, out_dir=out))
    saved = check_outputs(out, ["metrics.json", "tracking_zero_50N.png",
                                "tracking_zero_150N.png", "sweep.png"])
    assert saved["push_force_N"] == [50.0, 150.0]
    assert [(r["label"], r["push_force_N"]) for r in saved["runs"]] == [("zero", 50.0),
                                                                         ("zero", 150.0)]
    forces = [r["records"]["force"][200:225] for r in result["runs"]]  # the push at 4 s
    np.testing.assert_allclose(np.linalg.norm(forces[0], axis=-1), 50.0, rtol=1e-4)
    np.testing.assert_allclose(forces[0] / 50.0, forces[1] / 150.0, atol=1e-5)
    for run in saved["runs"]:
        ttf = np.asarray(run["per_seed"]["time_to_first_fall_s"])
        assert np.all((ttf > 0.0) & (ttf <= 4.6 + 1e-9))
        fell = np.asarray(run["per_seed"]["fell"])
        assert run["episodes_without_fall"] == int(np.sum(fell == 0.0))
        np.testing.assert_allclose(ttf[fell == 0.0], 4.6)  # censored at the episode
        assert np.all(ttf[fell > 0.0] < 4.6)  # (no fall on the last step here)
    # the default protocol, with another policy evaluated first: a policy's episodes do not
    # depend on its company (reproduce.py robustness evaluates each variant apart)
    other = str(tmp_path / "other.npz")
    with np.load(files["a"]) as data:
        arrays = dict(data)
    arrays["actor['params']['MLP_0']['Dense_1']['bias']"] = np.full(12, 0.4, np.float32)
    np.savez(other, **arrays)
    default = evaluate.main(evaluate.Args(policy=(other, files["a"]), labels=("other", "zero"),
                                          protocol="sudden", seeds=3, episode_s=4.6,
                                          out_dir=str(tmp_path / "default")))
    assert "push_force_N" in default and default["push_force_N"] == [150.0]
    for name, values in default["runs"][1]["per_seed"].items():
        np.testing.assert_array_equal(values, result["runs"][1]["per_seed"][name], err_msg=name)
    assert not np.array_equal(default["runs"][0]["per_seed"]["mean_vx"],
                              default["runs"][1]["per_seed"]["mean_vx"])


@pytest.mark.parametrize("flags, message", [
    (dict(protocol="continuous", push_force=(50.0,)), "--push-force: only used with --protocol "
                                                      "sudden, not continuous"),
    (dict(protocol="sudden", push_force=()), "--push-force: give at least one"),
    (dict(protocol="sudden", push_force=(50.0, 0.0)), "--push-force: must be positive, finite"),
    (dict(protocol="sudden", push_force=(float("nan"),)), "--push-force: must be positive"),
    (dict(protocol="sudden", push_force=(50.0, 50.0)), "--push-force: magnitudes must differ"),
])
def test_push_force_refusals(files, tmp_path, flags, message):
    with pytest.raises(evaluate.UserError, match=message):
        evaluate.validate(evaluate.Args(policy=(files["a"],), out_dir=str(tmp_path / "o"),
                                        **flags))


def test_push_force_refusal_is_one_line_exit_2(tmp_path):
    proc = subprocess.run(
        [sys.executable, "evaluate.py", "--policy", "x.npz", "--protocol", "sudden",
         "--push-force", "100", "-5", "--out-dir", str(tmp_path / "out")],
        cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        "error: --push-force: must be positive, finite magnitudes (N), got -5"]


def test_cli_with_video(files, tmp_path):
    """The CLI (exit 0, progress printed) with --video: an MP4 where an OpenGL backend and an
    encoder exist, a clear message where not. Same program as above (persistent cache)."""
    out = str(tmp_path / "cli")
    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=os.path.join(REPO, ".jax_cache"),
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="1", TF_CPP_MIN_LOG_LEVEL="3")
    proc = subprocess.run(
        [sys.executable, "evaluate.py", "--policy", files["a"], "--protocol", "none",
         "--seeds", "3", "--episode-s", "4.6", "--out-dir", out, "--video"],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "a: 3 episodes" in proc.stdout
    saved = check_outputs(out, ["metrics.json", "tracking_a.png"])
    assert saved["protocol"] == "none" and saved["force_events_s"] == []
    video = os.path.join(out, "video_a.mp4")
    if os.path.isfile(video):
        assert os.path.getsize(video) > 10000
        assert open(video, "rb").read(12)[4:8] == b"ftyp"  # an MP4 container
    else:
        assert "video: not written:" in proc.stderr
        assert "Traceback" not in proc.stderr


def test_attack_end_to_end(files, tmp_path):
    out = str(tmp_path / "attack")
    result = evaluate.main(evaluate.Args(
        policy=(files["a"],), protocol="attack", attacker=(files["attacker"],), seeds=2,
        episode_s=0.4, terrain="stairs_up", difficulty=0.3, out_dir=out))
    check_outputs(out, ["metrics.json", "tracking_a.png"])
    force = result["runs"][0]["records"]["force"]  # (20, 2, 3): the constant attacker
    np.testing.assert_allclose(force, np.broadcast_to([50.0, 0.0, 0.0], force.shape), atol=1e-3)
    assert result["runs"][0]["aggregate"]["mean_force_N"]["mean"] == pytest.approx(50.0, rel=1e-4)


def test_biped_end_to_end_counts_falls_and_draws_bars(files, tmp_path):
    out = str(tmp_path / "biped")
    result = evaluate.main(evaluate.Args(
        policy=(files["biped"], files["biped"]), labels=("ours", "baseline"),
        protocol="biped-impulse", seeds=2, episode_s=5.4, out_dir=out))
    saved = check_outputs(out, ["metrics.json", "comparison.png", "tracking_ours_x.png",
                                "tracking_ours_y.png"])
    assert [(r["label"], r["axis"]) for r in saved["runs"]] == [
        ("ours", "x"), ("ours", "y"), ("baseline", "x"), ("baseline", "y")]
    assert saved["command_vx"] == 0.0 and saved["force_events_s"] == [[5.0, 5.2]]
    for run in result["runs"]:
        records = run["records"]
        force = records["force"]  # (270, 2, 3)
        assert np.all(force[:250] == 0.0) and np.all(force[260:] == 0.0)
        magnitude = np.linalg.norm(force[250:260], axis=-1)
        assert np.all((magnitude > 100.0 - 1e-3) & (magnitude < 150.0 + 1e-3))
        assert np.all(force[..., 2] == 0.0)
        np.testing.assert_array_equal(run["per_seed"]["falls"],
                                      records["fell"].sum(axis=0))


# ---------------------------------------------------------------------------------------------
# errors
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("case, message", [
    ("missing", "no policy file at"),
    ("corrupt", "not a policy file"),
    ("robots", "different robots"),
    ("protocol", "does not apply to the a1_biped"),
    ("sizes", "maps 100 observations"),
    ("no-attacker", "needs one attacker file"),
    ("attacker-robot", "attacks a a1_biped policy"),
    ("terrain", "curriculum is the training map"),
])
def test_clear_errors(files, tmp_path, case, message):
    corrupt = tmp_path / "corrupt.npz"
    corrupt.write_bytes(b"not an npz")
    kwargs = {
        "missing": dict(policy=(str(tmp_path / "nope.npz"),)),
        "corrupt": dict(policy=(str(corrupt),)),
        "robots": dict(policy=(files["a"], files["biped"])),
        "protocol": dict(policy=(files["biped"],), protocol="sudden"),
        "sizes": dict(policy=(files["small"],)),
        "no-attacker": dict(policy=(files["a"],), protocol="attack"),
        "attacker-robot": dict(policy=(files["a"],), protocol="attack", attacker=(
            write_attacker(tmp_path / "biped_attacker.npz", [0, 0, 0], robot="a1_biped"),)),
        "terrain": dict(policy=(files["a"],), terrain="curriculum"),
    }[case]
    with pytest.raises(evaluate.UserError, match=message):
        evaluate.main(evaluate.Args(out_dir=str(tmp_path / "out"), **kwargs))


def test_cli_error_is_one_line_exit_2(tmp_path):
    proc = subprocess.run(
        [sys.executable, "evaluate.py", "--policy", str(tmp_path / "missing.npz"),
         "--out-dir", str(tmp_path / "out")],
        cwd=REPO, capture_output=True, text=True, timeout=300,
        env=dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3"))
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert lines == [f"error: --policy: no policy file at {tmp_path / 'missing.npz'}"]


# ---------------------------------------------------------------------------------------------
# reproduce.py
# ---------------------------------------------------------------------------------------------


def test_reproduce_dry_run_lists_every_step():
    proc = subprocess.run([sys.executable, "reproduce.py", "--budget", "tiny", "--dry-run"],
                          cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    commands = [line for line in proc.stdout.splitlines() if line.startswith("python ")]
    scripts = [c.split()[1] for c in commands]
    assert scripts.count("hinf_ppo_aliengo.py") == 4 and scripts.count("hinf_ppo_a1_biped.py") == 2
    evaluations = [c for c in commands if c.split()[1] == "evaluate.py"]
    protocols = {(c.split("--protocol ")[1].split()[0], c.split("--terrain ")[1].split()[0])
                 for c in evaluations if "--terrain" in c}
    have_attack = os.path.isfile(os.path.join(REPO, "attack_disturber.py"))
    expected = {"none", "continuous", "sudden"} | ({"attack"} if have_attack else set())
    assert protocols == {(p, t) for p in expected
                         for t in ("flat", "rough_slope_up", "stairs_up", "discrete")}
    assert any("--protocol biped-impulse --axis both" in c for c in evaluations)
    # one attacker per policy at 100 N, and for the tiny budget's H-infinity gain at 25 N too
    assert scripts.count("attack_disturber.py") == (8 if have_attack else 0)
    gain = [c for c in evaluations if "__attacker_25N/attacker.npz" in c]
    assert len(gain) == (1 if have_attack else 0)
    assert all(c.count("__attacker_25N/attacker.npz") == 4 for c in gain)
    # the cpu budget trains the Aliengo variants with its recipe's noise bound, the biped without
    cpu = subprocess.run([sys.executable, "reproduce.py", "--budget", "cpu", "--dry-run"],
                         cwd=REPO, capture_output=True, text=True, timeout=120)
    training = [c for c in cpu.stdout.splitlines() if c.startswith("python hinf_ppo")]
    assert cpu.returncode == 0 and len(training) == 6, cpu.stdout + cpu.stderr
    assert all(("--final-action-std 0.2" in c) == ("aliengo" in c.split()[1]) for c in training)
    bad = subprocess.run([sys.executable, "reproduce.py", "--budget", "huge"], cwd=REPO,
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and bad.stderr.startswith("error: --budget")


def test_reproduce_gain_table_and_figure_from_evaluations(tmp_path):
    """The empirical H-infinity gain: C / ||d|| per attacker bound (||d|| in units of the
    training's 100 N) next to the policy's last eta, and its figure."""
    import reproduce

    run = tmp_path / "run"
    run.mkdir()
    (run / "metrics.jsonl").write_text(json.dumps({"hinf/eta": 0.5}) + "\n"
                                       + json.dumps({"hinf/eta": 0.8}) + "\n")
    gain_eval = {}
    for max_force, (force, cost) in {25: (20.0, 0.3), 100: (60.0, 0.9)}.items():
        path = tmp_path / f"attack_{max_force}.json"
        path.write_text(json.dumps({"runs": [{"label": "ours", "aggregate": {
            "mean_force_N": {"mean": force, "ci95": 1.0},
            "mean_cost": {"mean": cost, "ci95": 0.05}}}]}))
        gain_eval[max_force] = str(path)
    where = {"eval": {}, "gain": {25: {}, 100: {}}, "gain_eval": gain_eval,
             "aliengo": {"ours": str(run / "policy.npz")}, "gain_terrain": "flat"}
    points = reproduce.gain_points(where)
    assert [p["max_force"] for p in points["ours"]] == [25, 100]
    assert [p["eta"] for p in points["ours"]] == [0.8, 0.8]
    args = reproduce.Args(budget="tiny", terrains=("flat",))
    table = reproduce.summary_table(args, where)  # before the evaluation without force
    assert "| ours | 25 | 20.0 ± 1.0 | 0.300 ± 0.050 | 1.500 | - | 0.800 |" in table
    figures = reproduce.build_figures(args, where, str(tmp_path))
    assert figures == [str(tmp_path / "fig_gain.png")] and os.path.getsize(figures[0]) > 1000
    # with it (cost 0.12 unpushed): (0.3 - 0.12) / 0.2 = 0.9, (0.9 - 0.12) / 0.6 = 1.3
    unpushed = tmp_path / "none.json"
    aggregate = {name: {"mean": 0.5, "ci95": 0.1} for name in (
        "mean_vx", "tracking_error", "fell", "time_to_first_fall_s")}
    unpushed.write_text(json.dumps({"runs": [{"label": "ours", "aggregate": {
        **aggregate, "mean_cost": {"mean": 0.12, "ci95": 0.01}}}]}))
    where["eval"][("none", "flat")] = str(unpushed)
    table = reproduce.summary_table(args, where)
    assert "| ours | 25 | 20.0 ± 1.0 | 0.300 ± 0.050 | 1.500 | 0.900 | 0.800 |" in table
    assert "| ours | 100 | 60.0 ± 1.0 | 0.900 ± 0.050 | 1.500 | 1.300 | 0.800 |" in table


def test_reproduce_resumes_a_stopped_training_step(tmp_path, monkeypatch):
    """A training step whose run left a checkpoint (stopped before its last iteration) is
    resumed from it; other steps are not."""
    import reproduce

    monkeypatch.setattr(reproduce, "REPO", str(tmp_path))
    steps, _ = reproduce.plan(reproduce.Args(budget="tiny", terrains=("flat",)))
    train = next(s for s in steps if s.name == "train aliengo ours")
    assert reproduce.resumable(train) is None
    checkpoint = tmp_path / os.path.dirname(train.output) / "checkpoint.npz"
    checkpoint.parent.mkdir(parents=True)
    checkpoint.write_bytes(b"")
    assert reproduce.resumable(train) == os.path.join(os.path.dirname(train.output),
                                                      "checkpoint.npz")
    evaluation = next(s for s in steps if s.name.startswith("evaluate"))
    assert reproduce.resumable(evaluation) is None


def test_reproduce_counts_a_policy_at_or_past_its_iterations_as_trained(tmp_path, monkeypatch):
    import reproduce

    monkeypatch.setattr(reproduce, "REPO", str(tmp_path))
    steps, _ = reproduce.plan(reproduce.Args(budget="tiny", terrains=("flat",)))
    train = next(s for s in steps if s.name == "train aliengo ours")
    policy = tmp_path / train.output
    policy.parent.mkdir(parents=True)
    assert not reproduce.done(train)
    for iteration, trained in ((train.iterations - 1, False), (train.iterations, True),
                               (train.iterations + 1, True)):
        np.savez(policy, __meta__=np.array(json.dumps({"iteration": iteration})))
        assert reproduce.done(train) == trained, iteration


def test_reproduce_counts_an_attacker_written_before_its_last_iteration_as_unfinished(
        tmp_path, monkeypatch):
    """attack_disturber.py writes attacker.npz at every checkpoint: a stopped attack's file
    must not pass for a finished one."""
    import reproduce

    monkeypatch.setattr(reproduce, "REPO", str(tmp_path))
    (tmp_path / "attack_disturber.py").write_text("")  # plan() adds attacks where it exists
    steps, _ = reproduce.plan(reproduce.Args(budget="small", terrains=("flat",)))
    attack = next(s for s in steps if s.name == "attack aliengo ours")
    assert attack.iterations == reproduce.BUDGETS["small"]["attack"][2]
    attacker = tmp_path / attack.output
    attacker.parent.mkdir(parents=True)
    np.savez(attacker, __meta__=np.array(json.dumps({"iteration": attack.iterations - 1})))
    assert not reproduce.done(attack)
    (attacker.parent / "checkpoint.npz").write_bytes(b"")
    assert reproduce.resumable(attack) is not None
    np.savez(attacker, __meta__=np.array(json.dumps({"iteration": attack.iterations})))
    assert reproduce.done(attack)
