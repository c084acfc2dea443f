#!/usr/bin/env bash
# results/widen-e2 (README.md there): does capacity lift the LIBERO-Spatial AR target when nothing
# else changes? W2 = F1's recipe (results/round1-ablation: E2 warm-started on the 200 demos alone,
# LR 1e-3, --ema 0.999, 4860 steps, seed 0, 2 threads) with E2 widened 2x first
# (`wasd_train.pipeline --init-from --widen`: hidden 256, MLP 768, 8 heads / 4 kv heads; the same
# logits as E2 before the noise, checked). F1 and W2 differ only in width; their closed loops on
# the unseen init states 45-49 and 25-29 are paired with F1's runs on this VM type
# (results/more-layouts: the 2-core AMD EPYC VM).
#   1. the demos (the suite's collect command, two collectors; skipped where the files are complete)
#   2. W2's training (data/exp-widen-e2); --budget-minutes 150 so that the step count, not the
#      clock, ends the run and sets the LR schedule (~77 minutes alone on the EPYC VM)
#   3. the committed model directory (ONNX files not committed: .gitignore), its closed loop on
#      45-49, then 25-29 (two shards), summaries
#   4. F1 on init state 45 on this VM: do F1's committed EPYC episodes repeat here (pairing)?
#   5. summary.py: the tallies, Fisher's exact test against F1 (and E2, W1 where they ran here)
#   6. the open-loop replay of 20 of this VM's demos through E2, F1 and W2
# Needs .venv-train, .venv-sim (+ the wasd wheel: scripts/test-eval-smoke.sh).
set -euo pipefail
cd "$(dirname "$0")/../.."
HERE=results/widen-e2
D=results/fitting-single-task/diagnostics.py
SUITE=libero_spatial
DEMOS=data/libero/libero_spatial
source results/closed-loop-lib.sh
E2=results/ema/E2-spatial-dagger1-warm-ema-ema
F1=results/round1-ablation/F1-spatial-e2-demos-only-ema
W2=$HERE/W2-spatial-e2-widened-x2-f1-recipe-ema
WORK=data/exp-widen-e2
mkdir -p $WORK

# 1. the demos: 20 per task from init states 0-44 (resumable), as results/round1-ablation step 1
collect_demos data/libero $WORK $HERE/demos.json --noise 0.2

# 2. W2: E2 widened 2x, then F1's data, settings and step count
RUN=$WORK/W2-spatial-e2-widened-x2-f1-recipe
[ -f $RUN/pipeline_summary.json ] || \
  .venv-train/bin/python -m wasd_train.pipeline --demos $DEMOS --out $RUN \
    --ar-only --init-from $E2/ar_target --widen \
    --hidden 256 --intermediate 768 --heads 8 --kv-heads 4 \
    --lr 1e-3 --ema 0.999 --budget-minutes 150 --max-steps 4860 --seed 0 --threads 2 > $WORK/W2-train.log 2>&1

# 3. the committed model directory (the moving average, as F1's), closed loop, summaries
install_ar_model $RUN $W2
ar_policy_toml "libero_spatial AR W2-ema (E2 widened 2x to hidden 256, + F1's recipe; ema weights)" \
  "W2-ema: E2 widened 2x (--init-from --widen: hidden 256, MLP 768, 8 / 4 heads), then F1's recipe:" \
  "the 200 demos alone, LR 1e-3, --ema 0.999, 4860 steps (results/widen-e2/run.sh); the moving average" > $W2/policy.toml
[ -s $W2/closed-loop-45-49.jsonl ] || closed_loop $W2 $WORK/closed-loop-W2-45-49 $W2/closed-loop-45-49.jsonl 45-49
[ -s $W2/closed-loop-25-29.jsonl ] || closed_loop $W2 $WORK/closed-loop-W2-25-29 $W2/closed-loop-25-29.jsonl 25-29
cat $W2/closed-loop-45-49.jsonl $W2/closed-loop-25-29.jsonl > $W2/closed-loop.jsonl
.venv-sim/bin/python -m wasd_eval.report $W2/closed-loop.jsonl --out $W2/report.md
.venv-sim/bin/python $D per-task $W2/closed-loop.jsonl > $W2/per-task.txt
.venv-train/bin/python $D metrics $W2/ar_target > $W2/metrics.txt

# 4. F1's repeat check on this VM (its 45-49 and 25-29 episodes: results/more-layouts, sessions 28-29)
[ -s $HERE/F1-closed-loop-45-this-vm.jsonl ] || closed_loop $F1 $WORK/closed-loop-F1-45 $HERE/F1-closed-loop-45-this-vm.jsonl 45

# 5. the tallies
.venv-sim/bin/python $HERE/summary.py > $HERE/summary.txt

# 6. open-loop replay of the first and last demo of each task file (the last held out)
replay_table $WORK $E2 $F1 $W2 > $HERE/replay-open-loop.txt
