#!/usr/bin/env bash
# results/object-grip-noise (README.md there): DART for the gripper on LIBERO-Object.
# Q1 (results/object-press-demos: O3 continued on 200 press-expert demos) makes 45/100, and its
# failures are a close that does not last: attempts that lifted the item kept the gripper closed a
# median 63 steps, the others 2, and a never-lifted failure retries a median 29 times. The demos
# never show the state such a faltering close leaves (fingers part-closed around the item, the
# hand at the grasp), so nothing teaches "close again" there.
# R1 = Q1's recipe on demos that do: the same 200 press demos (same init states, seeds, xyz noise)
# collected with --grip-noise 0.15 (wasd_sim.experts: in the first half of the close hold each step
# starts, with probability 0.15, a 1-3 step release in which the executed gripper opens while the
# label stays closed; the hold waits for it). O3 warm-started on them alone, LR 1e-3, --ema 0.999,
# 4860 steps, seed 0: one change against Q1, the demos' gripper releases.
#   1. the demos (two collectors, resumable) into data/libero-press-grip; demos.json (expert
#      success per task, demos with a release); releases.txt (releases.py: how far the fingers
#      reopened)
#   2. R1's training (data/exp-object-grip-noise); --budget-minutes 300 so that the step count ends
#      the run (results/object-press-demos/run.sh)
#   3. the model directory, its closed loop on the unseen 45-49, then 25-29, summaries; SEEDS="1"
#      runs steps 2-3 for seed 1 alone (R1s1), SEEDS="0 1" both
#   4. grasp traces of R1's run on 45-49 (results/grasp-failures/trace_grasps.py)
#   5. summary.py: R1 against Q1 and O3 on the same episodes, Fisher's exact test; the traces;
#      the close-hold diagnostic against Q1's plain run
#   6. the close-hold diagnostic on Q1 (45-49): would a close that lasts save its failures?
# Needs .venv-train, .venv-sim (+ the wasd wheel: scripts/test-eval-smoke.sh).
set -euo pipefail
cd "$(dirname "$0")/../.."
HERE=results/object-grip-noise
D=results/fitting-single-task/diagnostics.py
SUITE=libero_object
DEMOS=data/libero-press-grip/libero_object
O3=results/object-e2-recipe/O3-object-o2-continued-ema
source results/closed-loop-lib.sh
WORK=data/exp-object-grip-noise
mkdir -p $WORK

# 1. the demos: results/object-press-demos step 1's command plus --grip-noise 0.15
collect_demos data/libero-press-grip $WORK $HERE/demos.json --noise 0.2 --expert-variant press --grip-noise 0.15
.venv-sim/bin/python $HERE/releases.py $DEMOS > $HERE/releases.txt  # what the releases did to the fingers

# 2.-3. one model per seed in SEEDS (default "0": R1 alone; SEEDS="1": R1s1, R1's exact command
# with --seed 1): O3 continued on the release demos alone (Q1's command but the demos), the model
# directory (the moving average, as Q1's), closed loop, summaries
DEMOS_TXT="200 demos of the press expert with --grip-noise 0.15" press_recipe_seeds R1 \
  object-o3-press-grip-demos $O3/ar_target O3 "O3 continued on press demos with gripper releases"
R1=$HERE/R1-object-o3-press-grip-demos-ema

# 4. the grasp traces
grasp_traces $R1/policy.toml $R1/closed-loop-45-49.jsonl $HERE/R1-45-49.trace.jsonl $WORK/traces

# 6. the close-hold diagnostic (results/grasp-failures step 1) on Q1, init states 45-49: whenever
#    the executed gripper turns to close, the arm holds still, closed, for 10 steps, whatever the
#    policy asks (wasd_eval.run --diagnostic-action-filter close_hold=10; not the AR target's own
#    success). Would a close that lasts save Q1's failures, as it saved F1s2's on LIBERO-Spatial?
Q1=results/object-press-demos/Q1-object-o3-press-demos-ema
out=$HERE/Q1-close-hold10-45-49.jsonl
[ -s $out ] || CLOSED_LOOP_ARGS="--diagnostic-action-filter close_hold=10" \
  closed_loop $Q1 $WORK/Q1-close-hold10-45-49 $out 45-49

# 5. the tallies
.venv-sim/bin/python $HERE/summary.py > $HERE/summary.txt
