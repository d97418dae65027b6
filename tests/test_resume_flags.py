"""`--resume FILE` continues the checkpoint's run as it was set up, for each script that
resumes: a flag not given keeps the checkpoint's value, a flag given replaces it (where a
resumed run may change it). Before, the command line was parsed against the script's
defaults, so `--resume FILE` alone took the Aliengo's --iterations 5000 and a 500-iteration
run went on past 500 (and overwrote its iteration-500 policy)."""

import dataclasses
import importlib
import json

import numpy as np
import pytest

import run_utils

SCRIPTS = ("hinf_ppo_aliengo", "hinf_ppo_a1_biped", "attack_disturber")


def parsed_for_resume(module, argv) -> object:
    """The arguments the script's main would run with, from its own command-line entry."""
    seen = []
    module_main = module.main
    try:
        module.main = lambda args: seen.append(
            run_utils.resumed_args(args, module.Args, module.RESUME_CHANGEABLE))
        assert module.cli(argv) == 0
    finally:
        module.main = module_main
    return seen[0]


@pytest.mark.parametrize("script", SCRIPTS)
def test_resume_alone_keeps_the_checkpoints_flags_and_a_given_flag_replaces_them(script,
                                                                                 tmp_path):
    module = importlib.import_module(script)
    defaults = module.Args(policy="p.npz") if script == "attack_disturber" else module.Args()
    started = dataclasses.replace(defaults, iterations=7, save_every=3, seed=5, num_envs=8)
    checkpoint = str(tmp_path / "checkpoint.npz")
    np.savez(checkpoint, __args__=np.array(json.dumps(dataclasses.asdict(started))))

    kept = parsed_for_resume(module, ["--resume", checkpoint])
    assert (kept.iterations, kept.save_every, kept.seed, kept.num_envs) == (7, 3, 5, 8)
    assert kept.resume == checkpoint

    longer = parsed_for_resume(module, ["--resume", checkpoint, "--iterations", "9"])
    assert (longer.iterations, longer.save_every) == (9, 3)
    # the script's default, given, is taken too (the paper's 5000 for the Aliengo)
    to_default = parsed_for_resume(module, ["--resume", checkpoint, "--iterations",
                                            str(defaults.iterations)])
    assert to_default.iterations == defaults.iterations != 7


@pytest.mark.parametrize("module_name", SCRIPTS[:2])  # the training scripts
def test_a_checkpoint_keeps_the_name_lam_for_lambda(tmp_path, module_name):
    """TrainState.lam became lagrange_lambda (issue 33); checkpoint files keep ".lam"
    (run_utils.CHECKPOINT_KEYS), so a file written before the rename resumes, and one written
    after it is the same format."""
    import jax.numpy as jnp

    script = importlib.import_module(module_name)
    stats = script.RunningStats.create(2)
    per_env = {field: jnp.zeros(2) for field in script.PER_ENV_FIELDS if field != "env_state"}
    state = script.TrainState(
        params={"actor": {"w": jnp.ones(2)}}, opt_state=(), disturber_params={},
        disturber_opt_state=(), obs_stats=stats, privileged_stats=stats, eta=jnp.float32(1.5),
        lagrange_lambda=jnp.float32(2.5), learning_rate=jnp.float32(1e-3), env_state={},
        iteration=jnp.int32(3), rng=jnp.zeros(2, jnp.uint32), **per_env)
    new = str(tmp_path / "new.npz")
    run_utils.save_checkpoint(new, state, script.Args())
    with np.load(new, allow_pickle=False) as data:
        names = set(data.files)
        assert ".lam" in names and ".lagrange_lambda" not in names
        arrays = {name: data[name] for name in names}
    old = str(tmp_path / "old.npz")  # as written before the rename: the same names
    np.savez(old, **arrays)
    template = state.replace(lagrange_lambda=jnp.float32(0.0), eta=jnp.float32(0.0))
    for path in (new, old):
        loaded = run_utils.load_checkpoint(path, template)
        assert float(loaded.lagrange_lambda) == 2.5 and float(loaded.eta) == 1.5
