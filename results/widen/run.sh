#!/usr/bin/env bash
# results/widen (README.md there): does the LIBERO-Spatial AR target gain from capacity? W1 = F1
# (results/round1-ablation, hidden 128) widened 2x by `wasd_train.pipeline --init-from --widen`
# (hidden 256, MLP 768, 8 heads / 4 kv heads: the same logits before the noise, checked), then
# trained on G1's 344 demos (results/more-layouts) with F1's settings (LR 1e-3, --ema 0.999, seed
# 0, 2 threads) for at most 2430 steps or a 35-minute budget (~31 minutes of training), whichever
# ends first: a pilot, at most 0.28x G2's passes over the data (a session's time). Then its
# closed loop on the unseen init states 45-49, paired with F1, G1 and G2 on the same episodes on
# this machine (results/more-layouts).
#   1. W1's training (data/exp-widen; the demos of results/more-layouts/run.sh step 1)
#   2. the committed model directory, its closed loop on 45-49 (two shards), summaries
#   3. summary.py: the tallies, Fisher's exact test against F1, G1, G2
#   4. the open-loop replay of results/more-layouts' 20 demos through W1
# Needs .venv-train, .venv-sim (+ the wasd wheel: scripts/test-eval-smoke.sh).
set -euo pipefail
cd "$(dirname "$0")/../.."
HERE=results/widen
D=results/fitting-single-task/diagnostics.py
SUITE=libero_spatial
DEMOS=data/libero/libero_spatial
EXTRA=data/libero-extra/libero_spatial
source results/closed-loop-lib.sh
F1=results/round1-ablation/F1-spatial-e2-demos-only-ema
W1=$HERE/W1-spatial-f1-widened-x2-ema
WORK=data/exp-widen
mkdir -p $WORK

# 1. W1: F1 widened 2x, trained on both demo sets
RUN=$WORK/W1-spatial-f1-widened-x2
[ -f $RUN/pipeline_summary.json ] || \
  .venv-train/bin/python -m wasd_train.pipeline --demos $DEMOS $EXTRA --out $RUN \
    --ar-only --init-from $F1/ar_target --widen \
    --hidden 256 --intermediate 768 --heads 8 --kv-heads 4 \
    --lr 1e-3 --ema 0.999 --budget-minutes 35 --max-steps 2430 --seed 0 --threads 2 > $WORK/W1-train.log 2>&1

# 2. the committed model directory (the moving average), closed loop on 45-49, summaries
install_ar_model $RUN $W1
ar_policy_toml "libero_spatial AR W1-ema (F1 widened 2x to hidden 256, + G1's demos; ema weights)" \
  "W1-ema: F1 widened 2x (--init-from --widen: hidden 256, MLP 768, 8 / 4 heads) and trained on the 200 demos" \
  "and the extra demos from init states 30-44, LR 1e-3, --ema 0.999, <= 2430 steps or a 35-minute budget" \
  "(results/widen/run.sh); the moving average of the weights" > $W1/policy.toml
[ -s $W1/closed-loop.jsonl ] || closed_loop_and_summaries $W1 $WORK/closed-loop-W1 45-49

# 3. the tallies
.venv-sim/bin/python $HERE/summary.py > $HERE/summary.txt

# 4. open-loop replay (results/more-layouts' table holds E2, F1, G1, G2 on the same demos)
replay_table data/exp-more-layouts $W1 > $HERE/replay-open-loop.txt
