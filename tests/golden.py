"""Same seed, same metrics, across refactors: the logs of four short runs, recorded once and
compared by the end-to-end tests (test_hinf_ppo.py, test_hinf_ppo_variants.py,
test_hinf_ppo_a1_biped.py, test_attack_disturber.py), which train these configurations anyway.

A change that is meant to alter the numbers (a new loss term, another RNG split) re-records
them, on this machine kind and with requirements.txt's versions:

    python -m tests.golden --write     # runs the four configurations (about 5 min on 2 cores)

The record holds every logged metric except the wall-clock ones.
"""

from __future__ import annotations

import json
import math
import os
import sys
import tempfile

GOLDEN_PATH = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data",
                           "golden_metrics.json")
TIMING_KEYS = {"charts/steps_per_s", "charts/iteration_s"}  # wall clock: not compared


def comparable(log: list[dict]) -> list[dict]:
    return [{k: v for k, v in record.items() if k not in TIMING_KEYS} for record in log]


def read_log(run_name: str) -> list[dict]:
    with open(os.path.join("runs", run_name, "metrics.jsonl")) as f:
        return [json.loads(line) for line in f]


def load(name: str) -> list[dict]:
    with open(GOLDEN_PATH) as f:
        return json.load(f)["runs"][name]


def assert_matches(name: str, log: list[dict], rel: float = 1e-5, abs_: float = 1e-7):
    """log (the metrics.jsonl records of a fresh run) equals the recorded run `name`, key for
    key, to float32 round-off (XLA may fuse a reordered program differently)."""
    expected, got = load(name), comparable(log)
    assert len(got) == len(expected), (name, len(got), len(expected))
    for i, (e, g) in enumerate(zip(expected, got)):
        assert set(g) == set(e), (name, i, sorted(set(g) ^ set(e)))
        for key in e:
            a, b = e[key], g[key]
            if a is None or b is None:
                assert a is b, (name, i, key, a, b)
            else:
                assert math.isclose(a, b, rel_tol=rel, abs_tol=abs_), (name, i, key, a, b)


def record() -> dict:
    """Runs the four configurations in a temporary folder and returns their logs."""
    from tests import test_attack_disturber as t_attack
    from tests import test_hinf_ppo as t_ppo
    from tests import test_hinf_ppo_a1_biped as t_biped

    runs = {}
    old = os.getcwd()
    with tempfile.TemporaryDirectory() as tmp:
        os.chdir(tmp)
        try:
            t_ppo.hp.main(t_ppo.tiny("straight", iterations=3, variant="ours"))
            runs["aliengo_ours_flat"] = comparable(read_log("straight"))
            t_ppo.hp.main(t_ppo.tiny("ours-on-the-map", **t_ppo.VARIANT_FLAGS["ours-on-the-map"]))
            runs["aliengo_ours_map"] = comparable(read_log("ours-on-the-map"))
            t_biped.hb.main(t_biped.tiny("biped_straight", iterations=3, variant="ours"))
            runs["biped_ours"] = comparable(read_log("biped_straight"))
            t_attack.write_policy("zero_policy.npz")
            t_attack.ad.main(t_attack.attack_args("attack", "zero_policy.npz"))
            runs["attack_zero_policy"] = comparable(read_log("attack"))
        finally:
            os.chdir(old)
    return runs


if __name__ == "__main__":
    if sys.argv[1:] != ["--write"]:
        sys.exit("usage: python -m tests.golden --write")
    import subprocess

    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    runs = record()
    os.makedirs(os.path.dirname(GOLDEN_PATH), exist_ok=True)
    with open(GOLDEN_PATH, "w") as f:
        json.dump({"recorded_at_commit": commit, "runs": runs}, f, indent=1)
    print(f"wrote {GOLDEN_PATH}: " + ", ".join(f"{k} ({len(v)} records)" for k, v in runs.items()))
