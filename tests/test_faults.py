"""Faults, for real: kill -9 in the middle of a checkpoint write, of a policy write and at a
random moment of a `--save-every 1` run, each followed by `--resume`, must end where an
uninterrupted run ends (the same checkpoint, bit for bit, the same policy, every iteration
logged once); a second process on a running run's folder, a reused run name, a full disk while
saving and at the start, and npz files that declare more than they hold are each refused with
one line and lose nothing.

The training runs are processes of hinf_ppo_aliengo.py at a tiny size, sharing one compile
through JAX's persistent cache (.jax_cache/). A kill in the middle of a write comes from a
wrapper (WRAPPER) that writes half of the chosen file, says so on stdout and waits: the test
then kills the process with SIGKILL, and nothing of Python runs after it. The full disk is an
injected ENOSPC (a tmpfs needs root), in this process, on the scripts' own folder, log and
loop code (run_utils) with a stand-in step.
"""

import dataclasses
import json
import os
import random
import signal
import subprocess
import sys
import time
import zipfile
from typing import Optional

import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

import run_utils

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ITERATIONS = 6
TINY = ["--num-envs", "8", "--rollout-length", "4", "--num-minibatches", "2",
        "--update-epochs", "2", "--actor-hidden", "16", "--critic-hidden", "16",
        "--terrain", "flat", "--num-devices", "1", "--variant", "ours", "--save-every", "1",
        "--iterations", str(ITERATIONS)]
TIMING = ("charts/steps_per_s", "charts/iteration_s")

# python -c WRAPPER SCRIPT ARGS...: the script, with the FAULT_NTH-th atomic write of the file
# named FAULT_FILE stopped half-way (until FAULT_RELEASE exists, or a kill)
WRAPPER = r"""
import io, os, runpy, sys, time
import run_utils
target, nth = os.environ.get("FAULT_FILE"), int(os.environ.get("FAULT_NTH", "0"))
release = os.environ.get("FAULT_RELEASE", "")
real, counts = run_utils.write_atomically, {}

def write_atomically(path, write):
    name = os.path.basename(path)
    counts[name] = counts.get(name, 0) + 1
    if name != target or counts[name] != nth:
        return real(path, write)

    def half_then_wait(f):
        buffer = io.BytesIO()
        write(buffer)
        data = buffer.getvalue()
        f.write(data[:len(data) // 2])
        f.flush()
        print("FAULT: half of", path, flush=True)
        while not os.path.exists(release):
            time.sleep(0.05)
        f.write(data[len(data) // 2:])
    return real(path, half_then_wait)

run_utils.write_atomically = write_atomically
sys.argv = sys.argv[1:]
runpy.run_path(sys.argv[0], run_name="__main__")
"""


def start(workdir, argv, **fault):
    env = dict(os.environ, PYTHONPATH=REPO, JAX_PLATFORMS="cpu", TF_CPP_MIN_LOG_LEVEL="3",
               JAX_COMPILATION_CACHE_DIR=os.path.join(REPO, ".jax_cache"),
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="1",
               **{f"FAULT_{k.upper()}": str(v) for k, v in fault.items()})
    return subprocess.Popen([sys.executable, "-c", WRAPPER,
                             os.path.join(REPO, "hinf_ppo_aliengo.py"), *argv],
                            cwd=workdir, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def run_until(proc, marker=None, delay=None) -> str:
    """The process's output until a line holding marker (then SIGKILL, after delay seconds if
    given), or to its end."""
    lines = []
    for line in proc.stdout:
        lines.append(line)
        if marker is not None and marker in line:
            if delay:
                time.sleep(delay)
            proc.send_signal(signal.SIGKILL)
            break
    proc.wait(timeout=600)
    return "".join(lines) + proc.stdout.read()


def npz(path) -> dict:
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


def log(path) -> list:
    with open(path) as f:
        return [json.loads(line) for line in f]  # a torn line fails here


def without_timing(records):
    return [{k: v for k, v in r.items() if k not in TIMING} for r in records]


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    return tmp_path_factory.mktemp("faults")


@pytest.fixture(scope="module")
def straight(workdir):
    """The uninterrupted run, started at once, beside the first killed one."""
    proc = start(workdir, TINY + ["--run-name", "straight"])
    yield proc
    if proc.poll() is None:
        proc.kill()


def test_kill_9_during_saves_then_resume_ends_as_an_uninterrupted_run(workdir, straight):
    folder = workdir / "runs" / "killed"
    checkpoint = str(folder / "checkpoint.npz")
    resume = ["--resume", checkpoint]

    # 1: killed half-way through the checkpoint of iteration 2: iteration 1's is kept
    out = run_until(start(workdir, TINY + ["--run-name", "killed"], file="checkpoint.npz",
                          nth=2), "FAULT:")
    assert "FAULT: half of" in out, out
    assert int(npz(checkpoint)[".iteration"]) == 1
    assert [name for name in os.listdir(folder) if ".tmp-" in name], "no torn file to clean"

    # 2: resumed, killed half-way through the policy of iteration 3 (its checkpoint is
    # written): policy.npz is one save behind, as docs/reliability.md says
    out = run_until(start(workdir, resume, file="policy.npz", nth=3), "FAULT:")
    assert "which no longer runs; taken over" in out and "removed" in out, out
    assert int(npz(checkpoint)[".iteration"]) == 3
    assert json.loads(str(npz(folder / "policy.npz")["__meta__"]))["iteration"] == 2

    # 3: resumed, killed at a random moment of iterations 5 and 6 and their saves
    delay = random.Random().uniform(0.0, 0.3)
    run_until(start(workdir, resume), "first iteration", delay=delay)
    npz(checkpoint)  # whole, wherever the kill fell
    log(folder / "metrics.jsonl")

    # 4: resumed to the end, held in its first write (the policy the resume rewrites) while a
    # second process asks for the same folder, as a new run and as a resume
    release = workdir / "release"
    fourth = start(workdir, resume, file="policy.npz", nth=1, release=release)
    for line in fourth.stdout:
        if "FAULT:" in line:
            break
    assert int(npz(checkpoint)[".iteration"]) >= 3  # (the policy it rewrites matches it)
    for argv, option, where in ((TINY + ["--run-name", "killed"], "--run-name", "runs/killed"),
                                (resume, "--resume", str(folder))):
        second = subprocess.run([sys.executable, os.path.join(REPO, "hinf_ppo_aliengo.py"),
                                 *argv], cwd=workdir, capture_output=True, text=True,
                                timeout=300, env=dict(os.environ, JAX_PLATFORMS="cpu"))
        assert second.returncode == 2, second.stderr
        assert second.stderr.strip().splitlines() == [
            f"error: {option}: {where} is in use by process {fourth.pid} (it holds "
            f"{where}/.lock); wait for it to end or choose another --run-name"], second.stderr
    release.touch()
    out = run_until(fourth)
    assert fourth.returncode == 0, out

    out = run_until(straight)
    assert straight.returncode == 0, out
    done, reference = npz(checkpoint), npz(workdir / "runs" / "straight" / "checkpoint.npz")
    assert sorted(done) == sorted(reference)
    for name in done:
        if name != "__args__":  # (it holds --resume)
            assert np.array_equal(done[name], reference[name]), name
    policy, policy_reference = (npz(folder / "policy.npz"),
                                npz(workdir / "runs" / "straight" / "policy.npz"))
    assert all(np.array_equal(policy[k], policy_reference[k]) for k in policy_reference)
    records = log(folder / "metrics.jsonl")
    assert [r["iteration"] for r in records] == list(range(1, ITERATIONS + 1))
    assert without_timing(records) == without_timing(
        log(workdir / "runs" / "straight" / "metrics.jsonl"))
    assert sorted(os.listdir(folder)) == [".lock", "args.json", "checkpoint.npz",
                                          "metrics.jsonl", "policy.npz"]
    assert (folder / ".lock").read_text() == ""  # a clean end leaves no owner


def test_a_reused_run_name_is_refused_and_start_over_moves_the_old_run_aside(
        workdir, straight, monkeypatch):
    run_until(straight)
    folder = workdir / "runs" / "straight"
    before = {name: (folder / name).read_bytes() for name in os.listdir(folder)}
    again = subprocess.run([sys.executable, os.path.join(REPO, "hinf_ppo_aliengo.py"), *TINY,
                            "--iterations", "2", "--run-name", "straight"], cwd=workdir,
                           capture_output=True, text=True, timeout=300,
                           env=dict(os.environ, JAX_PLATFORMS="cpu"))
    assert again.returncode == 2
    assert again.stderr.strip().splitlines() == [
        "error: --run-name: runs/straight already holds a run (checkpoint.npz); continue it "
        "with --resume runs/straight/checkpoint.npz, start it again with --start-over (moves "
        "it aside), or choose another --run-name"]
    assert {name: (folder / name).read_bytes() for name in os.listdir(folder)} == before

    monkeypatch.chdir(workdir)
    with run_utils.run_folder(Tiny(run_name="straight"), start_over=True,
                              report=lambda *a, **k: None):
        pass
    aside = [name for name in os.listdir("runs") if name.startswith("straight.old-")]
    assert len(aside) == 1
    assert {name: (workdir / "runs" / aside[0] / name).read_bytes()
            for name in before} == before
    assert sorted(os.listdir(folder)) == [".lock", "args.json"]


# ---------------------------------------------------------------------------------------------
# a full disk: the scripts' folder, log and loop code with a stand-in step, ENOSPC injected
# ---------------------------------------------------------------------------------------------


@struct.dataclass
class State:
    iteration: jnp.ndarray
    weights: jnp.ndarray


@dataclasses.dataclass
class Tiny:
    run_name: str = "disk"
    exp_name: str = "tiny"
    iterations: int = 3
    resume: Optional[str] = None


def tiny_main(args):
    """The training scripts' main without the training: run_folder, open_log, train_loop."""
    with run_utils.run_folder(args, args.resume) as run_dir:
        path = os.path.join(run_dir, "checkpoint.npz")
        state = State(jnp.int32(0), jnp.zeros(4096))
        if args.resume:
            state = run_utils.load_checkpoint(args.resume, state)
        with run_utils.open_log(run_dir, int(state.iteration)) as log_file:
            run_utils.train_loop(
                lambda s: (State(s.iteration + 1, s.weights + 1), {"finite": True}), state,
                iterations=args.iterations, steps_per_iteration=1,
                save=lambda s: run_utils.save_checkpoint(path, s, args),
                log=lambda i, m: log_file.write(json.dumps({"iteration": i, **m}) + "\n"),
                save_every=1, checkpoint_path=path, report=lambda *a, **k: None)


def disk_full_on(monkeypatch, call: int, after_bytes: int = 1000):
    """np.savez fails with ENOSPC on its call-th call, after writing after_bytes."""
    calls, savez = [], np.savez

    def full(f, **arrays):
        calls.append(1)
        if len(calls) != call:
            return savez(f, **arrays)
        f.write(b"x" * after_bytes)
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(run_utils.np, "savez", full)


def test_a_full_disk_while_saving_is_one_line_and_keeps_the_last_checkpoint(
        tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    disk_full_on(monkeypatch, call=2)
    assert run_utils.run_cli(tiny_main, Tiny, []) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["error: cannot write runs/disk/checkpoint.npz: No space left on device "
                   "(errno 28); stopped, the last good checkpoint is runs/disk/checkpoint.npz, "
                   "iteration 1; continue with: "
                   + run_utils.resume_command("runs/disk/checkpoint.npz")], err
    folder = tmp_path / "runs" / "disk"
    assert sorted(os.listdir(folder)) == [".lock", "args.json", "checkpoint.npz",
                                          "metrics.jsonl"]  # the partial file deleted
    assert int(npz(folder / "checkpoint.npz")[".iteration"]) == 1
    monkeypatch.undo()
    # the disk freed, --resume continues from iteration 1 and logs each iteration once
    monkeypatch.chdir(tmp_path)
    assert run_utils.run_cli(tiny_main, Tiny, ["--resume", "runs/disk/checkpoint.npz"]) == 0
    assert [r["iteration"] for r in log(folder / "metrics.jsonl")] == [1, 2, 3]
    assert int(npz(folder / "checkpoint.npz")[".iteration"]) == 3


def test_a_full_disk_at_the_start_leaves_no_args_json(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)

    def full(fd):
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(run_utils.os, "fsync", full)
    assert run_utils.run_cli(tiny_main, Tiny, []) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        "error: --run-name: cannot write to runs/disk: No space left on device"]
    assert sorted(os.listdir(tmp_path / "runs" / "disk")) == [".lock"]  # no args.json


def test_a_log_is_cut_back_to_the_checkpoint_atomically(tmp_path):
    lines = [json.dumps({"iteration": i}) + "\n" for i in (1, 2, 3, 2, 3, 4)] + ['{"itera']
    (tmp_path / "metrics.jsonl").write_text("".join(lines))
    with run_utils.open_log(str(tmp_path), 3) as f:
        f.write(json.dumps({"iteration": 4}) + "\n")
    assert [r["iteration"] for r in log(tmp_path / "metrics.jsonl")] == [1, 2, 3, 4]
    assert os.listdir(tmp_path) == ["metrics.jsonl"]


# ---------------------------------------------------------------------------------------------
# npz files that declare more than they hold
# ---------------------------------------------------------------------------------------------


def with_deflated_zeros(path, name: str, mib: int):
    """Appends an entry of mib MiB of zeros, deflated (a zip bomb: about 1/1000 the size)."""
    with zipfile.ZipFile(path, "a", zipfile.ZIP_DEFLATED) as archive:
        with archive.open(name, "w", force_zip64=True) as entry:
            for _ in range(mib):
                entry.write(bytes(1 << 20))


def test_an_oversized_checkpoint_entry_is_refused_and_an_extra_one_never_read(tmp_path):
    path = str(tmp_path / "checkpoint.npz")
    template = State(jnp.int32(2), jnp.zeros(4096))
    np.savez(path, **{".iteration": np.int32(2), ".weights": np.ones(4096, np.float32)})
    with_deflated_zeros(path, "extra.npy", 64)
    loaded = run_utils.load_checkpoint(path, template)  # the extra entry is never decompressed
    assert int(loaded.iteration) == 2 and float(loaded.weights.sum()) == 4096

    np.savez(path, **{".iteration": np.int32(2)})
    with_deflated_zeros(path, ".weights.npy", 64)
    with pytest.raises(run_utils.UserError, match="entry '.weights' declares 67,108,864 bytes"):
        run_utils.load_checkpoint(path, template)


def test_an_oversized_policy_entry_is_refused_and_an_extra_one_never_read(tmp_path):
    from envs.policy import PolicyFileError, load_policy
    from tests.helpers import random_actor_arrays

    arrays = random_actor_arrays(270, 8)
    arrays["__meta__"] = np.array(json.dumps({"robot": "aliengo"}))
    path = str(tmp_path / "policy.npz")
    np.savez(path, **arrays)
    with_deflated_zeros(path, "extra.npy", 64)
    assert load_policy(path).input_size == 270
    np.savez(path, **{k: v for k, v in arrays.items() if k != "obs_var"})
    with_deflated_zeros(path, "obs_var.npy", 64)
    with pytest.raises(PolicyFileError, match="entry 'obs_var' declares 67,108,864 bytes"):
        load_policy(path)


def test_the_committed_policies_without_a_layout_signature_still_load():
    """Written before the signature: accepted, their sizes checked against their robot's env
    by each reader (evaluate.py's check_sizes)."""
    from envs.policy import load_policy

    for path in ("docs/reproduce_cpu/policies/aliengo_baseline/policy.npz",
                 "docs/reproduce_cpu/policies/a1_biped_baseline/policy.npz"):
        policy = load_policy(os.path.join(REPO, path))
        assert "layout" not in policy.meta and policy.input_size == 270, path
