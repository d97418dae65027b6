"""Reading the networks the training scripts write, without their code: policy files
(`policy.npz`, the actor and its observation normaliser) and attacker files (`attacker.npz`,
a disturber trained by attack_disturber.py and its privileged-observation normaliser).

Both are plain `.npz` archives (loaded with allow_pickle=False) holding an ELU MLP's Dense
layers under flax's names (`...['Dense_0']['kernel']`, ...), the normaliser's mean and
variance, and a JSON `__meta__` entry. The forward pass here is a few lines of jnp (NumPy
works too), so evaluation, attacks and export need no flax module definitions.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re

import jax
import jax.numpy as jnp
import numpy as np

NORMALISER_CLIP = 10.0  # the scripts' RunningStats.normalise clip
_DENSE = re.compile(r"\['Dense_(\d+)'\]\['(kernel|bias)'\]$")


class PolicyFileError(Exception):
    """A missing, corrupt or mismatched policy/attacker file: the message says which and why."""


@dataclasses.dataclass(frozen=True)
class MLPFile:
    """An MLP read from a file: layers [(kernel (in, out), bias (out,)), ...], ELU between."""

    layers: tuple
    log_std: np.ndarray  # (out,) the Gaussian's state-independent log std
    obs_mean: np.ndarray  # (in,) normaliser
    obs_var: np.ndarray  # (in,)
    meta: dict

    @property
    def input_size(self) -> int:
        return self.layers[0][0].shape[0]

    @property
    def output_size(self) -> int:
        return self.layers[-1][0].shape[1]

    def mean(self, obs, xp=jnp):
        """Deterministic output (the Gaussian's mean) for raw observations (..., in); xp is
        jax.numpy or numpy."""
        x = xp.clip((obs - self.obs_mean) / xp.sqrt(self.obs_var + 1e-8),
                    -NORMALISER_CLIP, NORMALISER_CLIP)
        for i, (kernel, bias) in enumerate(self.layers):
            x = x @ kernel + bias
            if i < len(self.layers) - 1:
                x = xp.where(x > 0, x, xp.expm1(xp.minimum(x, 0.0)))  # ELU
        return x

    def sample(self, obs, rng: jax.Array):
        """A draw from the Gaussian (jnp only)."""
        mean = self.mean(obs)
        return mean + jnp.exp(self.log_std) * jax.random.normal(rng, mean.shape)


def _read(path: str, what: str) -> dict:
    if not os.path.isfile(path):
        raise PolicyFileError(f"no {what} file at {path}")
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except Exception:
        raise PolicyFileError(f"{path} is not a {what} file (not a readable .npz)") from None


def _mlp(arrays: dict, prefix: str, path: str, what: str) -> tuple:
    found = {}
    for key, value in arrays.items():
        match = _DENSE.search(key)
        if key.startswith(prefix) and match:
            found.setdefault(int(match.group(1)), {})[match.group(2)] = value.astype(np.float32)
    if not found or sorted(found) != list(range(len(found))):
        raise PolicyFileError(f"{path} has no complete {what} network ({prefix!r} layers)")
    layers = tuple((found[i]["kernel"], found[i]["bias"]) for i in range(len(found)))
    for (k0, _), (k1, _) in zip(layers, layers[1:]):
        if k0.shape[1] != k1.shape[0]:
            raise PolicyFileError(f"{path}: layer sizes of the {what} network do not chain")
    return layers


def _load(path: str, prefix: str, mean_key: str, var_key: str, what: str) -> MLPFile:
    arrays = _read(path, what)
    if "__meta__" not in arrays:
        raise PolicyFileError(f"{path} is not a {what} file (no __meta__ entry)")
    meta = json.loads(str(arrays["__meta__"]))
    layers = _mlp(arrays, prefix, path, what)
    log_std_key = f"{prefix}['params']['log_std']"
    if mean_key not in arrays or var_key not in arrays or log_std_key not in arrays:
        raise PolicyFileError(f"{path} is not a {what} file (normaliser or log std missing)")
    mlp = MLPFile(layers, arrays[log_std_key].astype(np.float32),
                  arrays[mean_key].astype(np.float32), arrays[var_key].astype(np.float32), meta)
    if mlp.obs_mean.shape != (mlp.input_size,):
        raise PolicyFileError(f"{path}: normaliser size {mlp.obs_mean.shape} does not match "
                              f"the network's input {mlp.input_size}")
    return mlp


def load_policy(path: str) -> MLPFile:
    """A `policy.npz` written by hinf_ppo_aliengo.py or hinf_ppo_a1_biped.py."""
    policy = _load(path, "actor", "obs_mean", "obs_var", "policy")
    if policy.meta.get("robot") not in ("aliengo", "a1_biped"):
        raise PolicyFileError(f"{path}: unknown robot {policy.meta.get('robot')!r} in __meta__")
    return policy


def load_attacker(path: str) -> MLPFile:
    """An `attacker.npz` written by attack_disturber.py. Its output is a 3-D force in units of
    meta["max_force"] (norm clipped to 1), world frame, from the privileged observation."""
    attacker = _load(path, "disturber", "privileged_mean", "privileged_var", "attacker")
    if "max_force" not in attacker.meta or "robot" not in attacker.meta:
        raise PolicyFileError(f"{path}: __meta__ lacks max_force or robot")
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
    arrays["__meta__"] = np.array(json.dumps(meta))
    tmp = path + ".tmp.npz"
    np.savez(tmp, **arrays)
    os.replace(tmp, path)
