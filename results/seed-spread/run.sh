#!/usr/bin/env bash
# results/seed-spread (README.md there): how far apart do two runs of one recipe land? F1s1 = F1's
# recipe (results/round1-ablation: E2 warm-started on the 200 demos alone, LR 1e-3, --ema 0.999,
# 4860 steps, 2 threads) with --seed 1, which since session 30 reaches the AR stage's batch order,
# image shifts and input-token noise (before, every seed drew the same batches). Then its closed
# loop on the unseen init states 45-49, against F1 (seed 0, the session-27 Xeon's demos) and W2
# (results/widen-e2: this VM's demos) on the same episodes on this VM type (AMD EPYC).
#   1. the demos (the suite's collect command, two collectors; skipped where the files are complete)
#   2. F1s1's training (data/exp-seed-spread)
#   3. the committed model directory (ONNX files not committed: .gitignore), its closed loop on
#      45-49 (two shards), summaries
#   4. summary.py: the tallies, Fisher's exact test, shared successes
# Needs .venv-train, .venv-sim (+ the wasd wheel: scripts/test-eval-smoke.sh).
set -euo pipefail
cd "$(dirname "$0")/../.."
HERE=results/seed-spread
D=results/fitting-single-task/diagnostics.py
SUITE=libero_spatial
DEMOS=data/libero/libero_spatial
source results/closed-loop-lib.sh
E2=results/ema/E2-spatial-dagger1-warm-ema-ema
S1=$HERE/F1s1-spatial-e2-demos-only-seed1-ema
WORK=data/exp-seed-spread
mkdir -p $WORK

# 1. the demos: 20 per task from init states 0-44 (resumable), as results/round1-ablation step 1
for part in 0-4 5-9; do
  .venv-sim/bin/python -m wasd_sim.collect --suite $SUITE --tasks $part --episodes 20 --max-attempts 60 \
    --noise 0.2 --init-states 0-44 --seed 0 --out data/libero > $WORK/collect-$part.log 2>&1 &
done; wait

# 2. F1s1: F1's exact command but --seed 1
RUN=$WORK/F1s1-spatial-e2-demos-only-seed1
[ -f $RUN/pipeline_summary.json ] || \
  .venv-train/bin/python -m wasd_train.pipeline --demos $DEMOS --out $RUN \
    --ar-only --init-from $E2/ar_target --lr 1e-3 --ema 0.999 --budget-minutes 70 --max-steps 4860 \
    --seed 1 --threads 2 > $WORK/F1s1-train.log 2>&1

# 3. the committed model directory (the moving average, as F1's), closed loop on 45-49, summaries
install_ar_model $RUN $S1
ar_policy_toml "libero_spatial AR F1s1-ema (F1's recipe, --seed 1: ema weights)" \
  "F1s1-ema: E2 warm-started on the 200 demos alone, LR 1e-3, --ema 0.999, 4860 steps, --seed 1" \
  "(results/seed-spread/run.sh); the moving average of the weights" > $S1/policy.toml
[ -s $S1/closed-loop.jsonl ] || closed_loop_and_summaries $S1 $WORK/closed-loop-F1s1 45-49

# 4. the tallies
.venv-sim/bin/python $HERE/summary.py > $HERE/summary.txt
