"""What the H-infinity term tells the actor: rollouts of a training checkpoint of
hinf_ppo_aliengo.py (its policy, disturber, critics, eta and the env state it stopped at,
stepped on as training would, without updating anything), and the per-step constraint term
h_t = eta ||d_t|| - C_t + V_cost(s_t) - V_cost(s_t+1) taken apart: its fall steps against the
rest, and the rest into eta ||d_t|| and the cost's temporal difference -C_t + V_cost(s_t) -
V_cost(s_t+1). Also the reward's GAE advantage, which the actor's PPO term sees, for scale,
and the term --hinf-gae-lambda would give the actor instead (--compare-gae-lambda). Writes
JSON to --out (about 4 min on the 2-core CPU at 512 envs).

    python docs/reproduce_cpu/analysis/h_decomposition.py \\
        runs/reproduce_cpu__aliengo__ours/checkpoint.npz --out h_decomposition.json
"""
import dataclasses
import json
import os
import sys

import tyro

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
sys.path.insert(0, ROOT)


@dataclasses.dataclass
class Args:
    checkpoint: tyro.conf.Positional[str]
    """a checkpoint.npz of hinf_ppo_aliengo.py (runs/NAME/checkpoint.npz)"""
    rollouts: int = 6
    """rollouts of the run's num_envs x rollout_length steps each"""
    out: str = ""
    """JSON file to write (default: print only)"""
    compare_gae_lambda: float = 0.95
    """also the actor's term of --hinf-gae-lambda at this value (hinf_term_gae) on the same
    rollouts, beside the per-step h_t"""


def main(cli: Args) -> dict:
    import jax
    import numpy as np

    import hinf_ppo_aliengo as H
    import run_utils

    if not os.path.isfile(cli.checkpoint):
        raise SystemExit(f"error: no checkpoint at {cli.checkpoint}")
    args = H.validate(run_utils.resumed_args(H.Args(resume=cli.checkpoint), H.Args,
                                             H.RESUME_CHANGEABLE))
    mesh = run_utils.make_mesh(args.num_devices, args.num_envs, args.impl)
    _, batched_env, networks, optimisers = H.make_training(args)
    state, sharding = H.init_train_state(args, batched_env, networks, optimisers, mesh)
    state = run_utils.to_devices(run_utils.load_checkpoint(cli.checkpoint, state), sharding)

    @jax.jit
    def one_rollout(state):
        state_after, tr, ends = H.rollout(args, batched_env, networks, state)
        advantage, _ = H.gae(tr.reward, tr.value, tr.next_value, tr.done, args.gamma,
                             args.gae_lambda)
        h = H.hinf_term(state.eta, tr.force_norm, tr.cost, tr.cost_value, tr.next_cost_value)
        h_gae = H.hinf_term_gae(state.eta, tr, dataclasses.replace(
            args, hinf_gae_lambda=cli.compare_gae_lambda))
        # the training state moves on (env and rng), the networks stay as they were
        return state_after, {"h": h, "h_gae": h_gae, "eta_d": state.eta * tr.force_norm,
                             "cost_td": -tr.cost + tr.cost_value - tr.next_cost_value,
                             "fell": ends.fell, "advantage": advantage,
                             "push": tr.disturber_sample}  # (T, N, 3) d_t, units of max force

    parts = []
    for _ in range(cli.rollouts):
        state, arrays = one_rollout(state)
        push = np.asarray(arrays.pop("push"))  # (T, N, 3)
        # d_t and d_t-1 (the privileged state s_t+1 holds d_t, s_t holds d_t-1): a rollout's
        # first step has no d_t-1 here and is left out of the fit below
        previous = np.concatenate([np.full_like(push[:1], np.nan), push[:-1]])
        parts.append({k: np.asarray(v).ravel() for k, v in arrays.items()}
                     | {"pushes": np.concatenate([push, previous], -1).reshape(-1, 6)})
    d = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}  # (rollouts T N, ...)
    fall, h, adv = d["fell"] > 0, d["h"], d["advantage"]
    h_norm = H.standardise(h)  # what the actor's surrogate sees (training_batch)
    adv_norm = H.standardise(adv)
    some = bool(fall.any())
    # How much of the cost's temporal difference the disturber's two pushes explain linearly:
    # V_cost(s_t+1) sees d_t, which is drawn independently of the actor's action a_t
    fit = ~fall & np.isfinite(d["pushes"]).all(-1)
    features = np.concatenate([d["pushes"][fit], np.ones((fit.sum(), 1))], -1)
    coef, *_ = np.linalg.lstsq(features, d["cost_td"][fit], rcond=None)
    explained = 1.0 - np.var(d["cost_td"][fit] - features @ coef) / np.var(d["cost_td"][fit])
    result = {
        "checkpoint": cli.checkpoint, "iteration": int(state.iteration), "eta": float(state.eta),
        "lambda": float(state.lagrange_lambda), "transitions": int(h.size),
        "falls": int(fall.sum()),
        "h_mean": float(h.mean()), "h_std": float(h.std()),
        "h_mean_at_falls": float(h[fall].mean()) if some else None,
        "share_of_h_variance_from_fall_steps": float(
            ((h - h.mean())[fall] ** 2).sum() / ((h - h.mean()) ** 2).sum()),
        "normalised_h_mean_at_falls": float(h_norm[fall].mean()) if some else None,
        "no_fall_steps": {"var_h": float(h[~fall].var()),
                          "var_eta_d": float(d["eta_d"][~fall].var()),
                          "var_cost_td": float(d["cost_td"][~fall].var()),
                          "mean_cost_td": float(d["cost_td"][~fall].mean()),
                          "r2_cost_td_on_pushes_d_t_and_d_t_minus_1": float(explained)},
        "advantage_std": float(adv.std()),
        "normalised_advantage_mean_at_falls": float(adv_norm[fall].mean()) if some else None,
        "correlation_h_advantage": float(np.corrcoef(h, adv)[0, 1]),
        "gae_term": {"hinf_gae_lambda": cli.compare_gae_lambda,
                     "mean": float(d["h_gae"].mean()), "std": float(d["h_gae"].std()),
                     "normalised_mean_at_falls":
                         float(H.standardise(d["h_gae"])[fall].mean()) if some else None,
                     "correlation_with_advantage": float(np.corrcoef(d["h_gae"], adv)[0, 1]),
                     "correlation_with_h": float(np.corrcoef(d["h_gae"], h)[0, 1])},
    }
    print(json.dumps(result, indent=1))
    if cli.out:
        with open(cli.out, "w") as f:
            json.dump(result, f, indent=1)
    return result


if __name__ == "__main__":
    main(tyro.cli(Args))
