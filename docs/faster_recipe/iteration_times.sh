#!/bin/bash
# Issue 32 item 4: seconds per iteration at the cpu recipe under the knobs that cut the update
# (docs/faster_recipe/README.md), for plain PPO (no argument or `plain`) or the default `ours`
# (`ours`: its update also trains V_cost and the disturber). Each run: 15 iterations, one after
# the other; iteration_times.json (plain) or iteration_times_ours.json keeps the median of 4-15.
# A second argument K > 1 runs round K, the settings in reverse order (a drift of the machine's
# speed then shows as disagreement between rounds), into iteration_times[_ours]_rK.json.
cd "$(dirname "$0")/../.." && . .venv/bin/activate
case ${1:-plain} in
  plain) flags=(--disturber none --no-hinf-loss); suffix="" ;;
  ours) flags=(); suffix="_ours" ;;
  *) echo "usage: $0 [plain|ours] [round]" >&2; exit 2 ;;
esac
round=${2:-1}
[ "$round" -gt 1 ] && suffix="${suffix}_r${round}"
mkdir -p runs
configs=()
run() { # name, extra flags
  python hinf_ppo_aliengo.py "${flags[@]}" --num-envs 512 --rollout-length 24 --iterations 15 --terrain flat --final-action-std 0.2 --action-std-schedule 250 350 --seed 1 --save-every 1000 --run-name "time${suffix}__$1" "${@:2}" > "runs/time${suffix}__$1.log" 2>&1
  configs+=("$1")
  echo "done $1 $(date)"
}
setting_flags() { # a setting's flags on top of the recipe
  case $1 in
    base) ;;
    epochs3) echo --update-epochs 3 ;;
    minibatches2) echo --num-minibatches 2 ;;
    width256) echo --actor-hidden 256 128 64 --critic-hidden 256 128 64 ;;
    epochs3_mb2) echo --update-epochs 3 --num-minibatches 2 ;;
  esac
}
order=(base epochs3 minibatches2 width256 epochs3_mb2)
if [ "$round" -gt 1 ]; then  # the reverse order
  for ((i = ${#order[@]} - 1; i >= 0; i--)); do reversed+=("${order[i]}"); done
  order=("${reversed[@]}")
fi
for name in "${order[@]}"; do
  run "$name" $(setting_flags "$name")
done
python - "$suffix" "${configs[@]}" <<'EOF'
import json, sys
import numpy as np
suffix, names = sys.argv[1], sys.argv[2:]
rows = []
for name in names:
    with open(f"runs/time{suffix}__{name}/metrics.jsonl") as f:
        seconds = [json.loads(line)["charts/iteration_s"] for line in f]
    late = np.asarray(seconds[3:15])  # iterations 4-15: past the compile and the first warm-ups
    rows.append({"config": name, "first_iteration_s": seconds[0], "median_s": float(np.median(late)),
                 "min_s": float(late.min()), "max_s": float(late.max()), "n": int(late.size)})
base = next(row for row in rows if row["config"] == "base")
for row in rows:
    row["ratio"] = row["median_s"] / base["median_s"]
with open(f"docs/faster_recipe/iteration_times{suffix}.json", "w") as f:
    json.dump(rows, f, indent=1)
for row in rows:
    print(f"{row['config']}: median {row['median_s']:.2f} s ({row['min_s']:.2f}-{row['max_s']:.2f}), ratio {row['ratio']:.2f}")
EOF
