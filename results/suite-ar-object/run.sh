#!/usr/bin/env bash
# Reproduces results/suite-ar-object (README.md there): the AR target alone, trained on all ten
# LIBERO-Object tasks (20 demos each, init states 0-44) with S2's recipe from
# results/suite-ar-spatial (the pipeline defaults, --ar-only, 100 min alone on 2 threads, seed 0),
# then closed loop on init states 45-49 of every task (the ones no demo used) and on training init
# states 0-1, and an open-loop replay of 20 demos.
# Needs: .venv-sim (python/wasd-sim/install.sh + the wasd wheel, scripts/test-eval-smoke.sh) and
# .venv-train (python/wasd-train[test]). Outputs go to data/exp-obj/ (not committed).
# Wall clock on the 2-core VM: ~22 min demos (two collectors), 100 min training (alone),
# ~11 min closed loop (two shards), ~5 min on the training init states.
set -euo pipefail
cd "$(dirname "$0")/../.."
SUITE=libero_object
DEMOS=${DEMOS:-data/libero/libero_object}
HERE=results/suite-ar-object
D=results/fitting-single-task/diagnostics.py
OUT=data/exp-obj
mkdir -p $OUT
# closed_loop, closed_loop_and_summaries, replay_line
source results/closed-loop-lib.sh
# --- demos (session 12, Xeon VM, after 3fa955b: a fresh env per episode): two collectors -------
for t in 0-4 5-9; do
  .venv-sim/bin/python -m wasd_sim.collect --suite $SUITE --tasks $t --episodes 20 --max-attempts 60 \
    --noise 0.2 --init-states 0-44 --seed 0 --out data/libero > $OUT/collect-$t.log &
done; wait
# --- O1 (session 13, Xeon VM): S2's recipe on LIBERO-Object --------------------------------
.venv-train/bin/python -m wasd_train.pipeline --demos $DEMOS --out $OUT/O1-object-ar-100min \
  --ar-only --budget-minutes 100 --threads 2 --seed 0 > $OUT/O1-train.log
O1=$HERE/O1-object-ar-100min   # policy.toml committed there (dir = "ar_target")
rm -rf $O1/ar_target && cp -r $OUT/O1-object-ar-100min/ar_target $O1/
cp $OUT/O1-object-ar-100min/pipeline.log $O1/
closed_loop_and_summaries $O1 $OUT/O1
# on training init states 0-1 of every task (their demos were trained on)
closed_loop $O1 $OUT/O1-train-inits $O1/closed-loop-training-inits.jsonl 0-1
.venv-sim/bin/python $D per-task $O1/closed-loop-training-inits.jsonl > $O1/per-task-training-inits.txt
replay_line $O1 $OUT > $O1/replay-open-loop.txt  # (the committed file adds comment lines and the per-demo lines of $OUT/replay-O1-object-ar-100min.log)
python3 $HERE/summaries.py replay $OUT/replay-O1-object-ar-100min.json | sed 's/^/# /' >> $O1/replay-open-loop.txt
python3 $HERE/summaries.py receptacle $O1/closed-loop.jsonl > $O1/receptacle-distance.txt
# against LIBERO-Spatial's S2 (same recipe) and the superseded committed LIBERO-Object model
.venv-sim/bin/python $D fisher results/suite-ar-spatial/S2-spatial-ar-100min/closed-loop.jsonl $O1/closed-loop.jsonl > $O1/S2-vs-O1-fisher.txt
.venv-sim/bin/python $D per-task results/ar-success/libero_object.jsonl > $HERE/superseded-model-per-task.txt
# O1's DAgger round 1, rollouts only (training init states 0-9; rerun without WASD_ROLLOUTS_ONLY and with
# WASD_BUDGET_MIN=90 WASD_TRAIN_ARGS="--ar-only --init-from $O1/ar_target --lr 1e-3" to retrain, as S3 was made)
WASD_ROLLOUTS_ONLY=1 scripts/dagger-libero.sh $SUITE $O1/policy.toml 1
for f in data/dagger/$SUITE/round-1/$SUITE/*_dagger.hdf5; do
  echo "== $(basename "$f")"; .venv-sim/bin/python $D dagger "$f" 2>/dev/null | cut -c1-110
done > $O1/dagger-round1-rollouts.txt
cp data/dagger/$SUITE/round-1/rollouts.jsonl $O1/dagger-round1-rollouts.jsonl  # the call's seconds
# --- O2 (session 14, Xeon VM): S3's step on LIBERO-Object -----------------------------------
# O1 warm-started (its weights and norm_stats) on the demos + O1's DAgger round 1 for 90 min at
# LR 1e-3; the round's rollouts above are skipped (already in data/dagger/$SUITE/round-1)
WASD_BUDGET_MIN=90 WASD_TRAIN_ARGS="--ar-only --init-from $O1/ar_target --lr 1e-3" \
  scripts/dagger-libero.sh $SUITE $O1/policy.toml 1
O2=$HERE/O2-object-dagger1-warm   # policy.toml committed there (dir = "ar_target")
R1=data/dagger/$SUITE/round-1
rm -rf $O2/ar_target && cp -r $R1/model/ar_target $O2/
cp $R1/model/pipeline.log $O2/
closed_loop_and_summaries $O2 $OUT/O2
.venv-sim/bin/python $D fisher $O1/closed-loop.jsonl $O2/closed-loop.jsonl > $O2/O1-vs-O2-fisher.txt
.venv-sim/bin/python $D fisher results/suite-ar-spatial/S3-spatial-dagger1-warm/closed-loop.jsonl $O2/closed-loop.jsonl > $O2/S3-vs-O2-fisher.txt
.venv-sim/bin/python $D tilt $O2/closed-loop.jsonl > $O2/tilt.txt   # every episode records max_gripper_tilt_deg
replay_line $O2 $OUT > $O2/replay-open-loop.txt
python3 $HERE/summaries.py replay $OUT/replay-O2-object-dagger1-warm.json | sed 's/^/# /' >> $O2/replay-open-loop.txt
# O1's closed loop again with this session's evaluator (it now records max_gripper_tilt_deg):
# the same actions in all 50 episodes as session 13's run, and O1's tilt on init states 45-49
closed_loop $O1 $OUT/O1-rerun $O1/closed-loop-session14.jsonl
.venv-sim/bin/python $D compare $O1/closed-loop.jsonl $O1/closed-loop-session14.jsonl > $O1/closed-loop-session14-vs-13.txt
.venv-sim/bin/python $D tilt $O1/closed-loop-session14.jsonl > $O1/tilt-closed-loop.txt
# the share of O1's round 1 labels that O2's warm start (O1's norm_stats) clips, and the tilt tables
{ echo "# diagnostics.py clip $O1/ar_target data/libero/$SUITE data/dagger/$SUITE/round-1/$SUITE"
  .venv-train/bin/python $D clip $O1/ar_target data/libero/$SUITE data/dagger/$SUITE/round-1/$SUITE
  echo "# diagnostics.py clip $O1/ar_target data/dagger/$SUITE/round-1/$SUITE   (the rollouts' labels alone)"
  .venv-train/bin/python $D clip $O1/ar_target data/dagger/$SUITE/round-1/$SUITE | tail -1; } > $O1/clip-under-O1-norm-stats.txt
{ echo "# diagnostics.py tilt data/libero/$SUITE data/dagger/$SUITE/round-1/$SUITE"
  echo "# demos (200, the expert) then O1's DAgger round 1 rollouts (100, O1 drives, training init states 0-9)"
  .venv-sim/bin/python $D tilt data/libero/$SUITE data/dagger/$SUITE/round-1/$SUITE; } > $O1/tilt.txt
python3 $HERE/summaries.py receptacle $O2/closed-loop.jsonl > $O2/receptacle-distance.txt
