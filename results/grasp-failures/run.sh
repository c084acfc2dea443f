#!/usr/bin/env bash
# results/grasp-failures (README.md there): where F1s2's grasps go wrong, and whether holding the
# arm still while the fingers close would save them. F1s2 = F1's recipe with --seed 2
# (results/seed-spread; 27/100 on the unseen init states 45-49 + 25-29).
# 1. the close-hold diagnostic: F1s2's closed loop again on the same episodes with
#    `wasd_eval.run --diagnostic-action-filter close_hold=10` (whenever the executed gripper turns
#    to close, the arm holds still, closed, for 10 steps; then the policy drives again): ~18 min
# 2. F1s2's plain run replayed episode by episode with trace_grasps.py (what became of the bowl,
#    every grasp attempt's offset from the expert's grasp point and what the arm did while closing),
#    init states 45-49: ~13 min
# 3. summary.py -> summary.txt
# 4. (session 35) steps 1 and 2 for P1s1 (results/press-demos: the press recipe, seed 1): ~30 min
# Needs the F1s2 model that results/seed-spread/run.sh trains (data/exp-seed-spread/...; the
# policy.toml in results/seed-spread/F1s2-*/ points at its ar_target) and .venv-sim with the wasd
# wheel. Resumable: a finished group or trace is kept.
set -euo pipefail
cd "$(dirname "$0")/../.."
HERE=results/grasp-failures
D=results/fitting-single-task/diagnostics.py
SUITE=libero_spatial
source results/closed-loop-lib.sh
R=results/seed-spread/F1s2-spatial-e2-demos-only-seed2-ema
W=data/exp-grasp-failures
mkdir -p $W
# NAME MODEL: MODEL's closed loop with the close hold on 45-49 and 25-29, into NAME-close-hold10-G.jsonl
close_hold_runs() {
  local name=$1 model=$2 g out
  for g in 45-49 25-29; do
    out=$HERE/$name-close-hold10-$g.jsonl
    [ -s $out ] || CLOSED_LOOP_ARGS="--diagnostic-action-filter close_hold=10" closed_loop $model $W/$name-close-hold10-$g $out $g
  done
}
# NAME MODEL: trace_grasps.py over MODEL's plain run on 45-49 (two shards), into NAME-45-49.trace.jsonl
trace_runs() {
  local name=$1 model=$2 g
  for g in 45-49; do
    grasp_traces $model/policy.toml $model/closed-loop-$g.jsonl $HERE/$name-$g.trace.jsonl $W
  done
}
# 1.
close_hold_runs F1s2 $R
cat $HERE/F1s2-close-hold10-45-49.jsonl $HERE/F1s2-close-hold10-25-29.jsonl > $W/close-hold10-both.jsonl
cat $R/closed-loop-45-49.jsonl $R/closed-loop-25-29.jsonl > $W/plain-both.jsonl
.venv-sim/bin/python $D per-task $W/close-hold10-both.jsonl > $HERE/F1s2-close-hold10-per-task.txt
.venv-sim/bin/python $D fisher $W/plain-both.jsonl $W/close-hold10-both.jsonl > $HERE/F1s2-plain-vs-close-hold10-fisher.txt
# 2.
trace_runs F1s2 $R
# 4. (session 35) P1s1 (results/press-demos step 4: the press recipe, seed 1; committed whole
#    there): how much of the close problem the press demos leave. Step 1's close-hold diagnostic on
#    both groups, then step 2's traces on 45-49
close_hold_runs P1s1 results/press-demos/P1s1-spatial-e2-press-demos-seed1-ema
trace_runs P1s1 results/press-demos/P1s1-spatial-e2-press-demos-seed1-ema
# 3.
.venv-sim/bin/python $HERE/summary.py
