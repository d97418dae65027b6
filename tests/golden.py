"""Same seed, same metrics, across refactors: the logs of four short runs, recorded once and
compared by the end-to-end tests (test_hinf_ppo.py, test_hinf_ppo_variants.py,
test_hinf_ppo_a1_biped.py, test_attack_disturber.py), which train these configurations anyway;
the two resume tests compare their resumed runs with the records instead of training an
uninterrupted run too (tests/helpers.py). Records are made with the suite's XLA flags
(tests/__init__.py), as `python -m tests.golden` imports that first.

A change that is meant to alter the numbers (a new loss term, another RNG split) re-records
them, on this machine kind and with requirements.txt's versions:

    python -m tests.golden --write     # runs the four configurations (about 5 min on 2 cores)

The record holds every logged metric except the wall-clock ones.

The numbers are the host's as well as the code's: XLA compiles for the CPU it runs on (its
vector instructions, and Eigen's matmul blocking by cache size), and float32 round-off then
grows through contacts and training. On 2026-12-17 a host without AVX-512 ran the unchanged
biped 5e-5 apart from the record and the 30-iteration attack 5% apart at its first iteration.
So records are kept per host fingerprint (`host_fingerprint`), and a test compares with the
record of its own host. A host without one compares with the record of unknown origin (the
one CI matched before fingerprints), where that holds the run, and otherwise skips the
comparison with a warning saying how to record one. `--write` replaces this host's record and
drops the re-recorded runs from every other host's record unless `--keep-other-hosts` (for a
re-record that changes no numbers, such as a new host's first).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import platform
import sys
import tempfile
import warnings

GOLDEN_PATH = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data",
                           "golden_metrics.json")
TIMING_KEYS = {"charts/steps_per_s", "charts/iteration_s"}  # wall clock: not compared


def comparable(log: list[dict]) -> list[dict]:
    return [{k: v for k, v in record.items() if k not in TIMING_KEYS} for record in log]


def read_log(run_name: str) -> list[dict]:
    with open(os.path.join("runs", run_name, "metrics.jsonl")) as f:
        return [json.loads(line) for line in f]


def host_fingerprint() -> str:
    """What decides this host's float32 results: its instruction-set extensions, cache size,
    core count and architecture (a short hash of them)."""
    flags, cache = [], ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() == "flags" and not flags:
                    flags = sorted(x for x in value.split()
                                   if x.startswith(("avx", "sse", "fma", "f16c", "amx", "bmi")))
                elif key.strip() == "cache size" and not cache:
                    cache = value.strip()
    except OSError:  # not Linux
        flags = [platform.processor()]
    text = json.dumps([platform.machine(), os.cpu_count(), cache, flags])
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def read_records() -> list[dict]:
    """[{"host": fingerprint or None (unknown origin), "recorded_at_commit", "runs"}, ...]"""
    with open(GOLDEN_PATH) as f:
        return json.load(f)["records"]


def load(name: str) -> list[dict] | None:
    """This host's record of run `name`, else the unknown host's, else None."""
    records = {r["host"]: r["runs"] for r in read_records()}
    for host in (host_fingerprint(), None):
        if name in records.get(host, {}):
            return records[host][name]
    return None


def assert_matches(name: str, log: list[dict], rel: float = 1e-5, abs_: float = 1e-7):
    """log (the metrics.jsonl records of a fresh run) equals the recorded run `name`, key for
    key, to float32 round-off (XLA may fuse a reordered program differently)."""
    expected, got = load(name), comparable(log)
    if expected is None:
        warnings.warn(f"no golden record of {name} for this host ({host_fingerprint()}): "
                      "`python -m tests.golden --write` records one")
        return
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


def write(runs: dict, commit: str, keep_other_hosts: bool) -> list[dict]:
    """The records with this host's replaced by `runs`; the other hosts' lose these runs
    (recorded before a change of the numbers) unless keep_other_hosts."""
    host = host_fingerprint()
    records = read_records() if os.path.exists(GOLDEN_PATH) else []
    kept = []
    for record in records:
        if record["host"] == host:
            continue
        if not keep_other_hosts:
            record = {**record, "runs": {k: v for k, v in record["runs"].items() if k not in runs}}
        if record["runs"]:
            kept.append(record)
    return kept + [{"host": host, "recorded_at_commit": commit, "runs": runs}]


if __name__ == "__main__":
    if sys.argv[1:] not in (["--write"], ["--write", "--keep-other-hosts"]):
        sys.exit("usage: python -m tests.golden --write [--keep-other-hosts]")
    import subprocess

    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    runs = record()
    records = write(runs, commit, keep_other_hosts="--keep-other-hosts" in sys.argv)
    os.makedirs(os.path.dirname(GOLDEN_PATH), exist_ok=True)
    with open(GOLDEN_PATH, "w") as f:
        json.dump({"records": records}, f, indent=1)
    print(f"wrote {GOLDEN_PATH} for host {host_fingerprint()}: "
          + ", ".join(f"{k} ({len(v)} records)" for k, v in runs.items()))
