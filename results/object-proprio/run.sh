#!/usr/bin/env bash
# results/object-proprio (README.md there): the gripper's state as an input of the AR target.
# Q1 (results/object-press-demos: O3 continued on 200 press-expert demos) makes 45/100 on the unseen
# init states 45-49 + 25-29, and its failures are a close that does not last (failed closes last a
# median 2 steps; results/object-grip-noise: teaching "close again" with gripper releases in the
# demos did not help, R1 40/100). A single 128-px third-person frame barely shows the fingers'
# aperture, so the policy cannot tell a closing hand from an open one at the grasp point.
# V1 = Q1's exact recipe (O3 warm-started on the same 200 press demos, LR 1e-3, --ema 0.999, 4860
# steps, seed 0) with --proprio gripper: the two finger joint positions (obs/gripper_states; at
# run time robosuite's robot0_gripper_qpos) enter the vision encoder through a zero-initialized MLP
# added to every image token (vision_encoder.onnx gets a `proprio` input; docs/MODEL_CONTRACT.md).
# One change against Q1: the state input.
#   1. the demos: results/object-press-demos step 1 (the same command into data/libero-press;
#      resumable, so a VM that has them skips it); demos.json
#   2. V1's training (data/exp-object-proprio)
#   3. the model directory, its closed loop on the unseen 45-49, then 25-29, summaries
#   4. grasp traces of V1's run on 45-49 (results/grasp-failures/trace_grasps.py)
#   5. summary.py: V1 against Q1 on the same episodes, Fisher's exact test; the traces
# Needs .venv-train, .venv-sim (+ the wasd wheel: scripts/test-eval-smoke.sh).
set -euo pipefail
cd "$(dirname "$0")/../.."
HERE=results/object-proprio
D=results/fitting-single-task/diagnostics.py
SUITE=libero_object
DEMOS=data/libero-press/libero_object
O3=results/object-e2-recipe/O3-object-o2-continued-ema
source results/closed-loop-lib.sh
WORK=data/exp-object-proprio
mkdir -p $WORK

# 1. the demos (results/object-press-demos/run.sh step 1)
collect_demos data/libero-press $WORK $HERE/demos.json --noise 0.2 --expert-variant press

# 2.-3. V1: Q1's command plus --proprio gripper (SEEDS="1" runs seed 1 alone, V1s1)
TRAIN_EXTRA="--proprio gripper" DEMOS_TXT="200 demos of the press expert, with the gripper state input (--proprio gripper)" \
  press_recipe_seeds V1 object-o3-press-demos-proprio $O3/ar_target O3 "O3 continued on press demos, gripper state input"
V1=$HERE/V1-object-o3-press-demos-proprio-ema

# 4. the grasp traces
grasp_traces $V1/policy.toml $V1/closed-loop-45-49.jsonl $HERE/V1-45-49.trace.jsonl $WORK/traces

# 5. the tallies
.venv-sim/bin/python $HERE/summary.py > $HERE/summary.txt
