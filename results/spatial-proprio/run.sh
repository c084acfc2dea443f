#!/usr/bin/env bash
# results/spatial-proprio (README.md there): the gripper's state as an input of the LIBERO-Spatial
# AR target, the step that lifted LIBERO-Object (results/object-proprio: V1).
# P1 (results/press-demos: E2 continued on 200 press-expert demos, LR 1e-3, --ema 0.999, 4860
# steps, seed 0) makes 44/100 on the unseen init states 45-49 + 25-29 (P1s1, seed 1, 47/100).
# W1 = P1's exact recipe with --proprio gripper (the two finger joint positions enter the vision
# encoder through a zero-initialized MLP added to every image token): one change against P1.
#   1. the demos: results/press-demos step 1 (the same command into data/libero-press;
#      resumable, so a VM that has them skips it); demos.json
#   2. W1's training (data/exp-spatial-proprio)
#   3. the model directory, its closed loop on the unseen 45-49, then 25-29 (EPISODE_GROUPS=45-49
#      for the first alone), summaries
#   4. summary.py: W1 against P1 and P1s1 on the same episodes, Fisher's exact test
# Needs .venv-train, .venv-sim (+ the wasd wheel: scripts/test-eval-smoke.sh).
set -euo pipefail
cd "$(dirname "$0")/../.."
HERE=results/spatial-proprio
D=results/fitting-single-task/diagnostics.py
SUITE=libero_spatial
DEMOS=data/libero-press/libero_spatial
source results/closed-loop-lib.sh
WORK=data/exp-spatial-proprio
mkdir -p $WORK

# 1. the demos (results/press-demos/run.sh step 1)
collect_demos data/libero-press $WORK $HERE/demos.json --noise 0.2 --expert-variant press

# 2.-3. W1: P1's command plus --proprio gripper (SEEDS="1" runs seed 1 alone, W1s1)
EPISODE_GROUPS=${EPISODE_GROUPS:-"45-49 25-29"} TRAIN_EXTRA="--proprio gripper" \
  DEMOS_TXT="200 demos of the press expert, with the gripper state input (--proprio gripper)" \
  press_recipe_seeds W1 spatial-e2-press-demos-proprio results/ema/E2-spatial-dagger1-warm-ema-ema/ar_target E2 \
  "F1's recipe on press-expert demos, gripper state input"

# 4. the tallies
.venv-sim/bin/python $HERE/summary.py > $HERE/summary.txt
