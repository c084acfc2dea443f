#!/usr/bin/env bash
# results/object-more-episodes (README.md there): O3, the best LIBERO-Object AR target
# (results/object-e2-recipe, 3/50 on init states 45-49), on 50 more unseen episodes and on the
# init states it was trained from, as results/spatial-more-episodes does for E2:
#   1. the 10 tasks x init states 25-29 (in neither the demos, the first 20 successes of init
#      states 0-44: at most 0-20 here, results/object-e2-recipe/demos.json, nor DAgger round 1: 0-9)
#   2. init states 0-4 (the start states of its demos and its DAgger round) and 45 (10 episodes its
#      45-49 run had on another VM: does this CPU repeat their actions?)
#   3. summary.txt: success unseen (25-29 + 45-49 pooled) against seen, Fisher's exact test, per task.
# Needs .venv-sim (wasd_eval + the wasd wheel: scripts/test-eval-smoke.sh); no training data.
set -euo pipefail
cd "$(dirname "$0")/../.."
HERE=results/object-more-episodes
W=data/exp-object-more-episodes
SUITE=libero_object
O3=results/object-e2-recipe/O3-object-o2-continued-ema
source results/closed-loop-lib.sh
mkdir -p $W $HERE
closed_loop_configs $W/unseen $HERE/unseen-25-29.jsonl 25-29 $O3/policy.toml
closed_loop_configs $W/seen $HERE/seen-0-4-and-45.jsonl 0-4,45 $O3/policy.toml
.venv-sim/bin/python results/spatial-more-episodes/seen_unseen.py $SUITE \
  $HERE/unseen-25-29.jsonl $O3/closed-loop.jsonl $HERE/seen-0-4-and-45.jsonl > $HERE/summary.txt
