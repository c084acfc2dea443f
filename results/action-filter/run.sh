#!/usr/bin/env bash
# results/action-filter (README.md there): is the AR target's chatter (full-scale z reversals and
# gripper flips from one step to the next, results/fitting-single-task/diagnostics.py chatter) what
# makes it fail? S3's closed loop again with `wasd_eval.run --diagnostic-action-filter grip=K,xyz=A`
# (gripper hysteresis: switch only after K consecutive requests; the executed translation a moving
# average with the new command's weight A), same tasks, init states 45-49 and env seeds as S3's
# plain run, then the paired comparison with it. A diagnostic of the deploy side, not a new model.
# Needs .venv-sim (python/wasd-sim/install.sh + the wasd wheel, scripts/test-eval-smoke.sh).
set -euo pipefail
cd "$(dirname "$0")/../.."
HERE=results/action-filter
D=results/fitting-single-task/diagnostics.py
SUITE=libero_spatial
source results/closed-loop-lib.sh
S3=results/suite-ar-spatial/S3-spatial-dagger1-warm
mkdir -p data/exp-action-filter
# name, filter spec
while read -r name spec; do
  [ -n "$name" ] || continue
  export CLOSED_LOOP_ARGS="--diagnostic-action-filter $spec"
  out=$HERE/S3-$name-closed-loop.jsonl
  [ -s $out ] || closed_loop $S3 data/exp-action-filter/S3-$name $out
  .venv-sim/bin/python $D per-task $out > $HERE/S3-$name-per-task.txt
  .venv-sim/bin/python $D fisher $S3/closed-loop-fresh-env.jsonl $out > $HERE/S3-plain-vs-$name-fisher.txt
  .venv-sim/bin/python $D compare $S3/closed-loop-fresh-env.jsonl $out > $HERE/S3-plain-vs-$name-episodes.txt
done <<'LIST'
F1 grip=3,xyz=0.5
LIST
# how much the policies chatter: the demos (expert), the DAgger rollouts (S2 drove round 1, S3
# round 2: executed = the policy's commands) and the filtered closed loops (the policy's own commands)
{ echo "# .venv-sim/bin/python $D chatter data/libero/libero_spatial data/dagger/libero_spatial/round-{1,2}/libero_spatial $HERE/S3-*-closed-loop.jsonl"
  .venv-sim/bin/python $D chatter data/libero/libero_spatial data/dagger/libero_spatial/round-1/libero_spatial \
    data/dagger/libero_spatial/round-2/libero_spatial $HERE/S3-*-closed-loop.jsonl; } > $HERE/chatter.txt
