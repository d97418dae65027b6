"""Offline experiment: does a velocity estimator without the command read the speed better?

Trajectories of docs/walking_cpu/policy.npz (256 envs x 10 s at random training commands, and
32 x 10 s at 1.0 m/s; Table 3 randomisation on; the first second and steps after a fall left
out). Two estimators of the training script's shape (ELU MLP 256, 128 on the policy's
normalised observation), with and without each frame's command entries, are fit by MSE on 192
of the 256 envs (3000 Adam steps, batch 2048), and tested on the other 64 and on the 1.0 m/s
episodes. Writes offline_estimator.json beside this file (about 4 min on the 2-core CPU).

    python docs/walking_cpu/offline_estimator.py
"""
import json
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(os.path.dirname(HERE)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(HERE)), "tools"))
import jax, jax.numpy as jnp, numpy as np, optax
from envs import AliengoConfig, AliengoEnv, legged
from envs.policy import load_policy
from estimator_check import trajectories
import hinf_ppo_aliengo as hp

policy = load_policy(os.path.join(HERE, "policy.npz"))


def collect(env, n, steps, seed):
    x, v, f = trajectories(policy, env, n, steps, seed)
    return x[:, 50:], v[:, 50:], ~f[:, 50:]  # skip the first second


rand = AliengoEnv(AliengoConfig(terrain="flat"))
fixed = AliengoEnv(AliengoConfig(terrain="flat", fixed_command=(1.0, 0.0, 0.0)))
x, v, keep = collect(rand, 256, 500, 0)
xt, vt, kt = collect(fixed, 32, 500, 1)
train = slice(0, 192); test = slice(192, 256)
mask = legged.command_mask(x.shape[-1])

def fit(use_mask):
    m = mask if use_mask else np.ones_like(mask)
    X = (x[train][keep[train]] * m).astype(np.float32); Y = v[train][keep[train]].astype(np.float32)
    net = hp.MLP((256, 128), 3)
    params = net.init(jax.random.PRNGKey(0), X[:1])
    opt = optax.adam(1e-3); st = opt.init(params)
    @jax.jit
    def step(params, st, xb, yb):
        def mse(p):
            return jnp.mean(jnp.sum((net.apply(p, xb) - yb) ** 2, -1))
        loss, g = jax.value_and_grad(mse)(params)
        u, st = opt.update(g, st, params)
        return optax.apply_updates(params, u), st, loss
    rng = np.random.default_rng(0)
    for i in range(3000):
        idx = rng.integers(0, len(X), 2048)
        params, st, loss = step(params, st, X[idx], Y[idx])
    out = {}
    tests = {"test_random_commands": (x[test], v[test], keep[test]), "command_1.0": (xt, vt, kt)}
    for name, (xs, vs, ks) in tests.items():
        e = np.asarray(net.apply(params, (xs[ks] * m).astype(np.float32))); t = vs[ks]
        out[name] = {"true_vx": float(t[:, 0].mean()), "est_vx": float(e[:, 0].mean()),
                     "rms": np.sqrt(((e - t) ** 2).mean(0)).round(3).tolist(),
                     "vx_slope": float(np.polyfit(t[:, 0], e[:, 0], 1)[0]),
                     "vx_corr": float(np.corrcoef(t[:, 0], e[:, 0])[0, 1])}
    return out

result = {"samples_train": int(keep[train].sum()), "with_command": fit(False),
          "without_command": fit(True)}
print(json.dumps(result, indent=1))
with open(os.path.join(HERE, "offline_estimator.json"), "w") as f:
    json.dump(result, f, indent=1)
