#!/usr/bin/env bash
# Reproduces results/suite-ar-spatial (README.md there): the AR target alone, trained on all ten
# LIBERO-Spatial tasks (20 demos each) with today's pipeline defaults (HL-Gauss labels, input-token
# noise 0.6), then closed loop on init states 45-49 of every task (the ones no demo used).
# Needs: .venv-sim (python/wasd-sim/install.sh + the wasd wheel, scripts/test-eval-smoke.sh),
# .venv-train (python/wasd-train[test]) and the demos of scripts/train-libero.sh libero_spatial
# (WASD_DEMOS=20). Outputs go to data/exp-suite/ (not committed).
# Wall clock on the 2-core VM: 95 min training (alone), ~15 min closed loop (two shards).
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT=data/exp-suite
DEMOS=${DEMOS:-data/libero/libero_spatial}
HERE=results/suite-ar-spatial
D=results/fitting-single-task/diagnostics.py
mkdir -p $OUT
SUITE=libero_spatial
# closed_loop, closed_loop_and_summaries, replay_line
source results/closed-loop-lib.sh
# DAgger round ROUND's retrained model (scripts/dagger-libero.sh) committed into MODEL: its ar_target
# and pipeline.log copied there, closed_loop_and_summaries (parts in WORK), Fisher against PREV's
# closed loop (PREV-vs-MODEL-fisher.txt, short names) and the per-rollout summary of the round.
dagger_round_results() {
  local model=$1 round=$2 work=$3 prev=$4 r=data/dagger/libero_spatial/round-$2
  local a b; a=$(basename $prev); b=$(basename $model)
  rm -rf $model/ar_target && cp -r $r/model/ar_target $model/
  cp $r/model/pipeline.log $model/
  closed_loop_and_summaries $model $work
  .venv-sim/bin/python $D fisher $prev/closed-loop.jsonl $model/closed-loop.jsonl > $model/${a%%-*}-vs-${b%%-*}-fisher.txt
  for f in $r/libero_spatial/*_dagger.hdf5; do
    echo "== $(basename "$f")"; .venv-sim/bin/python $D dagger "$f" 2>/dev/null | cut -c1-110
  done > $model/dagger-round$round-rollouts.txt
}
# step time vs image size (README: 64 px and 128 px give the same ~0.57 s/step): 100 steps each
for im in 64 128; do
  .venv-train/bin/python -m wasd_train.pipeline --demos $DEMOS/pick_up_the_black_bowl_from_table_center_and_place_it_on_the_plate_demo.hdf5 \
    --out $OUT/speed-$im --ar-only --max-steps 100 --image $im --budget-minutes 10 | grep -E 'step +(25|50|75) '
done
.venv-train/bin/python $HERE/step_cost.py --compile
.venv-train/bin/python -m wasd_train.pipeline --demos $DEMOS --out $OUT/S1-spatial-ar-95min \
  --budget-minutes 95 --threads 2 --ar-only
closed_loop $HERE/S1-spatial-ar-95min $OUT/S1 $HERE/S1-spatial-ar-95min/closed-loop.jsonl
.venv-sim/bin/python -m wasd_eval.report $HERE/S1-spatial-ar-95min/closed-loop.jsonl --out $HERE/S1-spatial-ar-95min/report.md
.venv-sim/bin/python $D per-task $HERE/S1-spatial-ar-95min/closed-loop.jsonl > $HERE/S1-spatial-ar-95min/per-task.txt
.venv-sim/bin/python $D per-task results/ar-success/libero_spatial.jsonl > $HERE/committed-model-per-task.txt
# where the gripper goes: unseen init states 45-47 and training init states 0-2 of tasks 2 and 1
: > $HERE/S1-spatial-ar-95min/which-object.txt
for t in 2 1; do for inits in "45 46 47" "0 1 2"; do
  # shellcheck disable=SC2086
  .venv-sim/bin/python $D which-object $HERE/S1-spatial-ar-95min/policy.toml $t $inits 2>/dev/null | grep '^task' \
    >> $HERE/S1-spatial-ar-95min/which-object.txt
done; done
# S1's first DAgger round, rollouts only (data/dagger/libero_spatial/round-1; rerun without
# WASD_ROLLOUTS_ONLY to retrain on demos + rollouts)
WASD_ROLLOUTS_ONLY=1 scripts/dagger-libero.sh libero_spatial $HERE/S1-spatial-ar-95min/policy.toml 1
for f in data/dagger/libero_spatial/round-1/libero_spatial/*_dagger.hdf5; do
  echo "== $(basename "$f")"; .venv-sim/bin/python $D dagger "$f" 2>/dev/null | cut -c1-110
done > $HERE/S1-spatial-ar-95min/dagger-round1-rollouts.txt
# --- S2 (session 7, on the Xeon AVX-512 VM): S1's recipe, 100 min alone on 2 threads ----------
# (demos regenerated on this VM with the same collect command; outputs in data/exp-merge/)
.venv-train/bin/python -m wasd_train.pipeline --demos $DEMOS --out data/exp-merge/S2-spatial-ar-100min \
  --ar-only --budget-minutes 100 --threads 2 > data/exp-merge/S2-train.log
S2=$HERE/S2-spatial-ar-100min
cp -r data/exp-merge/S2-spatial-ar-100min/ar_target $S2/  # committed (the DAgger starting point)
cp data/exp-merge/S2-spatial-ar-100min/pipeline.log $S2/
closed_loop_and_summaries $S2 data/exp-merge/S2
# S2 on training init states 0-1 of every task (their demos were trained on)
closed_loop $S2 data/exp-merge/S2-train-inits $S2/closed-loop-training-inits.jsonl 0-1
.venv-sim/bin/python $D per-task $S2/closed-loop-training-inits.jsonl > $S2/per-task-training-inits.txt
# --- S3 (session 8, Xeon VM): S2 warm-started on the demos + S2's DAgger round 1 -------------
# (demos collected again with the same command; two collectors: --tasks 0-4 and 5-9)
WASD_ROLLOUTS_ONLY=1 scripts/dagger-libero.sh libero_spatial $S2/policy.toml 1
WASD_BUDGET_MIN=90 WASD_TRAIN_ARGS="--ar-only --init-from $S2/ar_target --lr 1e-3" \
  scripts/dagger-libero.sh libero_spatial $S2/policy.toml 1
S3=$HERE/S3-spatial-dagger1-warm   # policy.toml committed there (dir = "ar_target")
dagger_round_results $S3 1 data/exp-s3 $S2
# --- C3 (session 10, Xeon VM): the compute-matched control of S3, demos only -----------------
# S2 warm-started exactly as S3 (--init-from, --lr 1e-3, seed 0) for S3's 14000 steps, on the 200
# demos alone (no DAgger data): what S3's 7/50 owes to the rollouts rather than to the extra steps.
# (demos collected again on a fresh VM with the same command: two collectors, --tasks 0-4 / 5-9)
.venv-train/bin/python -m wasd_train.pipeline --demos $DEMOS --out data/exp-c3/C3-spatial-demos-warm \
  --ar-only --init-from $S2/ar_target --lr 1e-3 --max-steps 14000 --budget-minutes 130 --seed 0 --threads 2 \
  > data/exp-c3/train.log
C3=$HERE/C3-spatial-demos-warm   # policy.toml committed there (dir = "ar_target")
rm -rf $C3/ar_target && cp -r data/exp-c3/C3-spatial-demos-warm/ar_target $C3/
cp data/exp-c3/C3-spatial-demos-warm/pipeline.log $C3/
closed_loop_and_summaries $C3 data/exp-c3
.venv-sim/bin/python $D fisher $C3/closed-loop.jsonl $S3/closed-loop.jsonl > $C3/C3-vs-S3-fisher.txt
.venv-sim/bin/python $D fisher $S2/closed-loop.jsonl $C3/closed-loop.jsonl > $C3/S2-vs-C3-fisher.txt
# --- S4 (session 11, Xeon VM): S3 warm-started on the demos + S3's DAgger round 2 --------------
# (rollouts driven by S3 from training init states 10-19; the round-1 rollouts of session 8 were
# not on this machine, so round 2 trains on demos + round 2 only: S3 already saw round 1)
S4=$HERE/S4-spatial-dagger2-warm   # policy.toml committed there (dir = "ar_target")
WASD_BUDGET_MIN=85 WASD_TRAIN_ARGS="--ar-only --init-from $S3/ar_target --lr 1e-3" \
  scripts/dagger-libero.sh libero_spatial $S3/policy.toml 2
dagger_round_results $S4 2 data/exp-s4 $S3
# open-loop replay of the same 20 demos (first and last of each task file) for S2, C3, S3, S4
for m in S2-spatial-ar-100min C3-spatial-demos-warm S3-spatial-dagger1-warm S4-spatial-dagger2-warm; do
  replay_line $HERE/$m data/exp-s4
done > $S4/replay-open-loop.txt  # (the committed file adds three comment lines: what, command, columns)
# S3 again with the fixed evaluator (a fresh env per episode; README "The evaluator's episodes ...")
closed_loop $S3 data/exp-fresh-env $S3/closed-loop-fresh-env.jsonl
.venv-sim/bin/python $D per-task $S3/closed-loop-fresh-env.jsonl > $S3/per-task-fresh-env.txt
.venv-sim/bin/python $D compare $S3/closed-loop.jsonl $S3/closed-loop-fresh-env.jsonl > $S3/old-vs-fresh-env.txt  # (+ a header line)
# what the fresh env per episode costs: building one LIBERO env, then one reset (session 11: 4.98 s, 2.93 s)
.venv-sim/bin/python -c "
import time
from wasd_sim.env import make_env
t = time.time(); e = make_env('libero_spatial', 4); t1 = time.time(); e.reset_to_init_state(46); t2 = time.time(); e.close()
print('make %.2f s, reset %.2f s' % (t1 - t, t2 - t1))"
# --- S5 (session 12, Xeon VM): S3 warm-started on the demos + DAgger rounds 1 AND 2 (aggregated) --
# round 1 regenerated (S2 drives training init states 0-9; session 11 had stopped it after 2 tasks,
# the same command resumed it; both parts ran with the reused env of the code before 3fa955b),
# round 2 = S4's rollouts (S3 drives 10-19), lower warm-start LR than S4 (3e-4 instead of 1e-3)
S5=$HERE/S5-spatial-dagger12-warm   # policy.toml committed there (dir = "ar_target")
WASD_ROLLOUTS_ONLY=1 scripts/dagger-libero.sh libero_spatial $S2/policy.toml 1
for f in data/dagger/libero_spatial/round-1/libero_spatial/*_dagger.hdf5; do
  echo "== $(basename "$f")"; .venv-sim/bin/python $D dagger "$f" 2>/dev/null | cut -c1-110
done > $S5/dagger-round1-rollouts.txt
cp data/dagger/libero_spatial/round-1/rollouts.jsonl $S5/dagger-round1-rollouts.jsonl  # the call's seconds
WASD_BUDGET_MIN=85 WASD_TRAIN_ARGS="--ar-only --init-from $S3/ar_target --lr 3e-4" \
  scripts/dagger-libero.sh libero_spatial $S3/policy.toml 2
dagger_round_results $S5 2 data/exp-s5 $S3   # closed loop with the env rebuilt per episode (3fa955b)
# against S3 measured the same way (its fresh-env closed loop) and against S4
.venv-sim/bin/python $D fisher $S3/closed-loop-fresh-env.jsonl $S5/closed-loop.jsonl > $S5/S3fresh-vs-S5-fisher.txt
.venv-sim/bin/python $D fisher $S4/closed-loop.jsonl $S5/closed-loop.jsonl > $S5/S4-vs-S5-fisher.txt
replay_line $S5 data/exp-s5 > $S5/replay-open-loop.txt  # (the committed file adds three comment lines)
# what carried over between episodes in a reused env (README "What carried over"; needs 3fa955b's knob)
.venv-sim/bin/python $HERE/fixture_placement.py 2>/dev/null | grep '^task' > $HERE/fixture-placement.txt
# --- session 14: how far the gripper's approach axis tilts (demos vs the rollouts of rounds 1-2), and
# the share of the rounds' labels that S3's norm_stats (kept by S4/S5's warm starts) clip
R=data/dagger/libero_spatial
{ echo "# diagnostics.py tilt $DEMOS $R/round-1/libero_spatial $R/round-2/libero_spatial"
  echo "# demos (200), round 1 rollouts (S2 drives, init states 0-9), round 2 rollouts (S3 drives, init states 10-19)"
  .venv-sim/bin/python $D tilt $DEMOS $R/round-1/libero_spatial $R/round-2/libero_spatial; } > $HERE/tilt.txt
{ echo "# diagnostics.py clip $S3/ar_target $DEMOS $R/round-1/libero_spatial $R/round-2/libero_spatial"
  .venv-train/bin/python $D clip $S3/ar_target $DEMOS $R/round-1/libero_spatial $R/round-2/libero_spatial; } > $HERE/clip-under-S3-norm-stats.txt
