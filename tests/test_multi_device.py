"""Data-parallel training: the environments split over two (CPU) devices must train exactly as
on one device, within floating-point tolerance.

XLA fixes the number of host devices when JAX starts, so the two-device check runs in a
subprocess started with XLA_FLAGS=--xla_force_host_platform_device_count=2 (the device count
XLA gives a CPU for testing multi-device code).

The training iterations run on the physics-free WalkEnv (tests/test_hinf_ppo.py,
walk_training): the layout (state_sharding) splits every env-state leaf on its first axis
whatever the env, and the numerics compared here are the update's. On the Aliengo the same
check cost about 330 s of compiles; the Aliengo's own initial state is laid out over the two
devices as well.
"""

import json
import os
import subprocess
import sys

import pytest

import hinf_ppo_aliengo as hp
import run_utils
from tests import with_test_xla_flags

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# Runs in the subprocess. One device, two iterations; two devices, two iterations with a
# checkpoint after the first; the two-device checkpoint resumed on one device for the second.
CHECK = r"""
import json, sys
import jax, numpy as np
jax.config.update("jax_compilation_cache_dir", sys.argv[1])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
import hinf_ppo_aliengo as hp
import run_utils

from tests.test_hinf_ppo import walk_training

def make_args(num_devices, **flags):
    return hp.validate(hp.Args(num_envs=8, rollout_length=4, num_minibatches=2, update_epochs=2,
                               actor_hidden=(32, 32), critic_hidden=(32, 32), terrain="flat",
                               num_devices=num_devices, run_name="multi_device", **flags))

def build(num_devices):
    args = make_args(num_devices, velocity_estimator=False)  # WalkEnv has no velocity
    batched_env, networks, optimisers, ts, sharding = walk_training(args)
    step = hp.make_train_step(args, batched_env, networks, optimisers, sharding)
    return args, ts, sharding, step

def floats(metrics):
    return {k: float(v) for k, v in jax.device_get(metrics).items()}

out = {"devices": len(jax.devices())}
_, ts, sharding1, step1 = build(1)
out["one"] = []
for _ in range(2):
    ts, metrics = step1(ts)
    out["one"].append(floats(metrics))
one_params = jax.device_get(ts.params)

def rows_per_device(ts):  # of every env-state leaf
    return sorted({tuple(sorted(s.data.shape[0] for s in leaf.addressable_shards))
                   for leaf in jax.tree.leaves(ts.env_state)})

args, ts2, _, step2 = build(2)
out["env_rows_per_device"] = rows_per_device(ts2)
aliengo_args = make_args(2)  # the Aliengo's initial state (MJX data), estimator on
_, aliengo_env, aliengo_networks, aliengo_optimisers = hp.make_training(aliengo_args)
aliengo_ts, _ = hp.init_train_state(aliengo_args, aliengo_env, aliengo_networks,
                                    aliengo_optimisers, run_utils.make_mesh(2, 8))
out["aliengo_env_rows_per_device"] = rows_per_device(aliengo_ts)
out["two"] = []
for i in range(2):
    ts2, metrics = step2(ts2)
    out["two"].append(floats(metrics))
    if i == 0:
        run_utils.save_checkpoint("two_devices.npz", ts2, args)
out["replicas_identical"] = all(
    all(np.array_equal(np.asarray(leaf.addressable_shards[0].data), np.asarray(s.data))
        for s in leaf.addressable_shards)
    for leaf in jax.tree.leaves((ts2.params, ts2.opt_state, ts2.obs_stats, ts2.eta,
                                    ts2.lagrange_lambda)))
out["max_param_difference"] = max(
    float(np.max(np.abs(a - b)))
    for a, b in zip(jax.tree.leaves(one_params), jax.tree.leaves(jax.device_get(ts2.params))))

resumed = run_utils.to_devices(run_utils.load_checkpoint("two_devices.npz", ts), sharding1)
resumed, metrics = step1(resumed)
out["resumed_on_one"] = floats(metrics)

try:
    run_utils.make_mesh(2, 7)
except run_utils.UserError as error:
    out["odd_envs_error"] = str(error)
print("RESULT " + json.dumps(out))
"""

COMPARED = ("losses/value_loss", "losses/cost_value_loss", "losses/ppo_objective",
            "hinf/l_hinf_surrogate", "losses/kl", "losses/entropy", "losses/disturber_objective",
            "hinf/l_hinf", "hinf/eta", "hinf/lambda", "charts/reward", "charts/cost",
            "hinf/force_N", "charts/learning_rate")


@pytest.fixture(scope="module")
def two_device_run(tmp_path_factory):
    workdir = tmp_path_factory.mktemp("multi_device")
    env = {**os.environ,
           "XLA_FLAGS": with_test_xla_flags("--xla_force_host_platform_device_count=2"),
           "PYTHONPATH": REPO, "TF_CPP_MIN_LOG_LEVEL": "3"}
    done = subprocess.run([sys.executable, "-c", CHECK, os.path.join(REPO, ".jax_cache")],
                          cwd=workdir, env=env, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    line = [x for x in done.stdout.splitlines() if x.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT "):])


def assert_same_metrics(a: dict, b: dict):
    for name in COMPARED:
        assert a[name] == pytest.approx(b[name], rel=1e-4, abs=1e-5), name


def test_two_devices_train_as_one(two_device_run):
    run = two_device_run
    assert run["devices"] == 2
    # 8 envs split, not replicated, in every leaf of the env state
    assert run["env_rows_per_device"] == [[4, 4]]
    assert run["aliengo_env_rows_per_device"] == [[4, 4]]
    for one, two in zip(run["one"], run["two"]):
        assert_same_metrics(one, two)
    # the second iteration moved the parameters: the match is not of two untouched states
    assert run["one"][0]["losses/value_loss"] != run["one"][1]["losses/value_loss"]
    # Parameters agree to round-off as Adam amplifies it: where a gradient is near 0, m / sqrt(v)
    # turns a float32 difference of the two reductions into a step difference of up to lr. After
    # 8 steps at lr 1e-3 (the actor's first rate), 5% of one step. On the Aliengo with the
    # estimator at its fixed 1e-3 the difference was 1.7e-5 (2026-12-17).
    assert run["max_param_difference"] < 5e-5


def test_parameters_identical_on_every_device(two_device_run):
    assert two_device_run["replicas_identical"]


def test_two_device_checkpoint_resumes_on_one_device(two_device_run):
    assert_same_metrics(two_device_run["resumed_on_one"], two_device_run["one"][1])


def test_envs_must_split_evenly(two_device_run):
    assert "--num-envs" in two_device_run["odd_envs_error"]


def test_device_and_process_flags_are_checked():
    with pytest.raises(hp.UserError, match="--num-devices: 64 requested"):
        run_utils.make_mesh(64, 4096)
    with pytest.raises(hp.UserError, match="--num-devices"):
        hp.validate(hp.Args(num_devices=-1, run_name="x"))
    with pytest.raises(hp.UserError, match="--num-processes"):
        run_utils.connect_processes("localhost:12345", None, None)
    with pytest.raises(hp.UserError, match="does not divide --rollout-length"):
        hp.validate(hp.Args(rollout_length=10, num_minibatches=4, run_name="x"))


@pytest.mark.slow
def test_two_processes_train_as_one_device(tmp_path):
    """Multi-host through jax.distributed, as two processes of one CPU device each on this
    machine (gloo collectives), on the Aliengo: the same losses as one process (a few
    minutes)."""
    env = {**os.environ, "PYTHONPATH": REPO, "TF_CPP_MIN_LOG_LEVEL": "3",
           "JAX_COMPILATION_CACHE_DIR": os.path.join(REPO, ".jax_cache")}
    env["XLA_FLAGS"] = with_test_xla_flags()  # one device per process
    script = os.path.join(REPO, "hinf_ppo_aliengo.py")
    flags = ["--num-envs", "8", "--rollout-length", "4", "--num-minibatches", "2",
             "--update-epochs", "2", "--actor-hidden", "32", "32", "--critic-hidden", "32", "32",
             "--terrain", "flat", "--iterations", "2"]
    one = subprocess.run([sys.executable, script, *flags, "--run-name", "one_process"],
                         cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert one.returncode == 0, one.stderr[-3000:]
    processes = [subprocess.Popen([sys.executable, script, *flags, "--run-name", "two_processes",
                                   "--coordinator-address", "localhost:12391",
                                   "--num-processes", "2", "--process-id", str(i)],
                                  cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT, text=True)
                 for i in range(2)]
    outputs = [p.communicate(timeout=600)[0] for p in processes]
    assert all(p.returncode == 0 for p in processes), outputs
    assert "devices=2 processes=2" in outputs[0] and "it " not in outputs[1]  # one writer
    logs = {}
    for name in ("one_process", "two_processes"):
        with open(tmp_path / "runs" / name / "metrics.jsonl") as f:
            logs[name] = [json.loads(line) for line in f]
    assert len(logs["one_process"]) == len(logs["two_processes"]) == 2
    for one, two in zip(logs["one_process"], logs["two_processes"]):
        assert_same_metrics(one, two)
