"""Reading the networks the training scripts write, without their code: policy files
(`policy.npz`, the actor and its observation normaliser) and attacker files (`attacker.npz`,
a disturber trained by attack_disturber.py and its privileged-observation normaliser).

Both are plain `.npz` archives (loaded with allow_pickle=False) holding an ELU MLP's Dense
layers under flax's names (`...['Dense_0']['kernel']`, ...), the normaliser's mean and
variance, and a JSON `__meta__` entry. A policy file may also hold a velocity estimator
(`estimator[...]`, an ELU MLP): its output, from the normalised observation, is appended to
that observation before the actor's first layer. The forward pass here is a few lines of jnp
(NumPy works too), so evaluation, attacks and export need no flax module definitions.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import zipfile

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

NORMALISER_CLIP = 10.0  # RunningStats.normalise clips the standardised observation to +-this
# np.savez stores entries uncompressed: an entry's bytes are within the file's size. Up to this
# factor leaves room for a file compressed elsewhere (np.savez_compressed).
MAX_EXPANSION = 16
ACTIONS = {"aliengo": 12, "a1_biped": 12}  # joint targets of each robot's policy
_DENSE = re.compile(r"\['Dense_(\d+)'\]\['(kernel|bias)'\]$")


def normalise(x, mean, var, xp=jnp):
    """Raw observations (..., in) as the networks read them, standardised by the normaliser's
    mean and var and clipped: the one formula of training (RunningStats) and of every reader of
    a policy or attacker file (MLPFile); xp is jax.numpy or numpy."""
    return xp.clip((x - mean) / xp.sqrt(var + 1e-8), -NORMALISER_CLIP, NORMALISER_CLIP)


@struct.dataclass
class RunningStats:
    """The training scripts' observation normaliser, running statistics merged by Chan et al.'s
    parallel update; policy and attacker files carry its mean and var (MLPFile.normalise)."""

    mean: jnp.ndarray
    var: jnp.ndarray
    count: jnp.ndarray

    @classmethod
    def create(cls, size):
        return cls(jnp.zeros(size), jnp.ones(size), jnp.float32(1e-4))

    def update(self, x):
        """x (..., size): merge a batch into the statistics."""
        x = x.reshape(-1, x.shape[-1])
        n = x.shape[0]
        batch_mean, batch_var = jnp.mean(x, 0), jnp.var(x, 0)
        total = self.count + n
        delta = batch_mean - self.mean
        mean = self.mean + delta * n / total
        m2 = self.var * self.count + batch_var * n + jnp.square(delta) * self.count * n / total
        return RunningStats(mean, m2 / total, total)

    def normalise(self, x):
        return normalise(x, self.mean, self.var)


class PolicyFileError(Exception):
    """A missing, corrupt or mismatched policy/attacker file: the message says which and why."""


@dataclasses.dataclass(frozen=True)
class MLPFile:
    """An MLP read from a file: layers [(kernel (in, out), bias (out,)), ...], ELU between;
    for a policy with a velocity estimator, the estimator's layers, run first."""

    layers: tuple
    log_std: np.ndarray  # (out,) the Gaussian's state-independent log std
    obs_mean: np.ndarray  # (in,) normaliser
    obs_var: np.ndarray  # (in,)
    meta: dict
    estimator: tuple = ()  # its layers, or () without one

    @property
    def input_size(self) -> int:
        return self.obs_mean.shape[0]

    @property
    def output_size(self) -> int:
        return self.layers[-1][0].shape[1]

    def normalise(self, obs, xp=jnp):
        """Raw observations (..., in) as the networks read them: normalised and clipped."""
        return normalise(obs, self.obs_mean, self.obs_var, xp)

    def mean(self, obs, xp=jnp):
        """Deterministic output (the Gaussian's mean) for raw observations (..., in); xp is
        jax.numpy or numpy."""
        x = self.normalise(obs, xp)
        if self.estimator:
            x = xp.concatenate([x, mlp_forward(self.estimator, x, xp)], axis=-1)
        return mlp_forward(self.layers, x, xp)

    def sample(self, obs, rng: jax.Array):
        """A draw from the Gaussian (jnp only)."""
        mean = self.mean(obs)
        return mean + jnp.exp(self.log_std) * jax.random.normal(rng, mean.shape)


def mlp_forward(layers, x, xp=jnp):
    """ELU MLP of (kernel, bias) layers, linear output."""
    for i, (kernel, bias) in enumerate(layers):
        x = x @ kernel + bias
        if i < len(layers) - 1:
            x = xp.where(x > 0, x, xp.expm1(xp.minimum(x, 0.0)))  # ELU
    return x


def _read(path: str, what: str, wanted) -> dict:
    """The arrays of the .npz at path whose names wanted(name) accepts, each read once (other
    entries are never decompressed); PolicyFileError naming the file unless it is a zip of
    plain (non-object) arrays whose entries declare no more bytes than the file could hold
    uncompressed (an extra 2 GiB entry of zeros in a 2 MB file took 2.3 GB to read). np.load
    runs with allow_pickle=False: pickled entries are refused, as a file from elsewhere could
    run code when unpickled."""
    if not os.path.exists(path):
        raise PolicyFileError(f"no {what} file at {path}")
    if not os.path.isfile(path):
        raise PolicyFileError(f"{path} is a folder, not a {what} file")
    if not zipfile.is_zipfile(path):
        raise PolicyFileError(f"{path} is not a {what} file (not a .npz archive)")
    import run_utils  # the zip directory's bounds, shared with the checkpoint reader

    directory = run_utils.npz_directory(path, path, f"{what} file", PolicyFileError)
    limit = MAX_EXPANSION * os.path.getsize(path) + run_utils.NPY_HEADER_BYTES
    for key, size in directory.items():
        if wanted(key) and size > limit:
            raise PolicyFileError(f"{path}: entry {key!r} declares {size:,} bytes, more than "
                                  f"{MAX_EXPANSION}x the file's {os.path.getsize(path):,} "
                                  f"(not written by this code; not read)")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {}
            for key in filter(wanted, data.files):
                try:
                    arrays[key] = data[key]
                except ValueError as error:
                    if "pickle" not in str(error):
                        raise
                    # an object array, which only unpickling would read
                    raise PolicyFileError(f"{path}: entry {key!r} is a pickled object, not a "
                                          f"numeric array (not read)") from None
            return arrays
    except PolicyFileError:
        raise
    except Exception as error:
        raise PolicyFileError(f"{path} is not a {what} file (not a readable .npz: "
                              f"{type(error).__name__})") from None


def _numeric(arrays: dict, key: str, path: str, ndim: int) -> np.ndarray:
    """arrays[key] as float32, checked real-numbered, of ndim dimensions and finite."""
    if key not in arrays:
        raise PolicyFileError(f"{path}: array {key!r} is missing")
    value = arrays[key]
    if value.dtype.kind not in "fiu":
        raise PolicyFileError(f"{path}: array {key!r} is not numeric (dtype {value.dtype})")
    if value.ndim != ndim:
        raise PolicyFileError(f"{path}: array {key!r} has shape {value.shape}, expected "
                              f"{ndim} dimension{'s' if ndim != 1 else ''}")
    value = value.astype(np.float32)
    if not np.all(np.isfinite(value)):
        raise PolicyFileError(f"{path}: array {key!r} holds NaN or infinite values")
    return value


def _mlp(arrays: dict, prefix: str, path: str, what: str) -> tuple:
    found = {}
    for key in arrays:
        match = _DENSE.search(key)
        if key.startswith(prefix) and match:
            found.setdefault(int(match.group(1)), {})[match.group(2)] = key
    if not found:
        raise PolicyFileError(f"{path} has no {what} network (no {prefix!r} Dense layers)")
    for i in range(max(found) + 1):
        for part in ("kernel", "bias"):
            if part not in found.get(i, {}):
                raise PolicyFileError(f"{path}: the {what} network's Dense_{i} {part} is missing")
    layers = []
    for i in range(len(found)):
        kernel = _numeric(arrays, found[i]["kernel"], path, 2)
        bias = _numeric(arrays, found[i]["bias"], path, 1)
        if bias.shape != (kernel.shape[1],):
            raise PolicyFileError(f"{path}: the {what} network's Dense_{i} bias has shape "
                                  f"{bias.shape}, its kernel {kernel.shape}")
        layers.append((kernel, bias))
    for i, ((k0, _), (k1, _)) in enumerate(zip(layers, layers[1:])):
        if k0.shape[1] != k1.shape[0]:
            raise PolicyFileError(f"{path}: layer sizes of the {what} network do not chain "
                                  f"(Dense_{i} {k0.shape}, Dense_{i + 1} {k1.shape})")
    return tuple(layers)


def _meta(arrays: dict, path: str, what: str) -> dict:
    if "__meta__" not in arrays:
        raise PolicyFileError(f"{path} is not a {what} file (no __meta__ entry)")
    entry = arrays["__meta__"]
    if entry.ndim != 0 or entry.dtype.kind not in "US":
        raise PolicyFileError(f"{path}: __meta__ is not a JSON string")
    try:
        meta = json.loads(entry.item())
    except json.JSONDecodeError as error:
        raise PolicyFileError(f"{path}: __meta__ is not JSON ({error.msg} at character "
                              f"{error.pos})") from None
    if not isinstance(meta, dict):
        raise PolicyFileError(f"{path}: __meta__ is not a JSON object")
    return meta


def _load(path: str, prefix: str, mean_key: str, var_key: str, what: str) -> MLPFile:
    def wanted(key):
        return (key in (mean_key, var_key, "__meta__") or key.startswith(prefix)
                or (prefix == "actor" and key.startswith("estimator")))

    arrays = _read(path, what, wanted)
    meta = _meta(arrays, path, what)
    layers = _mlp(arrays, prefix, path, what)
    estimator = ()
    if prefix == "actor" and any(key.startswith("estimator") for key in arrays):
        estimator = _mlp(arrays, "estimator", path, "velocity estimator")
    mlp = MLPFile(layers, _numeric(arrays, f"{prefix}['params']['log_std']", path, 1),
                  _numeric(arrays, mean_key, path, 1), _numeric(arrays, var_key, path, 1), meta,
                  estimator)
    network_input = layers[0][0].shape[0]
    if estimator:
        network_input = estimator[0][0].shape[0]
        estimate_size = estimator[-1][0].shape[1]
        if layers[0][0].shape[0] != network_input + estimate_size:
            raise PolicyFileError(
                f"{path}: the {what} network reads {layers[0][0].shape[0]} inputs, not the "
                f"{network_input} observations plus the estimator's {estimate_size} outputs")
    for name, value, side, size in ((mean_key, mlp.obs_mean, "input", network_input),
                                    (var_key, mlp.obs_var, "input", network_input),
                                    ("log_std", mlp.log_std, "output", mlp.output_size)):
        if value.shape != (size,):
            raise PolicyFileError(f"{path}: {name} has shape {value.shape}, the network's "
                                  f"{side} is {size}")
    if np.any(mlp.obs_var < 0):
        raise PolicyFileError(f"{path}: {var_key} has negative variances")
    return mlp


def observation_layout(robot: str, history_length: int) -> str:
    """The signature of a policy's inputs and outputs, stored as __meta__["layout"]: both
    robots map 6 x 45 = 270 observations to 12 actions, so only this tells a biped policy from
    an Aliengo one (joint order, default pose and command meaning differ)."""
    from envs.legged import PROPRIO_SIZE

    return (f"{robot}: {history_length} x {PROPRIO_SIZE} proprioceptive frames "
            f"(envs/legged.py proprio_frame) -> {ACTIONS[robot]} joint targets")


def check_layout(policy: MLPFile, path: str) -> None:
    """A file with a layout signature: it must be its robot's, and the network's sizes its
    sizes. A file without one (written before the signature) is checked by its readers
    against the env its robot names, by size."""
    layout, robot = policy.meta.get("layout"), policy.meta["robot"]
    if layout is None:
        return
    history = policy.meta.get("history_length")
    if isinstance(history, bool) or not isinstance(history, int) or history < 1:
        raise PolicyFileError(f"{path}: __meta__ history_length must be a positive integer, "
                              f"got {history!r}")
    if layout != observation_layout(robot, history):
        owners = [other for other in ACTIONS if layout == observation_layout(other, history)]
        whose = f"the {owners[0]}'s" if owners else f"unknown ({layout!r})"
        raise PolicyFileError(f"{path}: __meta__ names robot {robot!r}, but its observation "
                              f"layout is {whose}; not read")
    from envs.legged import PROPRIO_SIZE

    if (policy.input_size, policy.output_size) != (history * PROPRIO_SIZE, ACTIONS[robot]):
        raise PolicyFileError(f"{path}: the network maps {policy.input_size} inputs to "
                              f"{policy.output_size} actions, its layout {layout!r}")


def load_policy(path: str) -> MLPFile:
    """A `policy.npz` written by hinf_ppo_aliengo.py or hinf_ppo_a1_biped.py."""
    policy = _load(path, "actor", "obs_mean", "obs_var", "policy")
    if policy.meta.get("robot") not in ACTIONS:
        raise PolicyFileError(f"{path}: unknown robot {policy.meta.get('robot')!r} in __meta__")
    check_layout(policy, path)
    return policy


def load_attacker(path: str) -> MLPFile:
    """An `attacker.npz` written by attack_disturber.py. Its output is a 3-D force in units of
    meta["max_force"] (norm clipped to 1), world frame, from the privileged observation."""
    attacker = _load(path, "disturber", "privileged_mean", "privileged_var", "attacker")
    if "max_force" not in attacker.meta or "robot" not in attacker.meta:
        raise PolicyFileError(f"{path}: __meta__ lacks max_force or robot")
    max_force = attacker.meta["max_force"]
    if (isinstance(max_force, bool) or not isinstance(max_force, (int, float))
            or not 0 < max_force < math.inf):
        raise PolicyFileError(f"{path}: __meta__ max_force must be a positive number of "
                              f"newtons, got {max_force!r}")
    return attacker


def attacker_force(attacker: MLPFile, privileged_obs, rng=None):
    """(..., 3) N: the attacker's mean force (or a sample, given rng), clipped to max_force."""
    out = attacker.mean(privileged_obs) if rng is None else attacker.sample(privileged_obs, rng)
    norm = jnp.linalg.norm(out, axis=-1, keepdims=True)
    return out * jnp.minimum(1.0, 1.0 / jnp.maximum(norm, 1e-9)) * attacker.meta["max_force"]


def save_attacker(path: str, disturber_params: dict, privileged_mean, privileged_var,
                  meta: dict) -> None:
    """Write an attacker file from flax disturber params ({'params': {...}}) and its
    normaliser; meta must hold robot, max_force (N) and the policy it attacks."""
    arrays = {}
    for key_path, leaf in jax.tree_util.tree_flatten_with_path(jax.device_get(disturber_params))[0]:
        arrays["disturber" + jax.tree_util.keystr(key_path)] = np.asarray(leaf)
    arrays["privileged_mean"] = np.asarray(privileged_mean)
    arrays["privileged_var"] = np.asarray(privileged_var)
    import run_utils  # the training scripts' atomic, per-process temporary write

    run_utils.write_npz(path, arrays, meta)
