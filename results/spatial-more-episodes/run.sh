#!/usr/bin/env bash
# results/spatial-more-episodes (README.md there): the bundled LIBERO-Spatial set on 50 more unseen
# episodes, to tell noise from real differences in the 50-episode grids (results/e2-set,
# results/spatial-window), and the AR target on the init states it was trained from.
#   1. the bundled configs AR, WA AR, Spec-VLA rho = 10 (10-node tree and the w8 chain of 2) and
#      WA-SpecDec rho = 10 (tree and chain) on the 10 tasks x init states 25-29: in neither the
#      demos (the first 20 successes of init states 0-44: at most 0-24, demos.json) nor the DAgger
#      round (0-9); two shards (closed-loop/).
#   2. the AR target on init states 0-4: the start states of both its demos and its DAgger round
#      (seen/): how much of the unseen-state failure is generalisation, how much fitting; and on
#      init state 45 (10 episodes the grid ran on another VM): does this CPU repeat its actions?
#   3. summary.py: success on 25-29, pooled with 45-49 (100 unseen episodes per config), Fisher's
#      exact test against AR / WA AR and chain against tree; per task; seen against unseen.
#   4. the AR target on init states 10-14: demo start states that no DAgger rollout started from
#      (round 1 drove 0-9), one process: is a DAgger round's init state what the 0-4 result is
#      about? (seen-demos-only/; summary.py prints it with step 3)
#   5. the AR target on init states 5-9 (demos and DAgger round 1, like 0-4) and 15-19 (demos only,
#      like 10-14), two shards: the check that separates the two (dagger-states/; summary.py).
# Needs .venv-sim (wasd_eval + the wasd wheel: scripts/test-eval-smoke.sh) and .venv-train (the
# diagnostics' metrics import). No training data: every model is the bundled one.
set -euo pipefail
cd "$(dirname "$0")/../.."
HERE=results/spatial-more-episodes
W=data/exp-spatial-more-episodes
SUITE=libero_spatial
D=results/fitting-single-task/diagnostics.py
source results/closed-loop-lib.sh
mkdir -p $W $HERE/closed-loop $HERE/seen
# 1. six bundled configs on the 50 unseen episodes 25-29 (parts in $W/closed-loop-{0,1}.jsonl; resumable)
closed_loop_configs $W/closed-loop $HERE/closed-loop/libero_spatial.jsonl 25-29 \
  configs/libero-spatial-ar.toml configs/libero-spatial-wa-ar.toml \
  configs/libero-spatial-specvla-rho10.toml configs/libero-spatial-specvla-rho10-chain2.toml \
  configs/libero-spatial-wa-specdec-rho10.toml configs/libero-spatial-wa-specdec-rho10-chain2.toml
.venv-sim/bin/python -m wasd_eval.report $HERE/closed-loop/libero_spatial.jsonl --out $HERE/closed-loop/report.md
# 2. the AR target on init states 0-4 (trained-from start states) and 45 (the cross-machine repeat)
closed_loop_configs $W/seen $HERE/seen/libero_spatial.jsonl 0-4,45 configs/libero-spatial-ar.toml
.venv-sim/bin/python -m wasd_eval.report $HERE/seen/libero_spatial.jsonl --out $HERE/seen/report.md
# 3. the tallies
.venv-sim/bin/python $HERE/summary.py > $HERE/summary.txt
# 4. the AR target on demo-only init states 10-14 (one process)
mkdir -p $HERE/seen-demos-only
.venv-sim/bin/python -m wasd_eval.run --suites $SUITE --tasks 0-9 --episodes 10-14 --configs configs/libero-spatial-ar.toml \
  --out $W/seen-demos-only.jsonl --no-progress
cp $W/seen-demos-only.jsonl $HERE/seen-demos-only/libero_spatial.jsonl
.venv-sim/bin/python $HERE/summary.py > $HERE/summary.txt
# 5. the AR target on init states 5-9 (DAgger round 1's) and 15-19 (demos only), two shards
closed_loop_configs $W/dagger-states $HERE/dagger-states/libero_spatial.jsonl 5-9,15-19 configs/libero-spatial-ar.toml
.venv-sim/bin/python $HERE/summary.py > $HERE/summary.txt
