#!/bin/bash
# Issue 32 item 4: seconds per iteration of plain PPO at the cpu recipe under the knobs that cut
# the update (docs/faster_recipe/README.md). Each run: 15 iterations; the median of 4-15 is kept.
cd "$(dirname "$0")/../.." && . .venv/bin/activate
mkdir -p runs
run() { # name, extra flags
  python hinf_ppo_aliengo.py --disturber none --no-hinf-loss --num-envs 512 --rollout-length 24 --iterations 15 --terrain flat --final-action-std 0.2 --action-std-schedule 250 350 --seed 1 --save-every 1000 --run-name time__$1 "${@:2}" > runs/time__$1.log 2>&1
  echo "done $1 $(date)"
}
run base
run epochs3 --update-epochs 3
run minibatches2 --num-minibatches 2
run width256 --actor-hidden 256 128 64 --critic-hidden 256 128 64
run epochs3_mb2 --update-epochs 3 --num-minibatches 2
