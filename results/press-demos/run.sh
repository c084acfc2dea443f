#!/usr/bin/env bash
# results/press-demos (README.md there): F1's recipe on demos of the `press` expert variant.
# results/grasp-failures found F1s2's grasps failing because the arm rises while the fingers close
# (its failed first attempts begin a median 1.2 cm above the expert's grasp point, its successful
# ones 0.5 cm); the `press` expert (wasd_sim.experts.WaypointExpert) starts closing a random
# 0.5-2.5 cm above the grasp point and keeps descending to it while the fingers close, so the
# demos show "keep going down" in exactly the closing-high states the policy reaches.
# P1 = F1's recipe (results/round1-ablation: E2 warm-started on 200 demos alone, LR 1e-3,
# --ema 0.999, 4860 steps, seed 0, 2 threads) on 200 press demos instead of the usual ones.
#   1. the demos: 20 per task from init states 0-44, the usual --noise 0.2, --expert-variant press
#      (two collectors, resumable) into data/libero-press; their summary (demos.json: expert
#      success per task)
#   2. P1's training (data/exp-press-demos); --budget-minutes 300 so that the step count, not the
#      clock, ends the run and sets the LR schedule (results/seed-spread/run.sh step 4)
#   3. the committed model directory (ONNX files not committed: .gitignore), its closed loop on the
#      unseen 45-49, then 25-29 (two shards; EPISODE_GROUPS=45-49 runs the first only), summaries
#   4. (session 35) more seeds: SEEDS="1" runs steps 2-3 for seed 1 alone (P1s1), SEEDS="0 1" both
#   5. summary.py: the tallies against F1's seeds and W2 on the same episodes, Fisher's exact test
# Needs .venv-train, .venv-sim (+ the wasd wheel: scripts/test-eval-smoke.sh).
set -euo pipefail
cd "$(dirname "$0")/../.."
HERE=results/press-demos
D=results/fitting-single-task/diagnostics.py
SUITE=libero_spatial
DEMOS=data/libero-press/libero_spatial
source results/closed-loop-lib.sh
WORK=data/exp-press-demos
mkdir -p $WORK

# 1. the demos (the usual collect command but for the expert variant: results/seed-spread step 1)
collect_demos data/libero-press $WORK $HERE/demos.json --noise 0.2 --expert-variant press

# 2.-4. one model per seed in SEEDS (default "0": P1 alone; SEEDS="1" runs seed 1 alone, so a fresh
# VM need not retrain P1, whose ONNX files are not committed). Seed 0 is P1 (session 34); seed N
# is P1sN (session 35), P1's exact command with --seed N in its own P1sN-* directory
press_recipe_seeds P1 spatial-e2-press-demos results/ema/E2-spatial-dagger1-warm-ema-ema/ar_target E2 \
  "F1's recipe on press-expert demos"

# 5. the tallies
.venv-sim/bin/python $HERE/summary.py > $HERE/summary.txt
