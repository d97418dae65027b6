"""Redraw fig_gain.png from summary.md's gain table: the attack evaluations behind it (runs/ of
the 2026-12-18 cpu run) were not committed, but the table keeps every point the figure shows.

    python docs/reproduce_cpu/fig_gain_from_summary.py
"""

import os
import re
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", ".."))
import reproduce  # noqa: E402

VARIANT_OF = {name: variant for variant, name in reproduce.ALIENGO_VARIANTS.items()}
ROW = re.compile(r"^\| (?P<policy>[^|]+) \| (?P<bound>\d+) \| (?P<force>[\d.]+) ± "
                 r"(?P<force_ci>[\d.]+) \| (?P<cost>[\d.]+) ± (?P<cost_ci>[\d.]+) \|.*\| "
                 r"(?P<eta>[\d.]+) \|$")


def gain_from_summary(path: str) -> dict:
    gain = {}
    with open(path) as f:
        for line in f:
            match = ROW.match(line.strip())
            if match and match["policy"] in VARIANT_OF:
                gain.setdefault(VARIANT_OF[match["policy"]], []).append({
                    "max_force": int(match["bound"]),
                    "force_N": {"mean": float(match["force"]), "ci95": float(match["force_ci"])},
                    "cost": {"mean": float(match["cost"]), "ci95": float(match["cost_ci"])},
                    "eta": float(match["eta"])})
    return gain


if __name__ == "__main__":
    gain = gain_from_summary(os.path.join(HERE, "summary.md"))
    assert sum(map(len, gain.values())) == 12, "expected 4 policies x 3 attacker bounds"
    print(reproduce.gain_figure(gain, "25, 50, 100 N attackers, flat, cpu budget",
                                os.path.join(HERE, "fig_gain.png")))
