#!/usr/bin/env bash
# results/more-layouts (README.md there): does the AR target gain from more demonstrated layouts at
# equal training steps? The demos hold 20 per task, from init states 0-23 (the collector takes the
# pool 0-44 in order and stops at 20 successes). G1 = F1's recipe (results/round1-ablation: E2
# warm-started, LR 1e-3, --ema 0.999, 4860 steps, seed 0, 2 threads) on those demos plus up to 15
# more per task from init states 30-44, so 25-29 and 45-49 stay in no demo. Then G1 and F1 in
# closed loop on the unseen 25-29 and 45-49, both on this machine. G2 = G1 at F1's passes over its
# data (8614 steps = 4860 x 32344 / 18249 frames): is G1 underfit, or does the data not help?
#   1. the demos (the suite's collect command, two collectors) and the extra demos from 30-44
#      (resumable: finished tasks are skipped)
#   2. G1's training (data/exp-more-layouts)
#   3. the committed model directory, its closed loop on 25-29 and 45-49 (two shards), summaries
#   4. F1 on the same episodes (the control on 20 demos per task)
#   5. G2's training (G1's data and settings, 8614 steps) and its closed loop (session 29)
#   6. summary.py: the tallies, Fisher's exact test
#   7. the open-loop replay of 20 demos through E2, F1, G1 and G2
# Needs .venv-train, .venv-sim (+ the wasd wheel: scripts/test-eval-smoke.sh).
set -euo pipefail
cd "$(dirname "$0")/../.."
HERE=results/more-layouts
D=results/fitting-single-task/diagnostics.py
SUITE=libero_spatial
DEMOS=data/libero/libero_spatial
EXTRA=data/libero-extra/libero_spatial
source results/closed-loop-lib.sh
E2=results/ema/E2-spatial-dagger1-warm-ema-ema
F1=results/round1-ablation/F1-spatial-e2-demos-only-ema
G1=$HERE/G1-spatial-e2-more-layouts-ema
G2=$HERE/G2-spatial-e2-more-layouts-equal-passes-ema
WORK=data/exp-more-layouts
mkdir -p $WORK

# 1. the demos: 20 per task from init states 0-44, then up to 15 per task from 30-44 (each init
#    state is tried once per file, so the extra file's 15 attempts are its 15 states)
for part in 0-4 5-9; do
  (.venv-sim/bin/python -m wasd_sim.collect --suite $SUITE --tasks $part --episodes 20 --max-attempts 60 \
     --noise 0.2 --init-states 0-44 --seed 0 --out data/libero > $WORK/collect-$part.log 2>&1
   .venv-sim/bin/python -m wasd_sim.collect --suite $SUITE --tasks $part --episodes 15 --max-attempts 15 \
     --noise 0.2 --init-states 30-44 --seed 0 --out data/libero-extra > $WORK/collect-extra-$part.log 2>&1) &
done; wait
.venv-sim/bin/python -m wasd_sim.collect --suite $SUITE --out data/libero --summary-only --summary $HERE/demos.json
.venv-sim/bin/python -m wasd_sim.collect --suite $SUITE --out data/libero-extra --summary-only --summary $HERE/demos-extra.json

# 2. G1: E2 continued on both demo sets, F1's settings and step count
RUN=$WORK/G1-spatial-e2-more-layouts
[ -f $RUN/pipeline_summary.json ] || \
  .venv-train/bin/python -m wasd_train.pipeline --demos $DEMOS $EXTRA --out $RUN \
    --ar-only --init-from $E2/ar_target --lr 1e-3 --ema 0.999 --budget-minutes 70 --max-steps 4860 \
    --seed 0 --threads 2 > $WORK/G1-train.log 2>&1

# 3. the committed model directory (the moving average, as F1's), closed loop, summaries
install_ar_model $RUN $G1
ar_policy_toml "libero_spatial AR G1-ema (E2 + 20 demos per task + up to 15 from init states 30-44: ema weights)" \
  "G1-ema: E2 warm-started on the 200 demos and the extra demos from init states 30-44, LR 1e-3," \
  "--ema 0.999, 4860 steps (results/more-layouts/run.sh); the moving average of the weights" > $G1/policy.toml
[ -s $G1/closed-loop.jsonl ] || closed_loop_and_summaries $G1 $WORK/closed-loop-G1 25-29,45-49

# 4. F1 (20 demos per task) on the same episodes, this machine: 45-49, then 25-29
[ -s $HERE/F1-closed-loop-45-49.jsonl ] || closed_loop $F1 $WORK/closed-loop-F1 $HERE/F1-closed-loop-45-49.jsonl 45-49
[ -s $HERE/F1-closed-loop-25-29.jsonl ] || closed_loop $F1 $WORK/closed-loop-F1-25-29 $HERE/F1-closed-loop-25-29.jsonl 25-29

# 5. G2: G1 at F1's passes over its data (8614 steps; a budget long enough that the step count, not
#    the clock, ends it and sets the LR schedule), installed and run as G1
RUN=$WORK/G2-spatial-e2-more-layouts-equal-passes
[ -f $RUN/pipeline_summary.json ] || \
  .venv-train/bin/python -m wasd_train.pipeline --demos $DEMOS $EXTRA --out $RUN \
    --ar-only --init-from $E2/ar_target --lr 1e-3 --ema 0.999 --budget-minutes 150 --max-steps 8614 \
    --seed 0 --threads 2 > $WORK/G2-train.log 2>&1
install_ar_model $RUN $G2
ar_policy_toml "libero_spatial AR G2-ema (G1's data at F1's passes: 8614 steps; ema weights)" \
  "G2-ema: E2 warm-started on the 200 demos and the extra demos from init states 30-44, LR 1e-3," \
  "--ema 0.999, 8614 steps (results/more-layouts/run.sh); the moving average of the weights" > $G2/policy.toml
[ -s $G2/closed-loop.jsonl ] || closed_loop_and_summaries $G2 $WORK/closed-loop-G2 25-29,45-49

# 6. the tallies
.venv-sim/bin/python $HERE/summary.py > $HERE/summary.txt

# 7. open-loop replay of the first and last demo of each task file in DEMOS (the last held out) through E2, F1, G1, G2
replay_table $WORK $E2 $F1 $G1 $G2 > $HERE/replay-open-loop.txt
