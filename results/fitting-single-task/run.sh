#!/usr/bin/env bash
# Reproduces results/fitting-single-task (README.md there): AR-only fitting runs on ONE
# LIBERO-Spatial task, closed loop on 5 training + 5 unseen init states, open-loop replay.
# Needs: .venv-sim (python/wasd-sim/install.sh + the wasd wheel, scripts/test-eval-smoke.sh) and
# .venv-train (python/wasd-train[test]). Outputs go to data/exp-fit/ (not committed).
# Wall clock on the 2-core VM: ~4 min demos, 28 min per run (A-D ran two at a time, one thread
# each), ~4 min closed loop per run.
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT=data/exp-fit
TASK_FILE=pick_up_the_black_bowl_from_table_center_and_place_it_on_the_plate_demo.hdf5
DEMOS=${DEMOS:-data/libero/libero_spatial}   # scripts/train-libero.sh libero_spatial collects them
mkdir -p $OUT
# the 'settle' expert variant's demos of the same task (same seeds and init states)
.venv-sim/bin/python -m wasd_sim.collect --suite libero_spatial --tasks 2 --episodes 20 --max-attempts 30 \
  --noise 0.2 --init-states 0-44 --seed 0 --expert-variant settle --out $OUT/demos-settle
train() {  # name, demos (space-separated paths), minutes, threads, extra args
  # shellcheck disable=SC2086
  .venv-train/bin/python -m wasd_train.pipeline --demos $2 --out $OUT/$1 --budget-minutes "$3" \
    --threads "$4" --ar-only "${@:5}"
}
train A-task2 $DEMOS/$TASK_FILE 28 1 &
train B-task2-conv $DEMOS/$TASK_FILE 28 1 --vision-stem conv; wait   # (B: conv stem before GroupNorm was added)
train C-task2-settle $OUT/demos-settle 28 1 &
train D-task2-convgn $DEMOS/$TASK_FILE 28 1 --vision-stem conv; wait
train F-task2-tokennoise30 $DEMOS/$TASK_FILE 28 1 --input-token-noise 0.3 &
train G-task2-tokennoise60 $DEMOS/$TASK_FILE 28 1 --input-token-noise 0.6; wait
train H-task2-tokennoise80 $DEMOS/$TASK_FILE 28 1 --input-token-noise 0.8   # (ran beside a CI run)
# session 5: noise 0.6 on another task (I, task 0), the 'press' expert (J), twice the budget (K),
# one DAgger round with the labeler expert (L: G's rollouts on init states 5-14, then L's own rollouts
# on 15-24, which are also its closed-loop episodes there: --beta 0 executes only the policy)
TASK0_FILE=pick_up_the_black_bowl_between_the_plate_and_the_ramekin_and_place_it_on_the_plate_demo.hdf5
.venv-sim/bin/python -m wasd_sim.collect --suite libero_spatial --tasks 2 --episodes 20 --max-attempts 30 \
  --noise 0.2 --init-states 0-44 --seed 0 --expert-variant press --out $OUT/demos-press
train I-task0-tokennoise60 $DEMOS/$TASK0_FILE 28 1 --input-token-noise 0.6 &
train J-task2-press-tokennoise60 $OUT/demos-press 28 1 --input-token-noise 0.6; wait
train K-task2-tokennoise60-56min $DEMOS/$TASK_FILE 56 1 --input-token-noise 0.6 &
.venv-sim/bin/python -m wasd_eval.dagger --config results/fitting-single-task/G-task2-tokennoise60/policy.toml \
  --suite libero_spatial --task 2 --init-states 5-14 --out $OUT/dagger-G
train L-task2-dagger1 "$DEMOS/$TASK_FILE $OUT/dagger-G" 28 1 --input-token-noise 0.6
.venv-sim/bin/python -m wasd_eval.dagger --config results/fitting-single-task/L-task2-dagger1/policy.toml \
  --suite libero_spatial --task 2 --init-states 15-24 --out $OUT/dagger-L; wait
# N: L's data with ~K's compute (28 min on both cores, alone)
train N-task2-dagger1-2threads "$DEMOS/$TASK_FILE $OUT/dagger-G" 28 2 --input-token-noise 0.6
for i in 0 1; do
  .venv-sim/bin/python -m wasd_eval.run --suites libero_spatial --tasks 2 --episodes 0-4,25-49 --shard $i/2 \
    --configs results/fitting-single-task/N-task2-dagger1-2threads/policy.toml \
    --out $OUT/N-task2-dagger1-2threads-closed-loop-$i.jsonl --no-progress &
done; wait
for X in G L; do
  .venv-sim/bin/python results/fitting-single-task/diagnostics.py dagger $OUT/dagger-$X/libero_spatial/*_dagger.hdf5 \
    > results/fitting-single-task/dagger-$X-rollouts.txt
done
.venv-sim/bin/python -m wasd_eval.run --suites libero_spatial --tasks 0 --episodes 0-4,45-49 \
  --configs results/fitting-single-task/I-task0-tokennoise60/policy.toml --out $OUT/I-task0-tokennoise60-closed-loop.jsonl --no-progress
for X in A-task2 C-task2-settle D-task2-convgn F-task2-tokennoise30 G-task2-tokennoise60 H-task2-tokennoise80 \
         J-task2-press-tokennoise60 K-task2-tokennoise60-56min L-task2-dagger1; do
  .venv-sim/bin/python -m wasd_eval.run --suites libero_spatial --tasks 2 --episodes 0-4,45-49 \
    --configs results/fitting-single-task/$X/policy.toml --out $OUT/$X-closed-loop.jsonl --no-progress
done
for X in G-task2-tokennoise60 K-task2-tokennoise60-56min; do  # 20 more init states (not in the demos)
  .venv-sim/bin/python -m wasd_eval.run --suites libero_spatial --tasks 2 --episodes 25-44 \
    --configs results/fitting-single-task/$X/policy.toml --out $OUT/$X-closed-loop-25-44.jsonl --no-progress
done
for X in A-task2 D-task2-convgn G-task2-tokennoise60; do
  .venv-sim/bin/python -m wasd_eval.replay --config results/fitting-single-task/$X/policy.toml \
    --demos $DEMOS/$TASK_FILE --per-file 0 --out $OUT/$X-replay.json --plot $OUT/$X-replay.png
done
