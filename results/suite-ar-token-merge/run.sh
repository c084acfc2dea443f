#!/usr/bin/env bash
# Reproduces results/suite-ar-token-merge (README.md there): the AR target with 2x2 merged image
# tokens (--token-merge 2: 16 image tokens instead of 64): its step time beside the default, then
# on one task at run K's step count (results/fitting-single-task), closed loop on init states
# 25-49 (in no demo). The suite run that followed (S2, 64 tokens) is in results/suite-ar-spatial.
# Needs: .venv-sim (python/wasd-sim/install.sh + the wasd wheel, scripts/test-eval-smoke.sh),
# .venv-train (python/wasd-train[test]) and the 200 demos of
#   WASD_DEMOS=20 scripts/train-libero.sh libero_spatial  (its step 1 alone: wasd_sim.collect ...
#   --tasks 0-9 --episodes 20 --max-attempts 60 --noise 0.2 --init-states 0-44 --seed 0)
# Outputs go to data/exp-merge/ (not committed). Wall clock on the 2-core VM: ~25 min.
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT=data/exp-merge
DEMOS=${DEMOS:-data/libero/libero_spatial}
TASK_FILE=$DEMOS/pick_up_the_black_bowl_from_table_center_and_place_it_on_the_plate_demo.hdf5
HERE=results/suite-ar-token-merge
SUITE=libero_spatial
source results/closed-loop-lib.sh
mkdir -p $OUT
# 1. step time, side by side in one invocation (100 steps each, 2 threads, nothing else running)
for v in "default:" "merge2:--token-merge 2" "merge2-4layers:--token-merge 2 --layers 4"; do
  name=${v%%:*}; args=${v#*:}
  # shellcheck disable=SC2086
  .venv-train/bin/python -m wasd_train.pipeline --demos $TASK_FILE --out $OUT/speed-$name --ar-only \
    --max-steps 100 --budget-minutes 30 --threads 2 $args > $OUT/speed-$name.log
  .venv-train/bin/python -c "import json,sys; h=json.load(open(sys.argv[1]))['history']; a,b=h[1],h[-1]; \
print(f'$name: {(b[\"t\"]-a[\"t\"])/(b[\"step\"]-a[\"step\"]):.3f} s/step (steps {a[\"step\"]}-{b[\"step\"]})')" \
    $OUT/speed-$name/ar_target/training_log.json
done | tee $HERE/step-time.txt
.venv-train/bin/python $HERE/decoder_rows_bf16.py | tee $HERE/decoder-rows-bf16.txt
# 2. T1: one task (task 2, as results/fitting-single-task K), merged tokens, K's step count
.venv-train/bin/python -m wasd_train.pipeline --demos $TASK_FILE --out $OUT/T1-task2-merge2 --ar-only \
  --token-merge 2 --max-steps 2742 --budget-minutes 60 --threads 2 > $OUT/T1-train.log
ar_policy_toml "T1 task 2 AR, 2x2 merged image tokens" > $OUT/T1-task2-merge2/policy.toml
for i in 0 1; do  # init states 25-49: in no demo (the demos used 0-19)
  .venv-sim/bin/python -m wasd_eval.run --suites libero_spatial --tasks 2 --episodes 25-49 --shard $i/2 \
    --configs $OUT/T1-task2-merge2/policy.toml --out $OUT/T1-closed-loop-$i.jsonl --no-progress &
done; wait
cat $OUT/T1-closed-loop-0.jsonl $OUT/T1-closed-loop-1.jsonl > $HERE/T1-closed-loop.jsonl
D=results/fitting-single-task/diagnostics.py
.venv-train/bin/python $D metrics $OUT/T1-task2-merge2/ar_target > $HERE/T1-metrics.txt
.venv-sim/bin/python $D closed-loop $HERE/T1-closed-loop.jsonl >> $HERE/T1-metrics.txt
# T1 vs K on the same unseen init states 25-49: Fisher's exact test (two-sided)
.venv-sim/bin/python results/fitting-single-task/diagnostics.py fisher $HERE/T1-closed-loop.jsonl \
  results/fitting-single-task/K-task2-tokennoise60-56min/closed-loop.jsonl 25-49 > $HERE/T1-vs-K-fisher.txt
