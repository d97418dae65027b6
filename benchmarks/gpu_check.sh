#!/usr/bin/env bash
# The GPU check (issue 17), prepared to run unattended in one call of the device tool, inside
# BUDGET_S seconds (default 480, compiles included). In order, each step under its own limit:
#   1. the machine and the packages                              -> $OUT/facts.txt
#   2. env steps/s at NUM_ENVS x ROLLOUT (default 4096 x 100) of the raw env, ours, Brax's PPO
#      and plain PPO, MJX in JAX, one process each (benchmarks/training_throughput.py)
#                                                                -> $OUT/throughput_jax.{md,json}
#   3. the same with --impl warp (env, ours, plain), where warp-lang imports
#                                                                -> $OUT/throughput_warp.{md,json}
#   4. ours (hinf_ppo_aliengo.py, default flags: the paper's size, curriculum terrain) for the
#      seconds left                                              -> $OUT/train_metrics.jsonl
# and everything printed                                         -> $OUT/log.txt
#
# The machines have JAX but not MuJoCo, MJX, Brax or tyro: first, here,
#     bash benchmarks/gpu_packages.sh            # -> .gpu/site.tar.xz (ignored by git)
# then the device tool's run with carry [".gpu"], timeout_s 600 and the command
#     bash benchmarks/gpu_check.sh
# Rehearsal on a CPU, at a tiny size (about 10 minutes on 2 cores):
#     NUM_ENVS=8 ROLLOUT=8 BUDGET_S=900 OUT=/tmp/gpu_check bash benchmarks/gpu_check.sh
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-runs/gpu_check}
NUM_ENVS=${NUM_ENVS:-4096}
ROLLOUT=${ROLLOUT:-100}
BUDGET_S=${BUDGET_S:-480}
START=$(date +%s)
mkdir -p "$OUT"
exec > >(tee -a "$OUT/log.txt") 2>&1
export PYTHONUNBUFFERED=1 TF_CPP_MIN_LOG_LEVEL=3

left() { echo $((BUDGET_S - ($(date +%s) - START))); }
# limit CAP RESERVE: CAP seconds, or fewer, so that RESERVE seconds stay for the later steps
limit() { local l=$(($(left) - $2)); echo $((l < $1 ? l : $1)); }
step() { echo; echo "== $(date -u +%H:%M:%S) | $(($(date +%s) - START)) s in | $*"; }

step "1. packages and machine"
if [ -f .gpu/site.tar.xz ]; then
    tar -xJf .gpu/site.tar.xz -C /tmp && export PYTHONPATH="/tmp/gpu_site:$PWD"
else
    echo "no .gpu/site.tar.xz (bash benchmarks/gpu_packages.sh): using the installed packages"
    export PYTHONPATH="$PWD"
fi
{
    echo "date: $(date -u +%FT%TZ)"
    echo "commit: $(git rev-parse HEAD 2>/dev/null || echo "unknown (no .git here)")"
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>&1 \
        || echo "no nvidia-smi"
    nproc | sed 's/^/CPU cores: /'
    python3 - <<'EOF'
import importlib.metadata as md
import sys
print("python:", sys.version.split()[0])
for name in ("jax", "jaxlib", "jax-cuda12-plugin", "jax-cuda13-plugin", "flax", "optax",
             "numpy", "mujoco", "mujoco-mjx", "brax", "tyro", "warp-lang"):
    try:
        print(f"{name}: {md.version(name)}")
    except md.PackageNotFoundError:
        print(f"{name}: not installed")
import jax
print("jax devices:", jax.devices())
EOF
} 2>&1 | tee "$OUT/facts.txt"

COMMON=(--num-envs "$NUM_ENVS" --rollout-length "$ROLLOUT" --iterations 2 --repeats 1
        --keep-going)
step "2. throughput, MJX in JAX: env, ours, brax, plain"
timeout -k 10 "$(limit 270 150)" python3 benchmarks/training_throughput.py "${COMMON[@]}" \
    --kinds env ours brax plain --child-timeout-s 150 \
    --markdown "$OUT/throughput_jax.md" --json "$OUT/throughput_jax.json" \
    || echo "step 2 ended with exit code $?"

step "3. throughput, MuJoCo Warp: env, ours, plain"
if python3 -c "import warp" 2>/dev/null; then
    timeout -k 10 "$(limit 150 100)" python3 benchmarks/training_throughput.py "${COMMON[@]}" \
        --impl warp --kinds env ours plain --child-timeout-s 100 \
        --markdown "$OUT/throughput_warp.md" --json "$OUT/throughput_warp.json" \
        || echo "step 3 ended with exit code $?"
else
    echo "warp-lang does not import here: --impl warp not measured"
fi

step "4. ours at ${NUM_ENVS} x ${ROLLOUT}, default flags, for the time left"
TRAIN_S=$(limit 100000 15)
RUN="gpu_check_ours_$START"
if ((TRAIN_S > 30)); then
    timeout -k 10 "$TRAIN_S" python3 hinf_ppo_aliengo.py --num-envs "$NUM_ENVS" \
        --rollout-length "$ROLLOUT" --seed 1 --run-name "$RUN" --save-every 5000 \
        || echo "step 4 ended with exit code $? (124: stopped at its time limit, as planned)"
    cp "runs/$RUN/metrics.jsonl" "$OUT/train_metrics.jsonl" 2>/dev/null \
        || echo "no metrics.jsonl was written"
else
    echo "only ${TRAIN_S} s left: not started"
fi
step "done"
