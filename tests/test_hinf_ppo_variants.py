"""hinf_ppo_aliengo.py in the paper's four training settings. What a variant changes (who
pushes, and whether lambda and V_cost move) is checked on the physics-free WalkEnv, where
each variant compiles in seconds; the Aliengo env end to end: `ours` on the flat floor
(resume, determinism: test_hinf_ppo.py) and `ours` on the curriculum map here (a file of its
own so that the suite's two processes share the end-to-end runs)."""

import jax
import numpy as np
import pytest

import hinf_ppo_aliengo as hp
from tests import golden
from tests.helpers import fresh_main
from tests.test_hinf_ppo import (VARIANT_FLAGS, check_variant_run, tiny,  # noqa: F401
                                 walk_training, workdir)


@pytest.mark.parametrize("variant", list(hp.VARIANTS))
def test_each_variant_pushes_and_moves_lambda_as_the_paper_says(variant):
    """Two iterations: the learned disturber pushes from the start and learns; the force
    curriculum's bound is 0 N in the first iteration and 50 N (100 N x 1 / 2) in the second;
    lambda takes its dual step only with the H-infinity loss, and V_cost is trained only where
    the H-infinity term or the learned disturber uses it."""
    args = hp.validate(hp.Args(variant=variant, iterations=2, num_envs=16, rollout_length=4,
                               num_minibatches=2, update_epochs=2, actor_hidden=(8,),
                               critic_hidden=(8,), velocity_estimator=False, num_devices=1,
                               run_name="variant"))
    disturber, hinf = hp.VARIANTS[variant]
    assert (args.disturber, args.hinf_loss) == (disturber, hinf)
    batched, networks, optimisers, ts, _ = walk_training(args)
    disturber_start = jax.device_get(ts.disturber_params)
    step = jax.jit(lambda ts: hp.train_step(args, batched, networks, optimisers, ts))
    log = []
    for _ in range(2):
        ts, metrics = step(ts)
        log.append({k: float(v) for k, v in jax.device_get(metrics).items()})

    forces = [r["hinf/force_N"] for r in log]
    disturber_moved = any(np.any(a != b) for a, b in zip(
        jax.tree.leaves(disturber_start), jax.tree.leaves(jax.device_get(ts.disturber_params))))
    if disturber == "curriculum":
        assert forces[0] == 0.0 and 0.0 < forces[1] <= 50.0, forces
        assert not disturber_moved and "hinf/push_N" not in log[-1]
    else:
        assert all(f > 1.0 for f in forces), forces
        assert disturber_moved and "hinf/push_N" in log[-1]
    lambdas = [r["hinf/lambda"] for r in log]
    assert (lambdas[-1] != 1.0) == hinf, lambdas
    assert ("losses/cost_value_loss" in log[-1]) == (hinf or disturber == "learned")


def test_ours_on_the_curriculum_map_trains_and_checkpoints(workdir):  # noqa: F811
    name = "ours-on-the-map"
    fresh_main(hp.main, tiny(name, **VARIANT_FLAGS[name]))
    check_variant_run(name)
    # as when recorded (tests/golden.py): refactors keep the numbers
    golden.assert_matches("aliengo_ours_map", golden.read_log(name))
