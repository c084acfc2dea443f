#!/usr/bin/env bash
# results/hold-tilt (README.md there): the committed AR targets' closed loops again with
# `wasd_eval.run --diagnostic-hold-tilt down|start` (the expert's controller keeps the gripper
# pointing straight down, or at its start direction carried by the yaw; the policy drives position,
# yaw and the gripper), same tasks and init states 45-49 as their plain
# runs, then the paired comparison with those. A diagnostic: how much of the failure is the tilt.
# Needs .venv-sim (python/wasd-sim/install.sh + the wasd wheel, scripts/test-eval-smoke.sh).
set -euo pipefail
cd "$(dirname "$0")/../.."
HERE=results/hold-tilt
D=results/fitting-single-task/diagnostics.py
source results/closed-loop-lib.sh
mkdir -p data/exp-hold-tilt
# name, suite, committed model dir, its plain closed loop with today's evaluator (a fresh env per
# episode), the hold's target (down: straight down; start: the start direction carried by the yaw)
while read -r name SUITE model plain hold; do
  [ -n "$name" ] || continue
  export CLOSED_LOOP_ARGS="--diagnostic-hold-tilt $hold"
  [ -s $HERE/$name-closed-loop-hold-tilt.jsonl ] || \
    closed_loop $model data/exp-hold-tilt/$name $HERE/$name-closed-loop-hold-tilt.jsonl
  .venv-sim/bin/python $D per-task $HERE/$name-closed-loop-hold-tilt.jsonl > $HERE/$name-per-task-hold-tilt.txt
  .venv-sim/bin/python $D tilt $HERE/$name-closed-loop-hold-tilt.jsonl > $HERE/$name-tilt-hold-tilt.txt
  .venv-sim/bin/python $D fisher $model/$plain $HERE/$name-closed-loop-hold-tilt.jsonl > $HERE/$name-plain-vs-hold-tilt-fisher.txt
  .venv-sim/bin/python $D compare $model/$plain $HERE/$name-closed-loop-hold-tilt.jsonl > $HERE/$name-plain-vs-hold-tilt-episodes.txt
done <<'LIST'
O1 libero_object results/suite-ar-object/O1-object-ar-100min closed-loop.jsonl down
S3 libero_spatial results/suite-ar-spatial/S3-spatial-dagger1-warm closed-loop-fresh-env.jsonl down
S3-start libero_spatial results/suite-ar-spatial/S3-spatial-dagger1-warm closed-loop-fresh-env.jsonl start
O1-start libero_object results/suite-ar-object/O1-object-ar-100min closed-loop.jsonl start
LIST
# how far the start poses are from straight down (the demos' first frames)
{ echo "# .venv-sim/bin/python $D start-tilt data/libero/libero_object data/libero/libero_spatial   (the demos, init states 0-44)"
  .venv-sim/bin/python $D start-tilt data/libero/libero_object data/libero/libero_spatial; } > $HERE/start-tilt-demos.txt
