#!/usr/bin/env bash
# results/round1-ablation (README.md there): does DAgger round 1's data work against the AR target
# on round 1's own start states? E2 (results/ema: S3 continued on the 200 demos + DAgger round 1,
# which S2 drove from init states 0-9) succeeds less on 0-9 than on the demo-only init states 10-19
# (results/spatial-more-episodes steps 2, 4, 5). F1 = E2 warm-started on the demos alone, E3's and
# D1's settings and step count (LR 1e-3, --ema 0.999, seed 0, 2 threads, 4860 steps): the paired
# member of E3 (E2 + demos + round 1: results/continuation) and D1 (E2 + demos + rounds 1 and an
# E2-driven round 2: results/dagger-e2) with round 1 taken out. Then F1 and E3 in closed loop on
# round 1's init states 0-9 and the unseen 25-29, the episodes E2 ran on this machine.
#   1. the demos (the suite's collect command, two collectors; skipped where the files are complete)
#   2. F1's training (data/exp-round1-ablation)
#   3. the committed model directory, its closed loop on 0-9 and 25-29 (two shards), summaries
#   4. E3 on the same episodes (the control with round 1 kept)
#   5. summary.py: the tallies against E2's episodes, Fisher's exact test
#   6. the open-loop replay of 20 demos through E2, E3 and F1
#   7. F1 on the unseen 45-49, then summary.py again (step 8)
# Needs .venv-train, .venv-sim (+ the wasd wheel: scripts/test-eval-smoke.sh).
set -euo pipefail
cd "$(dirname "$0")/../.."
HERE=results/round1-ablation
D=results/fitting-single-task/diagnostics.py
SUITE=libero_spatial
DEMOS=data/libero/libero_spatial
source results/closed-loop-lib.sh
E2=results/ema/E2-spatial-dagger1-warm-ema-ema
E3=results/continuation/E3-spatial-e2-continued-ema
F1=$HERE/F1-spatial-e2-demos-only-ema
WORK=data/exp-round1-ablation
mkdir -p $WORK

# 1. the demos: 20 per task from init states 0-44 (resumable)
collect_demos data/libero $WORK $WORK/demos.json --noise 0.2
cp $WORK/demos.json $HERE/demos-this-vm.json

# 2. F1: E2 continued on the demos alone, E3's settings and step count
RUN=$WORK/F1-spatial-e2-demos-only
[ -f $RUN/pipeline_summary.json ] || \
  .venv-train/bin/python -m wasd_train.pipeline --demos $DEMOS --out $RUN \
    --ar-only --init-from $E2/ar_target --lr 1e-3 --ema 0.999 --budget-minutes 70 --max-steps 4860 \
    --seed 0 --threads 2 > $WORK/F1-train.log 2>&1

# 3. the committed model directory (the moving average, as E2's and E3's), closed loop, summaries
install_ar_model $RUN $F1
ar_policy_toml "libero_spatial AR F1-ema (E2 + the demos alone: ema weights)" \
  "F1-ema: E2 warm-started on the 200 demos alone (DAgger round 1 taken out), LR 1e-3, --ema 0.999," \
  "4860 steps (results/round1-ablation/run.sh); the moving average of the weights" > $F1/policy.toml
[ -s $F1/closed-loop.jsonl ] || closed_loop_and_summaries $F1 $WORK/closed-loop-F1 0-9,25-29

# 4. E3 (round 1 kept) on the same episodes
[ -s $HERE/E3-closed-loop.jsonl ] || closed_loop $E3 $WORK/closed-loop-E3 $HERE/E3-closed-loop.jsonl 0-9,25-29

# 5. the tallies
.venv-sim/bin/python $HERE/summary.py > $HERE/summary.txt

# 6. open-loop replay of the first and last demo of each task file (the last held out) through E2, E3, F1
replay_table $WORK $E2 $E3 $F1 > $HERE/replay-open-loop.txt

# 7. F1 on the unseen 45-49 (E2's and E3's 45-49 runs: results/continuation, AMD EPYC VM)
[ -s $F1/closed-loop-45-49.jsonl ] || closed_loop $F1 $WORK/closed-loop-F1-45-49 $F1/closed-loop-45-49.jsonl 45-49

# 8. the tallies again, with step 7
.venv-sim/bin/python $HERE/summary.py > $HERE/summary.txt
