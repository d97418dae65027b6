"""One-off: split the first robustness run's evaluations (six policies of two variants per
file, eval/{condition}/metrics.json.gz, written by the code of 33ea544) into the layout
reproduce.py robustness uses since 2026-12-25, one evaluation per variant
(eval/{variant}/{condition}/metrics.json.gz), so that a later invocation counts them as done.

The split is exact: evaluate.py runs each policy on its own (one jitted rollout per policy,
the same episode keys for all), so a policy's episodes do not depend on the other policies
of its file. Run from the repository root: python docs/seeds_cpu/robustness/split_by_variant.py
"""

import gzip
import json
import os

EVAL = os.path.join(os.path.dirname(os.path.abspath(__file__)), "eval")
CONDITIONS = ("sudden_sweep", "continuous", "attack_eta1_seed1", "attack_eta2_seed1")


def variant_of(label: str) -> str:
    return label.rsplit(".", 1)[0]  # reproduce.policy_labels: VARIANT.K


for condition in CONDITIONS:
    source = os.path.join(EVAL, condition, "metrics.json.gz")
    with gzip.open(source, "rt") as f:
        result = json.load(f)
    variants = list(dict.fromkeys(map(variant_of, result["labels"])))
    for variant in variants:
        keep = [i for i, label in enumerate(result["labels"]) if variant_of(label) == variant]
        part = dict(result)
        part["policies"] = [result["policies"][i] for i in keep]
        part["labels"] = [result["labels"][i] for i in keep]
        if result["attackers"]:
            part["attackers"] = [result["attackers"][i] for i in keep]
        part["runs"] = [run for run in result["runs"] if variant_of(run["label"]) == variant]
        out = os.path.join(EVAL, variant, condition)
        os.makedirs(out, exist_ok=True)
        with open(os.path.join(out, "metrics.json.gz"), "wb") as raw, \
                gzip.GzipFile(fileobj=raw, mode="wb", compresslevel=9, mtime=0) as g:
            g.write(json.dumps(part, indent=1).encode())
        print(f"{source} -> {out}: {len(part['runs'])} runs of {', '.join(part['labels'])}")
    os.remove(source)
    for leftover in os.listdir(os.path.join(EVAL, condition)):  # sweep.png: robustness.png
        os.remove(os.path.join(EVAL, condition, leftover))     # draws the sweep now
    os.rmdir(os.path.join(EVAL, condition))
