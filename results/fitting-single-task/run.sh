#!/usr/bin/env bash
# Reproduces results/fitting-single-task (README.md there): AR-only fitting runs on ONE
# LIBERO-Spatial task, closed loop on 5 training + 5 unseen init states, open-loop replay.
# Needs: .venv-sim (python/wasd-sim/install.sh + the wasd wheel, scripts/test-eval-smoke.sh) and
# .venv-train (python/wasd-train[test]). Outputs go to data/exp-fit/ (not committed).
# Wall clock on the 2-core VM: ~4 min demos, 28 min per run (A-D ran two at a time, one thread
# each), 42 min for E (two threads, alone), ~4 min closed loop per run.
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT=data/exp-fit
TASK_FILE=pick_up_the_black_bowl_from_table_center_and_place_it_on_the_plate_demo.hdf5
DEMOS=${DEMOS:-data/libero/libero_spatial}   # scripts/train-libero.sh libero_spatial collects them
mkdir -p $OUT
# the 'settle' expert variant's demos of the same task (same seeds and init states)
.venv-sim/bin/python -m wasd_sim.collect --suite libero_spatial --tasks 2 --episodes 20 --max-attempts 30 \
  --noise 0.2 --init-states 0-44 --seed 0 --expert-variant settle --out $OUT/demos-settle
train() {  # name, demos, minutes, threads, extra args
  .venv-train/bin/python -m wasd_train.pipeline --demos "$2" --out $OUT/$1 --budget-minutes "$3" \
    --threads "$4" --ar-only "${@:5}"
}
train A-task2 $DEMOS/$TASK_FILE 28 1 &
train B-task2-conv $DEMOS/$TASK_FILE 28 1 --vision-stem conv; wait   # (B: conv stem before GroupNorm was added)
train C-task2-settle $OUT/demos-settle 28 1 &
train D-task2-convgn $DEMOS/$TASK_FILE 28 1 --vision-stem conv; wait
train E-task2-long $DEMOS/$TASK_FILE 42 2
for X in A-task2 C-task2-settle D-task2-convgn E-task2-long; do
  .venv-sim/bin/python -m wasd_eval.run --suites libero_spatial --tasks 2 --episodes 0-4,45-49 \
    --configs results/fitting-single-task/$X/policy.toml --out $OUT/$X-closed-loop.jsonl --no-progress
done
.venv-sim/bin/python -m wasd_eval.replay --config results/fitting-single-task/A-task2/policy.toml \
  --demos $DEMOS/$TASK_FILE --per-file 0 --out $OUT/A-replay.json --plot $OUT/A-replay.png
