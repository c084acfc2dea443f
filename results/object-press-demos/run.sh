#!/usr/bin/env bash
# results/object-press-demos (README.md there): the press recipe carried to LIBERO-Object.
# On LIBERO-Spatial, F1's recipe on demos of the `press` expert (results/press-demos: the close
# starts 0.5-2.5 cm above the grasp point and the descent goes on while the fingers close) made
# 91/200 over two seeds against 80/300 for the same recipe on the default expert's demos. The best
# LIBERO-Object AR target, O3 (results/object-e2-recipe), makes 5/100 on the unseen init states
# 45-49 + 25-29 (results/object-more-episodes): reach and touch, no carry.
# Q1 = the same step on LIBERO-Object: O3 warm-started on 200 press demos alone, LR 1e-3,
# --ema 0.999, 4860 steps (F1's count), seed 0, 2 threads.
#   1. the demos: 20 per task from init states 0-44, the usual --noise 0.2, --expert-variant press
#      (two collectors, resumable) into data/libero-press; their summary (demos.json: expert
#      success per task)
#   2. Q1's training (data/exp-object-press-demos); --budget-minutes 300 so that the step count,
#      not the clock, ends the run and sets the LR schedule (results/seed-spread/run.sh step 4)
#   3. the committed model directory (Q1's whole, ONNX included: the candidate for
#      models/libero_object), its closed loop on the unseen 45-49, then 25-29 (two shards), summaries;
#      SEEDS="1" runs steps 2-3 for seed 1 alone (Q1s1), SEEDS="0 1" both
#   4. grasp traces (results/grasp-failures/trace_grasps.py) of Q1's and O3's runs on 45-49: what
#      becomes of the object, where each close begins
#   5. summary.py: Q1 against O3 on the same episodes, Fisher's exact test; the traces' summary
# Needs .venv-train, .venv-sim (+ the wasd wheel: scripts/test-eval-smoke.sh).
set -euo pipefail
cd "$(dirname "$0")/../.."
HERE=results/object-press-demos
D=results/fitting-single-task/diagnostics.py
SUITE=libero_object
DEMOS=data/libero-press/libero_object
O3=results/object-e2-recipe/O3-object-o2-continued-ema
source results/closed-loop-lib.sh
WORK=data/exp-object-press-demos
mkdir -p $WORK

# 1. the demos (results/object-e2-recipe step 1's collect command but for the expert variant)
collect_demos data/libero-press $WORK $HERE/demos.json --noise 0.2 --expert-variant press

# 2.-3. one model per seed in SEEDS (default "0": Q1 alone; SEEDS="1" runs seed 1 alone, Q1s1,
# Q1's exact command with --seed 1 in its own Q1s1-* directory): O3 continued on the press demos
# alone, the committed model directory (the moving average, as O3's), closed loop, summaries
press_recipe_seeds Q1 object-o3-press-demos $O3/ar_target O3 "O3 continued on press-expert demos"
Q1=$HERE/Q1-object-o3-press-demos-ema

# 4. the grasp traces (O3's committed run on 45-49 is results/object-e2-recipe's closed-loop.jsonl)
grasp_traces $Q1/policy.toml $Q1/closed-loop-45-49.jsonl $HERE/Q1-45-49.trace.jsonl $WORK/traces
grasp_traces $O3/policy.toml $O3/closed-loop.jsonl $HERE/O3-45-49.trace.jsonl $WORK/traces

# 5. the tallies
.venv-sim/bin/python $HERE/summary.py > $HERE/summary.txt
