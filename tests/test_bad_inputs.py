"""Every user mistake is one clear line, before any work starts: {count} mistaken inputs to
the training scripts, attack_disturber.py, evaluate.py, sim2sim.py, export_policy.py,
deploy/numpy_policy.py, reproduce.py and the four benchmarks (benchmarks/env_throughput.py,
a1_env_throughput.py, training_throughput.py, brax_ppo.py): numbers, paths, malformed files,
settings that do not combine, unknown flags. Each must exit with code 2 without a traceback and
write nothing; a mistake the program itself catches is exactly one stderr line `error: ...`
holding the expected words (and the file's name, for a file), while tyro's own parse errors (a
flag it does not know, a value of the wrong type) keep tyro's format. The files a case reads
stay unchanged.

Each case calls the program's command-line entry (hinf_ppo_aliengo.cli, hinf_ppo_a1_biped.cli,
attack_disturber.cli, evaluate.cli, sim2sim.main, export_policy.cli, deploy.numpy_policy.cli,
reproduce.cli and each benchmark's cli, each taking argv) in this process, from an empty working
folder of its own, with stdout and stderr captured at the file descriptors; a process would cost
about 2 s of imports a case. Where a case gets past every check, the first step of real work
(the training scripts' and the attack's env, evaluate's env, sim2sim's simulation, the
benchmarks' env or measurement, and training_throughput.py's measurement processes) raises
instead of compiling or simulating. {scripts} of the cases also
run the actual scripts as processes, for what only a process shows: the `__main__` paths (the
checks before the heavy imports), the exit code and stderr of the interpreter itself.
Malformed files are built once in a temporary folder from a valid one.
"""

import importlib
import json
import os
import re
import shutil
import subprocess
import sys
import warnings
import zipfile
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from tests.helpers import random_actor_arrays

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OBS_SIZE, HIDDEN, PRIVILEGED_SIZE = 270, 8, 260
ACTOR = "actor['params']"
DISTURBER = "disturber['params']"


# ---------------------------------------------------------------------------------------------
# valid files, and the malformed ones made from them
# ---------------------------------------------------------------------------------------------


def policy_arrays() -> dict:
    """A small aliengo policy in the training scripts' policy.npz format (random weights), with
    the __meta__ entries export_policy.py needs."""
    arrays = random_actor_arrays(OBS_SIZE, HIDDEN)
    arrays["__meta__"] = np.array(json.dumps(policy_meta()))
    return arrays


def policy_meta(**changes) -> dict:
    meta = {"script": "test", "robot": "aliengo", "iteration": 0, "actor_hidden": [HIDDEN],
            "obs_size": OBS_SIZE, "action_size": 12, "history_length": 6,
            "action_scale": 0.5, "control_dt": 0.02}
    meta.update(changes)
    return {k: v for k, v in meta.items() if v is not None}


def attacker_arrays() -> dict:
    """An aliengo attacker in attack_disturber.py's attacker.npz format (zero weights)."""
    arrays = {
        f"{DISTURBER}['MLP_0']['Dense_0']['kernel']": np.zeros((PRIVILEGED_SIZE, 4), np.float32),
        f"{DISTURBER}['MLP_0']['Dense_0']['bias']": np.zeros(4, np.float32),
        f"{DISTURBER}['MLP_0']['Dense_1']['kernel']": np.zeros((4, 3), np.float32),
        f"{DISTURBER}['MLP_0']['Dense_1']['bias']": np.zeros(3, np.float32),
        f"{DISTURBER}['log_std']": np.zeros(3, np.float32),
        "privileged_mean": np.zeros(PRIVILEGED_SIZE, np.float32),
        "privileged_var": np.ones(PRIVILEGED_SIZE, np.float32),
    }
    arrays["__meta__"] = np.array(json.dumps({"robot": "aliengo", "max_force": 100.0}))
    return arrays


def changed(arrays: dict, **changes) -> dict:
    """arrays with entries replaced (or removed, for None); keys given as short names."""
    names = {"kernel0": f"{ACTOR}['MLP_0']['Dense_0']['kernel']",
             "bias0": f"{ACTOR}['MLP_0']['Dense_0']['bias']",
             "kernel1": f"{ACTOR}['MLP_0']['Dense_1']['kernel']",
             "bias1": f"{ACTOR}['MLP_0']['Dense_1']['bias']",
             "log_std": f"{ACTOR}['log_std']", "meta": "__meta__"}
    out = dict(arrays)
    for short, value in changes.items():
        key = names.get(short, short)
        if value is None:
            out.pop(key)
        else:
            out[key] = value
    return out


def with_nan(array, value=np.nan):
    array = array.copy()
    array.flat[3] = value
    return array


def bad_policies(good: dict) -> dict:
    """name -> (arrays to np.savez, or bytes to write as the file; the words the error must
    hold). Each one mistake in an otherwise valid policy file."""
    k0, m = good[f"{ACTOR}['MLP_0']['Dense_0']['kernel']"], good["obs_mean"]
    return {
        "text": (b"not an npz at all\n", "not a .npz archive"),
        "empty": (b"", "not a .npz archive"),
        "npy": ("npy", "not a .npz archive"),
        "truncated": ("truncated", "not a .npz archive"),
        "corrupt": ("corrupt", "not a readable .npz"),
        "no_meta": (changed(good, meta=None), "no __meta__ entry"),
        "meta_not_json": (changed(good, meta=np.array("{robot: aliengo")), "__meta__ is not JSON"),
        "meta_list": (changed(good, meta=np.array(json.dumps(["aliengo"]))),
                      "__meta__ is not a JSON object"),
        "meta_number": (changed(good, meta=np.arange(3.0)), "__meta__ is not a JSON string"),
        "unknown_robot": (changed(good, meta=np.array(json.dumps(policy_meta(robot="cheetah")))),
                          "unknown robot 'cheetah'"),
        "no_obs_var": (changed(good, obs_var=None), "'obs_var' is missing"),
        "no_log_std": (changed(good, log_std=None), "['log_std']\" is missing"),
        "no_bias1": (changed(good, bias1=None), "Dense_1 bias is missing"),
        "no_layers": ({k: v for k, v in good.items() if "Dense" not in k}, "no policy network"),
        "text_kernel": (changed(good, kernel0=np.full(k0.shape, "x")), "is not numeric"),
        "pickled": (changed(good, obs_mean=np.array([object()] * OBS_SIZE, dtype=object)),
                    "is a pickled object"),
        "nan_kernel": (changed(good, kernel0=with_nan(k0)), "NaN or infinite"),
        "inf_mean": (changed(good, obs_mean=with_nan(m, np.inf)), "NaN or infinite"),
        "nan_log_std": (changed(good, log_std=np.full(12, np.nan, np.float32)), "NaN or infinite"),
        "kernel_3d": (changed(good, kernel0=k0[None]), "expected 2 dimensions"),
        "short_mean": (changed(good, obs_mean=m[:-1]), "obs_mean has shape (269,)"),
        "bias_shape": (changed(good, bias0=np.zeros(HIDDEN + 1, np.float32)), "bias has shape"),
        "no_chain": (changed(good, kernel1=np.zeros((HIDDEN + 2, 12), np.float32)),
                     "do not chain"),
        "negative_var": (changed(good, obs_var=-np.ones(OBS_SIZE, np.float32)),
                         "negative variances"),
        # a biped policy labelled aliengo: both map 270 observations to 12 actions
        "biped_layout": (changed(good, meta=np.array(json.dumps(policy_meta(
            layout=biped_layout())))), "but its observation layout is the a1_biped's"),
        "zip_bomb": ("bomb", "declares 134,217,728 bytes"),  # obs_mean: 128 MiB of zeros
    }


def biped_layout() -> str:
    from envs.policy import observation_layout  # imports JAX: not at collection

    return observation_layout("a1_biped", 6)


def write_file(path: str, content, good: dict) -> str:
    if isinstance(content, bytes):
        with open(path, "wb") as f:
            f.write(content)
    elif content == "npy":
        with open(path, "wb") as f:
            np.save(f, good["obs_mean"])
    elif content == "truncated":
        np.savez(path, **good)
        data = open(path, "rb").read()
        with open(path, "wb") as f:
            f.write(data[: len(data) // 2])
    elif content == "bomb":  # the good file with obs_mean a deflated 128 MiB of zeros
        np.savez(path, **{k: v for k, v in good.items() if k != "obs_mean"})
        with zipfile.ZipFile(path, "a", zipfile.ZIP_DEFLATED) as archive:
            with archive.open("obs_mean.npy", "w", force_zip64=True) as entry:
                for _ in range(128):  # never parsed: refused by its declared size
                    entry.write(bytes(1 << 20))
    elif content == "corrupt":  # a zip whose members' bytes are damaged (CRC errors)
        np.savez(path, **good)
        data = bytearray(open(path, "rb").read())
        data[200:len(data) // 2] = b"\xff" * (len(data) // 2 - 200)
        with open(path, "wb") as f:
            f.write(bytes(data))
    else:
        np.savez(path, **content)  # allow_pickle stays on for writing the "pickled" case
    return path


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """The valid files, the malformed ones, and an empty working folder per case."""
    root = tmp_path_factory.mktemp("bad_inputs")
    import export_policy  # imports JAX: here, not at collection

    good = policy_arrays()
    (root / "good").mkdir()
    np.savez(root / "good" / "policy.npz", **good)
    export_policy.export(str(root / "good" / "policy.npz"), str(root / "good" / "export"))
    np.savez(root / "attacker.npz", **attacker_arrays())
    (root / "a_file.txt").write_text("a file, not a folder\n")
    (root / "bad").mkdir()
    for name, (content, _) in bad_policies(good).items():
        write_file(str(root / "bad" / f"{name}.npz"), content, good)
    # malformed exports: a copy of the good one with one file changed
    with open(root / "good" / "export" / "policy.json") as f:
        manifest = json.load(f)
    with np.load(root / "good" / "export" / "policy.npz") as data:
        exported = {k: data[k] for k in data.files}
    exports = {
        "npz_text": ("policy.npz", b"garbage"),
        "npz_nan": ("policy.npz", dict(exported, layer_0_kernel=with_nan(exported["layer_0_kernel"]))),
        "npz_no_var": ("policy.npz", {k: v for k, v in exported.items() if k != "obs_var"}),
        "npz_pickled": ("policy.npz", dict(exported, obs_var=np.array([None] * 270, object))),
        "npz_no_chain": ("policy.npz", dict(exported, layer_1_kernel=np.zeros((3, 12)))),
        "json_text": ("policy.json", b"{not json"),
        "json_list": ("policy.json", b"[1, 2, 3]"),
        "json_no_action": ("policy.json", {k: v for k, v in manifest.items() if k != "action"}),
        "json_nan_kp": ("policy.json", dict(manifest, pd=dict(manifest["pd"], kp=float("nan")))),
        "json_history": ("policy.json", dict(manifest, observation=dict(
            manifest["observation"], history_length=5))),
        "no_json": ("policy.json", "remove"),
    }
    for name, (which, content) in exports.items():
        folder = root / "bad_export" / name
        shutil.copytree(root / "good" / "export", folder)
        target = folder / which
        if content == "remove":
            target.unlink()
        elif isinstance(content, bytes):
            target.write_bytes(content)
        elif which == "policy.json":
            target.write_text(json.dumps(content))  # NaN written as NaN: json reads it back
        else:
            np.savez(target, **content)
    for name, arrays in {
        "attacker_nan": dict(attacker_arrays(), privileged_mean=with_nan(
            np.zeros(PRIVILEGED_SIZE, np.float32))),
        "attacker_no_meta_force": changed(attacker_arrays(), meta=np.array(json.dumps(
            {"robot": "aliengo"}))),
        "attacker_bad_force": changed(attacker_arrays(), meta=np.array(json.dumps(
            {"robot": "aliengo", "max_force": -5}))),
        "attacker_no_layers": {k: v for k, v in attacker_arrays().items() if "Dense" not in k},
    }.items():
        np.savez(root / f"{name}.npz", **arrays)
    export_only = policy_arrays()
    for name, meta in {"meta_no_history": policy_meta(history_length=None),
                       "meta_history_5": policy_meta(history_length=5),
                       "meta_bad_dt": policy_meta(control_dt="fast")}.items():
        np.savez(root / "bad" / f"{name}.npz", **changed(export_only, meta=np.array(json.dumps(meta))))
    (root / "checkpoints").mkdir()
    for name, iteration in (("iteration_minus", -1000000), ("four", 4)):
        started = {"iterations": 4, "num_envs": 8, "run_name": "four"}
        np.savez(root / "checkpoints" / f"{name}.npz", **{
            ".iteration": np.int32(iteration), "__args__": np.array(json.dumps(started))})
    (root / "work").mkdir()
    return root


# ---------------------------------------------------------------------------------------------
# the cases: (program, arguments, the words of the one-line error, or None for tyro's own)
# ---------------------------------------------------------------------------------------------

EVALUATE, SIM2SIM, EXPORT, DEPLOY = ("evaluate.py", "sim2sim.py", "export_policy.py",
                                     "deploy/numpy_policy.py")
GOOD = ["--policy", "{f}/good/policy.npz", "--out-dir", "{w}/out"]
EXPORT_DIR = "{f}/good/export"
TYRO = None


def evaluate_cases() -> dict:
    cases = {f"evaluate-{flag}-{value}": (EVALUATE, GOOD + [f"--{flag}", value], words)
             for flag, value, words in [
                 ("command-vx", "nan", "--command-vx: must be a finite"),
                 ("command-vx", "inf", "--command-vx: must be a finite"),
                 ("command-vx", "-inf", "--command-vx: must be a finite"),
                 ("episode-s", "nan", "--episode-s: must be finite"),
                 ("episode-s", "inf", "--episode-s: must be finite"),
                 ("episode-s", "0", "--episode-s"),
                 ("episode-s", "-1", "--episode-s"),
                 ("episode-s", "0.01", "at least one control step"),
                 ("difficulty", "nan", "--difficulty: must be in [0, 1]"),
                 ("difficulty", "1.5", "--difficulty: must be in [0, 1]"),
                 ("difficulty", "-0.1", "--difficulty: must be in [0, 1]"),
                 ("seeds", "0", "--seeds: must be >= 1"),
                 ("seeds", "-3", "--seeds: must be >= 1"),
                 ("seed", "-1", "--seed: must be in [0, 2^32)"),
                 ("seed", str(2**32), "--seed: must be in [0, 2^32)"),
                 ("command-vx", "100", "--command-vx: vx 100 m/s is outside the env's command "
                                       "range [-1, 1] m/s"),
                 ("protocol", "gentle", "--protocol: unknown protocol"),
                 ("axis", "z", "--axis"),
                 ("terrain", "lava", "--terrain: unknown terrain 'lava'"),
                 ("terrain", "curriculum", "--terrain: curriculum is the training map"),
                 ("labels", "", "--labels: a label is empty"),
                 ("attacker", "{f}/attacker.npz", "--attacker: only used with --protocol attack"),
                 ("out-dir", "{f}/a_file.txt", "a_file.txt is a file, not a folder"),
                 ("out-dir", "{f}/a_file.txt/sub", "a_file.txt is a file, not a folder"),
                 ("out-dir", "", "--out-dir: the path is empty"),
                 # tyro's own parse errors
                 ("seeds", "1.5", TYRO), ("seeds", "many", TYRO), ("episode-s", "long", TYRO),
                 ("randomise", "yes", TYRO),
             ]}
    cases["evaluate-labels-count"] = (EVALUATE, GOOD + ["--labels", "a", "b"], "2 labels for 1")
    cases["evaluate-no-policy"] = (EVALUATE, ["--out-dir", "{w}/out"], "--policy: give at least")
    cases["evaluate-unknown-flag"] = (EVALUATE, GOOD + ["--bogus", "1"], TYRO)
    cases["evaluate-missing-value"] = (EVALUATE, GOOD + ["--command-vx"], TYRO)
    cases["evaluate-policy-folder"] = (EVALUATE, ["--policy", "{f}/good", "--out-dir", "{w}/o"],
                                       "good is a folder, not a policy file")
    cases["evaluate-policy-missing"] = (EVALUATE, ["--policy", "{f}/nope.npz", "--out-dir",
                                                   "{w}/o"], "no policy file at {f}/nope.npz")
    for name, (_, words) in bad_policies(policy_arrays()).items():
        cases[f"evaluate-policy-{name}"] = (
            EVALUATE, ["--policy", f"{{f}}/bad/{name}.npz", "--out-dir", "{w}/out"], words)
    for name, words in [("attacker_nan", "NaN or infinite"),
                        ("attacker_no_meta_force", "lacks max_force"),
                        ("attacker_bad_force", "max_force must be a positive number"),
                        ("attacker_no_layers", "no attacker network"),
                        ("good/policy", "has no attacker network")]:
        cases[f"evaluate-attacker-{name.replace('/', '-')}"] = (
            EVALUATE, GOOD + ["--protocol", "attack", "--attacker", f"{{f}}/{name}.npz"], words)
    return cases


def sim2sim_cases() -> dict:
    out = ["--out", "{w}/m.json"]
    cases = {f"sim2sim-{flag}-{'_'.join(values)}": (SIM2SIM, [EXPORT_DIR, *out, f"--{flag}",
                                                              *values], words)
             for flag, values, words in [
                 ("seconds", ["nan"], "--seconds: must be finite"),
                 ("seconds", ["inf"], "--seconds: must be finite"),
                 ("seconds", ["0"], "--seconds"),
                 ("seconds", ["-1"], "--seconds"),
                 ("physics-dt", ["0"], "--physics-dt: must divide"),
                 ("physics-dt", ["nan"], "--physics-dt: must divide"),
                 ("physics-dt", ["inf"], "--physics-dt: must divide"),
                 ("physics-dt", ["-0.002"], "--physics-dt: must divide"),
                 ("physics-dt", ["0.003"], "--physics-dt: must divide"),
                 ("physics-dt", ["0.04"], "--physics-dt: must divide"),
                 ("difficulty", ["nan"], "--difficulty: must be in [0, 1]"),
                 ("difficulty", ["2"], "--difficulty: must be in [0, 1]"),
                 ("command", ["1", "nan", "0"], "--command: VX VY YAW_RATE must be finite"),
                 ("command", ["inf", "0", "0"], "--command: VX VY YAW_RATE must be finite"),
                 ("command", ["100", "0", "0"], "--command: vx 100 m/s is outside the env's "
                  "command range"),
                 ("seed", ["-5"], "--seed: must be in [0, 2^32)"),
                 ("protocol", ["gentle"], "--protocol: unknown protocol"),
                 ("protocol", ["biped-impulse"], "does not apply to the aliengo policy"),
                 ("axis", ["z"], "--axis"),
                 ("terrain", ["lava"], "--terrain: choose flat or one of"),
                 ("terrain", ["curriculum"], "--terrain: choose flat or one of"),
                 ("viewer", [], "--viewer needs a display"),
                 ("video", ["{f}/a_file.txt/v.mp4"], "--video: {f}/a_file.txt is a file"),
                 ("video", ["{f}/good"], "--video: {f}/good is a folder, not a file"),
                 # tyro's own parse errors
                 ("command", ["1", "2"], TYRO), ("seconds", ["long"], TYRO),
                 ("bogus", ["1"], TYRO), ("seed", ["1.5"], TYRO),
             ]}
    cases.update({
        "sim2sim-no-export-dir": (SIM2SIM, [], TYRO),
        "sim2sim-export-missing": (SIM2SIM, ["{f}/nope", *out], "{f}/nope is not a folder"),
        "sim2sim-export-is-file": (SIM2SIM, ["{f}/a_file.txt", *out], "is not a folder"),
        "sim2sim-export-empty": (SIM2SIM, ["{w}", *out], "no policy.npz in"),
        "sim2sim-out-under-file": (SIM2SIM, [EXPORT_DIR, "--out", "{f}/a_file.txt/m.json"],
                                   "--out: {f}/a_file.txt is a file, not a folder"),
        "sim2sim-out-is-folder": (SIM2SIM, [EXPORT_DIR, "--out", "{f}/good"],
                                  "--out: {f}/good is a folder, not a file"),
        "sim2sim-out-empty": (SIM2SIM, [EXPORT_DIR, "--out", ""], "--out: the path is empty"),
    })
    for name, words in [("npz_text", "policy.npz is not a .npz archive"),
                        ("npz_nan", "policy.npz: array 'layer_0_kernel' holds NaN"),
                        ("npz_no_var", "policy.npz: obs_mean or obs_var is missing"),
                        ("npz_pickled", "policy.npz: entry 'obs_var' is a pickled object"),
                        ("npz_no_chain", "do not chain"),
                        ("json_text", "policy.json is not JSON"),
                        ("json_list", "policy.json is not a JSON object"),
                        ("json_no_action", "policy.json: action.clip is missing"),
                        ("json_nan_kp", "policy.json: pd.kp must be a finite positive number"),
                        ("json_history", "says 225 (5 frames of 45)"),
                        ("no_json", "no policy.json in")]:
        cases[f"sim2sim-export-{name}"] = (SIM2SIM, [f"{{f}}/bad_export/{name}", *out], words)
    return cases


def export_cases() -> dict:
    out = ["--out-dir", "{w}/export"]
    cases = {
        "export-no-policy": (EXPORT, [], TYRO),
        "export-two-policies": (EXPORT, ["{f}/good/policy.npz", "{f}/good/policy.npz"], TYRO),
        "export-unknown-flag": (EXPORT, ["{f}/good/policy.npz", *out, "--out", "x"], TYRO),
        "export-missing": (EXPORT, ["{f}/nope.npz", *out], "no policy file at {f}/nope.npz"),
        "export-folder": (EXPORT, ["{f}/good", *out], "{f}/good is a folder, not a policy"),
        "export-out-is-file": (EXPORT, ["{f}/good/policy.npz", "--out-dir", "{f}/a_file.txt"],
                               "--out-dir: {f}/a_file.txt is a file, not a folder"),
        "export-out-under-file": (EXPORT, ["{f}/good/policy.npz", "--out-dir",
                                           "{f}/a_file.txt/x/y"], "a_file.txt is a file"),
        "export-out-empty": (EXPORT, ["{f}/good/policy.npz", "--out-dir", ""], "path is empty"),
        "export-over-its-input": (EXPORT, ["{f}/good/policy.npz", "--out-dir", "{f}/good"],
                                  "would overwrite the policy being exported"),
        "export-meta-no-history": (EXPORT, ["{f}/bad/meta_no_history.npz", *out],
                                   "__meta__ history_length must be a positive number"),
        "export-meta-history-5": (EXPORT, ["{f}/bad/meta_history_5.npz", *out],
                                  "its __meta__ says 225 (5 frames of 45)"),
        "export-meta-bad-dt": (EXPORT, ["{f}/bad/meta_bad_dt.npz", *out],
                               "__meta__ control_dt must be a positive number, got 'fast'"),
    }
    words = {name: w for name, (_, w) in bad_policies(policy_arrays()).items()}
    for name in ("text", "meta_not_json", "pickled", "nan_kernel"):  # the rest: evaluate's
        cases[f"export-policy-{name}"] = (EXPORT, [f"{{f}}/bad/{name}.npz", *out], words[name])
    return cases


def deploy_cases() -> dict:
    cases = {
        "deploy-no-args": (DEPLOY, [], TYRO),
        "deploy-unknown-flag": (DEPLOY, [EXPORT_DIR, "--bogus"], TYRO),
        "deploy-extra-argument": (DEPLOY, [EXPORT_DIR, "more"], TYRO),
        "deploy-steps-word": (DEPLOY, [EXPORT_DIR, "--steps", "many"], TYRO),
        "deploy-steps-0": (DEPLOY, [EXPORT_DIR, "--steps", "0"], "--steps: must be in [1, 10^7]"),
        "deploy-steps-negative": (DEPLOY, [EXPORT_DIR, "--steps", "-4"], "--steps: must be in"),
        "deploy-missing": (DEPLOY, ["{f}/nope"], "{f}/nope is not a folder"),
        "deploy-is-file": (DEPLOY, ["{f}/a_file.txt"], "a_file.txt is not a folder"),
        "deploy-empty": (DEPLOY, ["{w}"], "no policy file at {w}/policy.npz"),
    }
    for name, words in [("npz_text", "is not a .npz archive"), ("npz_nan", "holds NaN"),
                        ("npz_pickled", "is a pickled object"), ("json_text", "is not JSON"),
                        ("json_nan_kp", "pd.kp must be a finite"), ("no_json", "no manifest at")]:
        cases[f"deploy-export-{name}"] = (DEPLOY, [f"{{f}}/bad_export/{name}"], words)
    return cases


ALIENGO, BIPED, ATTACK = "hinf_ppo_aliengo.py", "hinf_ppo_a1_biped.py", "attack_disturber.py"


def training_cases() -> dict:
    """The two training scripts: numbers, run names, choices and combinations, resume files."""
    cases = {}
    for program, prefix in ((ALIENGO, "aliengo"), (BIPED, "biped")):
        for flag, values, words in [
                ("eta", ["nan"], "--eta: must be a finite number"),
                ("eta", ["inf"], "--eta: must be a finite number"),
                ("eta", ["0"], "--eta: must be > 0"),
                ("eta", ["-1"], "--eta: must be > 0"),
                ("max-force", ["nan"], "--max-force: must be a finite number"),
                ("max-force", ["-5"], "--max-force: must be >= 0"),
                ("max-force", ["0"], "--max-force: is 0 with --disturber learned"),
                ("lambda-init", ["nan"], "--lambda-init: must be a finite number"),
                ("lambda-init", ["-1"], "--lambda-init: must be >= 0"),
                ("lambda-max", ["0.5"], "--lambda-max: must be >= --lambda-init"),
                ("alpha", ["-0.1"], "--alpha: must be >= 0"),
                ("learning-rate", ["inf"], "--learning-rate: must be a finite number"),
                ("learning-rate", ["0"], "--learning-rate: must be > 0"),
                ("gamma", ["-2"], "--gamma: must be in [0, 1]"),
                ("gae-lambda", ["5"], "--gae-lambda: must be in [0, 1]"),
                ("hinf-gae-lambda", ["-0.1"], "--hinf-gae-lambda: must be in [0, 1]"),
                ("cost-gamma", ["1"], "--cost-gamma: must be in [0, 1)"),
                ("episode-length-s", ["inf"], "--episode-length-s: must be a finite number"),
                ("episode-length-s", ["0"], "--episode-length-s: must be > 0"),
                ("actor-hidden", ["0"], "--actor-hidden: needs one or more layer widths >= 1"),
                ("critic-hidden", ["64", "0"], "--critic-hidden: needs one or more layer"),
                ("num-envs", ["0"], "--num-envs: must be >= 1"),
                ("iterations", ["-3"], "--iterations: must be >= 1"),
                ("rollout-length", ["5"], "--num-minibatches: 4 does not divide"),
                ("max-grad-norm", ["0"], "--max-grad-norm: must be > 0"),
                ("desired-kl", ["-0.01"], "--desired-kl: must be >= 0"),
                ("num-devices", ["64"], "--num-devices: 64 requested"),
                ("variant", ["best"], "--variant: unknown variant 'best'"),
                ("disturber", ["wind"], "--disturber: unknown disturber 'wind'"),
                ("impl", ["cuda"], "--impl: unknown MJX implementation 'cuda'"),
                ("run-name", [".."], "--run-name: must be one folder name under runs/"),
                ("run-name", ["a/b"], "--run-name: must be one folder name under runs/"),
                ("run-name", [""], "--run-name: must be one folder name under runs/"),
                ("run-name", ["x" * 300], "--run-name: too long"),
                ("resume", ["{w}/missing.npz"], "--resume: no checkpoint at"),
                ("resume", ["{f}/a_file.txt"], "is not a checkpoint written by this script"),
                ("resume", ["{f}/good/policy.npz"], "is not a checkpoint written by this script"),
                ("resume", ["{f}/checkpoints/iteration_minus.npz"],
                 "its iteration -1000000 is not in [0, 4]"),
                ("resume", ["{f}/checkpoints/four.npz", "--iterations", "2"],
                 "--iterations: 2 is below the checkpoint's iteration 4"),
                ("seed", ["-1"], "--seed: must be in [0, 2^32), got -1"),
                ("seed", ["18446744073709551616"], "--seed: must be in [0, 2^32)"),
                ("run-name", ["a\nb"], "--run-name: must be printable"),
                ("run-name", ["a\udcff"], "--run-name: is not valid UTF-8 text"),
                ("exp-name", ["a/b"], "--exp-name: must be one folder name under runs/"),
                ("exp-name", ["x\ty"], "--exp-name: must be printable"),
                ("episode-length-s", ["0.001"], "--episode-length-s: must be at least one "
                                                "control step (0.02 s)"),
                ("num-processes", ["2", "--process-id", "1"],
                 "--num-processes: needs --coordinator-address"),
                ("process-id", ["1"], "--process-id: needs --coordinator-address"),
                ("num-envs", ["100000000"], "--num-envs: 100000000 envs x 100 steps need at "
                                            "least"),
                ("variant", ["baseline", "--disturber", "learned"],
                 "--disturber: learned contradicts --variant baseline"),
                ("variant", ["ours", "--disturber", "uniform"],
                 "--disturber: uniform contradicts --variant ours"),
                ("variant", ["baseline", "--hinf-loss"],
                 "--hinf-loss: on contradicts --variant baseline"),
                # tyro's own parse errors
                ("num-envs", ["many"], TYRO), ("eta", ["high"], TYRO), ("bogus", ["1"], TYRO)]:
            cases[f"{prefix}-{flag}-{'_'.join(values)}"] = (program, [f"--{flag}", *values], words)
    cases["aliengo-terrain-moon"] = (ALIENGO, ["--terrain", "moon"], "--terrain: unknown terrain")
    cases["aliengo-terrain-difficulty-1.5"] = (ALIENGO, ["--terrain-difficulty", "1.5"],
                                              "--terrain-difficulty: must be in [0, 1]")
    cases["biped-variant-ours-no-hinf"] = (BIPED, ["--variant", "ours-no-hinf"],
                                           "--variant: unknown variant 'ours-no-hinf'")
    cases["biped-terrain"] = (BIPED, ["--terrain", "flat"], TYRO)  # the biped has no terrains
    cases["aliengo-estimator-hidden-0"] = (ALIENGO, ["--estimator-hidden", "0"],
                                          "--estimator-hidden: needs one or more layer widths")
    cases["aliengo-estimator-coef-nan"] = (ALIENGO, ["--estimator-coef", "nan"],
                                          "--estimator-coef: must be a finite number")
    cases["aliengo-estimator-coef--1"] = (ALIENGO, ["--estimator-coef", "-1"],
                                         "--estimator-coef: must be >= 0")
    cases["aliengo-estimator-learning-rate-0"] = (ALIENGO, ["--estimator-learning-rate", "0"],
                                                  "--estimator-learning-rate: must be > 0")
    cases["biped-estimator"] = (BIPED, ["--no-velocity-estimator"], TYRO)  # only the Aliengo's
    return cases


def attack_cases() -> dict:
    good = ["--policy", "{f}/good/policy.npz"]
    cases = {f"attack-{flag}-{'_'.join(values)}": (ATTACK, good + [f"--{flag}", *values], words)
             for flag, values, words in [
                 ("eta", ["0"], "--eta: must be > 0"),
                 ("eta", ["nan"], "--eta: must be a finite number"),
                 ("max-force", ["-1"], "--max-force: must be > 0"),
                 ("cost-gamma", ["1"], "--cost-gamma: must be in [0, 1)"),
                 ("gae-lambda", ["-0.5"], "--gae-lambda: must be in [0, 1]"),
                 ("hidden", ["0"], "--hidden: needs one or more layer widths >= 1"),
                 ("num-envs", ["0"], "--num-envs: must be >= 1"),
                 ("num-minibatches", ["7"], "--num-minibatches: 7 does not divide"),
                 ("episode-length-s", ["inf"], "--episode-length-s: must be a finite number"),
                 ("disturber", ["wind"], "--disturber: unknown disturber 'wind'"),
                 ("critic-target", ["reward"], "--critic-target: unknown target 'reward'"),
                 ("force-magnitude", ["30"], "--force-magnitude: only with --disturber"),
                 ("command", ["nan", "0", "0"], "--command: must be finite numbers"),
                 ("command", ["100", "0", "0"], "--command: vx 100 m/s is outside the env's "
                                                "command range [-1, 1] m/s"),
                 ("seed", ["-1"], "--seed: must be in [0, 2^32), got -1"),
                 ("exp-name", ["a/b"], "--exp-name: must be one folder name under runs/"),
                 ("run-name", ["a\nb"], "--run-name: must be printable"),
                 ("episode-length-s", ["0.001"], "--episode-length-s: must be at least one "
                                                 "control step"),
                 ("terrain", ["moon"], "--terrain: unknown terrain 'moon'"),
                 ("run-name", [".."], "--run-name: must be one folder name under runs/"),
                 ("resume", ["{w}/missing.npz"], "--resume: no checkpoint at"),
                 ("iterations", ["many"], TYRO),
             ]}
    cases["attack-no-policy"] = (ATTACK, [], "--policy: required")
    cases["attack-policy-missing"] = (ATTACK, ["--policy", "{w}/nope.npz"], "--policy:")
    cases["attack-uniform-direction-no-magnitude"] = (
        ATTACK, good + ["--disturber", "uniform-direction"], "--force-magnitude: required")
    for name in ("nan_kernel", "meta_not_json", "no_layers", "pickled"):
        words = bad_policies(policy_arrays())[name][1]
        cases[f"attack-policy-{name}"] = (ATTACK, ["--policy", f"{{f}}/bad/{name}.npz"], words)
    return cases


REPRODUCE = "reproduce.py"


def reproduce_cases() -> dict:
    """reproduce.py checks every step's flags with the step's own program before the first
    step (here with --dry-run, which would only print the plan)."""
    dry = ["--budget", "tiny", "--dry-run", "--out-dir", "{w}/out"]
    return {
        "reproduce-terrain-moon": (REPRODUCE, dry + ["--terrains", "flat", "moon"],
                                   "step 'evaluate none on moon': --terrain: unknown terrain"),
        "reproduce-terrain-curriculum": (REPRODUCE, dry + ["--terrains", "curriculum"],
                                         "--terrain: curriculum is the training map"),
        "reproduce-terrains-twice": (REPRODUCE, dry + ["--terrains", "flat", "flat"],
                                     "--terrains: give one or more different terrains"),
        "reproduce-difficulty-nan": (REPRODUCE, dry + ["--difficulty", "nan"],
                                     "--difficulty: must be in [0, 1]"),
        "reproduce-seed-negative": (REPRODUCE, dry + ["--seed", "-1"], "--seed: must be in"),
        "reproduce-budget": (REPRODUCE, ["--budget", "huge", "--dry-run"], "--budget: choose"),
        "reproduce-out-dir-file": (REPRODUCE, ["--budget", "tiny", "--dry-run", "--out-dir",
                                               "{f}/a_file.txt"], "a_file.txt is a file"),
        "reproduce-seed-word": (REPRODUCE, dry + ["--seed", "one"], TYRO),
    }


ENV_BENCH, A1_BENCH, TRAINING_BENCH, BRAX_BENCH = (
    "benchmarks/env_throughput.py", "benchmarks/a1_env_throughput.py",
    "benchmarks/training_throughput.py", "benchmarks/brax_ppo.py")


def benchmark_cases() -> dict:
    """The four benchmarks: sizes and counts, sizes a measurement cannot cut, terrains and kinds,
    training_throughput's --markdown file and its hidden --child mode."""
    rows = [
        (ENV_BENCH, "batch-sizes", ["0"], "--batch-sizes: give one or more sizes >= 1"),
        (ENV_BENCH, "batch-sizes", ["32", "-1"], "--batch-sizes: give one or more sizes >= 1"),
        (ENV_BENCH, "batch-sizes", [], "--batch-sizes: give one or more sizes >= 1"),
        (ENV_BENCH, "unroll", ["0"], "--unroll: must be >= 1, got 0"),
        (ENV_BENCH, "repeats", ["-2"], "--repeats: must be >= 1, got -2"),
        (ENV_BENCH, "terrains", ["moon"], "--terrains: unknown terrain 'moon'"),
        (ENV_BENCH, "terrains", ["flat", "lava"], "--terrains: unknown terrain 'lava'"),
        (ENV_BENCH, "terrains", [], "--terrains: give one or more terrains"),
        (ENV_BENCH, "unroll", ["1.5"], TYRO),
        (ENV_BENCH, "batch-sizes", ["many"], TYRO),
        (ENV_BENCH, "terrain", ["flat"], TYRO),  # the flag is --terrains
        (A1_BENCH, "batch", ["0"], "--batch: must be >= 1, got 0"),
        (A1_BENCH, "batch", ["-8"], "--batch: must be >= 1, got -8"),
        (A1_BENCH, "unroll", ["0"], "--unroll: must be >= 1, got 0"),
        (A1_BENCH, "unroll", ["-1"], "--unroll: must be >= 1, got -1"),
        (A1_BENCH, "repeats", ["0"], "--repeats: must be >= 1, got 0"),
        (A1_BENCH, "batch", ["1.5"], TYRO),
        (A1_BENCH, "repeats", ["many"], TYRO),
        (A1_BENCH, "batch", [], TYRO),
        (A1_BENCH, "terrain", ["flat"], TYRO),  # the biped benchmark has no terrains
        (TRAINING_BENCH, "num-envs", ["0"], "--num-envs: give one or more sizes >= 1"),
        (TRAINING_BENCH, "num-envs", [], "--num-envs: give one or more sizes >= 1"),
        (TRAINING_BENCH, "num-envs", ["128", "128"], "--num-envs: give each size once"),
        (TRAINING_BENCH, "num-envs", ["130"], "--num-envs: brax needs multiples of 4"),
        (TRAINING_BENCH, "rollout-length", ["0"], "--rollout-length: must be >= 1, got 0"),
        (TRAINING_BENCH, "rollout-length", ["5"], "--rollout-length: must be a multiple of 4"),
        (TRAINING_BENCH, "iterations", ["0"], "--iterations: must be >= 1, got 0"),
        (TRAINING_BENCH, "iterations", ["1"], "--iterations: brax needs at least 2"),
        (TRAINING_BENCH, "repeats", ["0"], "--repeats: must be >= 1, got 0"),
        (TRAINING_BENCH, "kinds", ["env", "fast"], "--kinds: unknown kind 'fast'"),
        (TRAINING_BENCH, "kinds", ["env", "env"], "--kinds: give each kind once"),
        (TRAINING_BENCH, "kinds", [], "--kinds: give one or more of env, ours, plain, brax"),
        (TRAINING_BENCH, "terrain", ["moon"], "--terrain: unknown terrain 'moon'"),
        (TRAINING_BENCH, "markdown", ["{f}/good"], "--markdown: {f}/good is a folder, not a file"),
        (TRAINING_BENCH, "markdown", ["{f}/a_file.txt/t.md"],
         "--markdown: {f}/a_file.txt is a file, not a folder"),
        (TRAINING_BENCH, "markdown", [""], "--markdown: the path is empty"),
        (TRAINING_BENCH, "json", ["{f}/a_file.txt/t.json"],
         "--json: {f}/a_file.txt is a file, not a folder"),
        (TRAINING_BENCH, "impl", ["moon"], "--impl: unknown MJX implementation 'moon'"),
        (TRAINING_BENCH, "impl", ["warp"], "--impl warp: brax builds its env itself, in JAX"),
        (TRAINING_BENCH, "child-timeout-s", ["-1"], "--child-timeout-s: must be >= 0"),
        (TRAINING_BENCH, "child", ["fast", "8"], "--child: unknown kind 'fast'"),
        (TRAINING_BENCH, "child", ["env", "0"], "--child: NUM_ENVS must be >= 1"),
        (TRAINING_BENCH, "num-envs", ["many"], TYRO),
        (TRAINING_BENCH, "iterations", ["2.5"], TYRO),
        (TRAINING_BENCH, "breakdown", ["yes"], TYRO),
        (TRAINING_BENCH, "child", ["env"], TYRO),
        (BRAX_BENCH, "num-envs", ["0"], "--num-envs: must be >= 1, got 0"),
        (BRAX_BENCH, "rollout-length", ["-1"], "--rollout-length: must be >= 1, got -1"),
        (BRAX_BENCH, "num-minibatches", ["0"], "--num-minibatches: must be >= 1, got 0"),
        (BRAX_BENCH, "num-minibatches", ["3"], "--num-minibatches: 3 does not divide --num-envs"),
        (BRAX_BENCH, "update-epochs", ["0"], "--update-epochs: must be >= 1, got 0"),
        (BRAX_BENCH, "iterations", ["2"], "--iterations: must be >= 3"),
        (BRAX_BENCH, "terrain", ["moon"], "--terrain: unknown terrain 'moon'"),
        (BRAX_BENCH, "num-envs", ["many"], TYRO),
        (BRAX_BENCH, "reset-env-info", ["yes"], TYRO),
        (BRAX_BENCH, "bogus", ["1"], TYRO),
    ]
    prefixes = {ENV_BENCH: "env-bench", A1_BENCH: "a1-bench", TRAINING_BENCH: "training-bench",
                BRAX_BENCH: "brax-bench"}
    cases = {f"{prefixes[program]}-{flag}-{'_'.join(v or 'empty' for v in values) or 'nothing'}":
             (program, [f"--{flag}", *values], words) for program, flag, values, words in rows}
    cases["training-bench-breakdown-rollout-length-6"] = (
        TRAINING_BENCH, ["--breakdown", "--rollout-length", "6"],
        "--rollout-length: must be a multiple of 4")
    return cases


def readable_ids(cases: dict) -> dict:
    """Case names usable as test ids and folder names: placeholders dropped, odd characters _."""
    return {re.sub(r"[^A-Za-z0-9_.-]+", "_", name.replace("{f}/", "")): case
            for name, case in cases.items()}


CASES = readable_ids({**training_cases(), **attack_cases(), **reproduce_cases(),
                      **evaluate_cases(), **sim2sim_cases(), **export_cases(), **deploy_cases(),
                      **benchmark_cases()})

# The cases also run as processes of the scripts: two a program (one a benchmark; two for
# training_throughput.py and its hidden child mode), two each of a number, a path, a malformed
# file and a tyro parse error.
SCRIPT_CASES = [
    "aliengo-eta-nan",
    "aliengo-num-envs-many",
    "biped-run-name-..",
    "aliengo-run-name-a_",  # invalid UTF-8 bytes in argv, as a shell passes them
    "attack-policy-nan_kernel",
    "evaluate-command-vx-nan",  # refused before evaluate.py's heavy imports
    "evaluate-policy-nan_kernel",  # after them
    "sim2sim-out-under-file",
    "sim2sim-seed-1.5",
    "export-out-is-file",
    "export-policy-nan_kernel",
    "deploy-steps-0",
    "deploy-unknown-flag",
    "reproduce-terrain-moon",
    "env-bench-unroll-0",  # refused before the benchmarks' heavy imports
    "a1-bench-batch-1.5",
    "training-bench-markdown-a_file.txt_t.md",
    "training-bench-child-fast_8",  # the hidden mode the comparison starts its processes in
    "brax-bench-terrain-moon",  # after them
]
__doc__ = __doc__.format(count=len(CASES), scripts=len(SCRIPT_CASES))

# program -> (module, its command-line entry: argv -> exit code)
ENTRIES = {ALIENGO: ("hinf_ppo_aliengo", "cli"), BIPED: ("hinf_ppo_a1_biped", "cli"),
           ATTACK: ("attack_disturber", "cli"), EVALUATE: ("evaluate", "cli"),
           SIM2SIM: ("sim2sim", "main"), EXPORT: ("export_policy", "cli"),
           DEPLOY: ("deploy.numpy_policy", "cli"), REPRODUCE: ("reproduce", "cli"),
           ENV_BENCH: ("benchmarks.env_throughput", "cli"),
           A1_BENCH: ("benchmarks.a1_env_throughput", "cli"),
           TRAINING_BENCH: ("benchmarks.training_throughput", "cli"),
           BRAX_BENCH: ("benchmarks.brax_ppo", "cli")}
# the first step of real work of the programs that have one (minutes of compiling, simulating)
WORK = (("hinf_ppo_aliengo", "make_training"), ("hinf_ppo_a1_biped", "make_training"),
        ("attack_disturber", "make_env"), ("evaluate", "make_env"), ("sim2sim", "run"),
        ("benchmarks.env_throughput", "make_env"), ("benchmarks.a1_env_throughput", "make_env"),
        ("benchmarks.training_throughput", "run_child"),  # a measurement's process
        ("benchmarks.training_throughput", "child"),  # a measurement, in that process
        ("benchmarks.brax_ppo", "measure_brax_ppo"))
# warnings Python does not print by default; any other would be a second stderr line
SILENT_WARNINGS = (DeprecationWarning, PendingDeprecationWarning, ImportWarning, ResourceWarning)


class StartedWork(AssertionError):
    """A case got past every check of its program."""


def tree(folder) -> dict:
    """path -> (size, mtime) of every file and folder under folder."""
    listing = {}
    for parent, dirs, names in os.walk(folder):
        for name in dirs + names:
            path = os.path.join(parent, name)
            stat = os.stat(path)
            listing[path] = (stat.st_size, stat.st_mtime_ns)
    return listing


def inputs(root) -> dict:
    """The tree of the files the cases read (the scripts' working folders left out)."""
    work = str(root / "work")
    return {p: v for p, v in tree(root).items() if not p.startswith(work)}


def check(code, stdout: str, stderr: str, words, left: list) -> None:
    """One case's outcome: exit code 2, no traceback, nothing written in its working folder,
    and one `error: ...` line with the words (words None: tyro's own message, its format)."""
    assert "Traceback" not in stderr + stdout, stderr
    assert code == 2, (code, stdout, stderr)
    assert left == [], f"wrote {left}"
    if words is None:
        assert stderr.strip() and not stderr.startswith("error:"), stderr
        return
    lines = stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), stderr
    assert words in lines[0], lines[0]
    assert "allow_pickle" not in lines[0]


@pytest.mark.parametrize("name", list(CASES))
def test_a_mistake_is_one_line_exit_2_and_writes_nothing(files, name, tmp_path, monkeypatch,
                                                         capfd):
    program, arguments, words = CASES[name]
    fill = {"f": str(files), "w": str(tmp_path)}
    module, entry = ENTRIES[program]
    entry = getattr(importlib.import_module(module), entry)  # imports JAX: not at collection

    def started_work(*args, **kwargs):
        raise StartedWork(f"{name} passed every check: {program} would start working")

    for work_module, function in WORK:
        monkeypatch.setattr(importlib.import_module(work_module), function, started_work)
    monkeypatch.chdir(tmp_path)
    for variable in ("DISPLAY", "WAYLAND_DISPLAY"):  # as a headless machine (--viewer)
        monkeypatch.delenv(variable, raising=False)
    environment, before = dict(os.environ), inputs(files)
    capfd.readouterr()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with pytest.raises(SystemExit) as exited:  # as the scripts' `sys.exit(cli())`
            sys.exit(entry([a.format(**fill) for a in arguments]))
    stdout, stderr = capfd.readouterr()
    check(exited.value.code, stdout, stderr, None if words is None else words.format(**fill),
          os.listdir(tmp_path))
    shown = [f"{w.category.__name__}: {w.message}" for w in caught
             if not issubclass(w.category, SILENT_WARNINGS)]
    assert shown == [], shown  # a script would print them: more stderr lines
    assert inputs(files) == before, "the case changed or wrote files beside its inputs"
    # what the next case would inherit (monkeypatch restores only what it changed itself)
    assert os.getcwd() == str(tmp_path), "the case changed the working folder"
    assert dict(os.environ) == environment, "the case changed the environment variables"


def run_script(name: str, root) -> dict:
    program, arguments, words = CASES[name]
    work = root / "work" / name
    work.mkdir()
    fill = {"f": str(root), "w": str(work)}
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env.update(TF_CPP_MIN_LOG_LEVEL="3", JAX_PLATFORMS="cpu", PYTHONPATH=REPO)
    proc = subprocess.run([sys.executable, os.path.join(REPO, program),
                           *[a.format(**fill) for a in arguments]],
                          cwd=work, env=env, capture_output=True, text=True, timeout=300)
    return {"proc": proc, "words": None if words is None else words.format(**fill),
            "left": os.listdir(work)}


@pytest.fixture(scope="module")
def script_results(files):
    """SCRIPT_CASES run once, in parallel; the files they read checked unchanged afterwards."""
    before = inputs(files)
    with ThreadPoolExecutor(max_workers=max(2, os.cpu_count() or 2)) as pool:
        done = dict(zip(SCRIPT_CASES, pool.map(lambda name: run_script(name, files),
                                               SCRIPT_CASES)))
    assert inputs(files) == before, "a script changed or wrote files beside its inputs"
    return done


@pytest.mark.parametrize("name", SCRIPT_CASES)
def test_the_script_exits_2_with_one_line(script_results, name):
    result = script_results[name]
    proc = result["proc"]
    check(proc.returncode, proc.stdout, proc.stderr, result["words"], result["left"])


def test_the_cases_cover_each_program_and_kind():
    programs = [program for program, _, _ in CASES.values()]
    assert len(CASES) >= 100
    assert all(programs.count(p) >= (7 if p == REPRODUCE else 9) for p in ENTRIES)
    assert sum(words is TYRO for _, _, words in CASES.values()) >= 10
    scripts = [CASES[name] for name in SCRIPT_CASES]  # a KeyError: a renamed case
    assert {program for program, _, _ in scripts} == set(ENTRIES)
    assert any(words is TYRO for _, _, words in scripts)


def test_the_valid_inputs_the_cases_change_are_accepted(files, tmp_path):
    """The mistakes are one change each to inputs that work: the good policy exports (into
    folders created with their parents) and its export runs with deploy/numpy_policy.py."""
    env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3", JAX_PLATFORMS="cpu")
    export = subprocess.run([sys.executable, os.path.join(REPO, EXPORT), f"{files}/good/policy.npz",
                             "--out-dir", str(tmp_path / "new" / "export")],
                            capture_output=True, text=True, timeout=300, env=env)
    assert export.returncode == 0, export.stderr
    assert sorted(os.listdir(tmp_path / "new" / "export")) == ["policy.json", "policy.npz"]
    deploy = subprocess.run([sys.executable, os.path.join(REPO, DEPLOY),
                             str(tmp_path / "new" / "export"), "--steps", "10"],
                            capture_output=True, text=True, timeout=300, env=env)
    assert deploy.returncode == 0 and "270 observations -> 12 actions" in deploy.stdout, (
        deploy.stderr)


def test_an_unwritable_output_is_refused(tmp_path, monkeypatch):
    """Root (as in CI containers) may write anywhere, so the permission is faked here."""
    import evaluate
    import export_policy

    monkeypatch.setattr(os, "access", lambda path, mode: False)
    assert evaluate.output_problem(str(tmp_path / "out"), folder=True) == (
        f"{tmp_path} is not writable")
    assert evaluate.output_problem(str(tmp_path), folder=True) == f"{tmp_path} is not writable"
    assert export_policy.output_problem(str(tmp_path / "a" / "b"), folder=True) == (
        f"{tmp_path} is not writable")
    monkeypatch.undo()
    assert evaluate.output_problem(str(tmp_path / "new" / "out"), folder=True) is None
    assert evaluate.output_problem(str(tmp_path / "new" / "m.json"), folder=False) is None


def test_the_benchmarks_reach_their_work_with_valid_flags(monkeypatch, capfd):
    """The other side of the benchmark cases: a valid command line passes every check and
    reaches the function WORK stops the cases at; training_throughput.py's children parse the
    command lines its parent starts them with (their processes faked, no measuring)."""
    class Work(Exception):
        pass

    def work(*args, **kwargs):
        raise Work

    for program, argv, function in [
            (ENV_BENCH, ["--batch-sizes", "8", "--terrains", "flat", "stairs_up"], "make_env"),
            (A1_BENCH, ["--batch", "8"], "make_env"),
            (BRAX_BENCH, ["--num-envs", "8", "--iterations", "3"], "measure_brax_ppo")]:
        module = importlib.import_module(ENTRIES[program][0])
        monkeypatch.setattr(module, function, work)
        with pytest.raises(Work):
            module.cli(argv)

    import benchmarks.training_throughput as tt

    started, measured = [], []
    result = {"env_steps_per_s": 1.0, "first_iteration_s": 1.0, "peak_rss_gib": 1.0}

    def run(command, **kwargs):
        started.append(command[2:])
        return subprocess.CompletedProcess(command, 0, "RESULT " + json.dumps(result), "")

    monkeypatch.setattr(tt.subprocess, "run", run)
    monkeypatch.setattr(tt, "child", lambda *args: measured.append(args))
    assert tt.cli(["--num-envs", "8", "12", "--rollout-length", "4", "--iterations", "2",
                   "--repeats", "1", "--terrain", "discrete"]) == 0
    assert [argv[:3] for argv in started] == [["--child", kind, str(n)] for n in (8, 12)
                                              for kind in tt.KINDS]
    assert all(tt.cli(argv) == 0 for argv in started)
    assert measured == [(kind, n, 4, 2, "discrete", "jax") for n in (8, 12)
                        for kind in tt.KINDS]
    assert "| 12 | ours |" in capfd.readouterr().out
