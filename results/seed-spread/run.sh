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
#   4. seeds 2 and 3 (session 31): F1's command with --seed 2 / 3, each closed loop on the unseen
#      45-49, then 25-29 (two shards each; SEEDS and EPISODE_GROUPS pick a part), summaries
#   5. summary.py: the tallies, Fisher's exact test, shared successes, the recipe's mean and spread
# Needs .venv-train, .venv-sim (+ the wasd wheel: scripts/test-eval-smoke.sh).
set -euo pipefail
cd "$(dirname "$0")/../.."
HERE=results/seed-spread
D=results/fitting-single-task/diagnostics.py
SUITE=libero_spatial
DEMOS=data/libero/libero_spatial
source results/closed-loop-lib.sh
S1=$HERE/F1s1-spatial-e2-demos-only-seed1-ema
WORK=data/exp-seed-spread
mkdir -p $WORK

# 1. the demos: 20 per task from init states 0-44 (resumable), as results/round1-ablation step 1
for part in 0-4 5-9; do
  .venv-sim/bin/python -m wasd_sim.collect --suite $SUITE --tasks $part --episodes 20 --max-attempts 60 \
    --noise 0.2 --init-states 0-44 --seed 0 --out data/libero > $WORK/collect-$part.log 2>&1 &
done; wait

# 2. F1s1: F1's exact command but --seed 1 (steps 2-3 are skipped when SEEDS names step 4's seeds:
# on a fresh VM they would retrain F1s1, whose ONNX files are not committed)
if [ -z "${SEEDS:-}" ]; then
  RUN=$WORK/F1s1-spatial-e2-demos-only-seed1
  train_from_e2 $DEMOS $RUN $WORK/F1s1-train.log --budget-minutes 70 --max-steps 4860 --seed 1

  # 3. the committed model directory (the moving average, as F1's), closed loop on 45-49, summaries
  install_ar_model $RUN $S1
  ar_policy_toml "libero_spatial AR F1s1-ema (F1's recipe, --seed 1: ema weights)" \
    "F1s1-ema: E2 warm-started on the 200 demos alone, LR 1e-3, --ema 0.999, 4860 steps, --seed 1" \
    "(results/seed-spread/run.sh); the moving average of the weights" > $S1/policy.toml
  [ -s $S1/closed-loop.jsonl ] || closed_loop_and_summaries $S1 $WORK/closed-loop-F1s1 45-49
fi

# 4. seeds 2 and 3: the same command and model directory layout, closed loop on 45-49 and 25-29.
# --budget-minutes 300, not F1's 70: the LR schedule's position is the larger of steps / 4860 and
# seconds / the stage's time budget (wasd_train.pipeline.Clock), so the budget must stay far from
# binding for the schedule to be F1's. 70 minutes gives the AR stage 3683 s: F1 and F1s1 took
# ~1410 s; on session 31's VM (0.9-1.1 s per step) the clock would have driven the schedule and
# stopped the run early, and even 120 (6330 s) let the clock lead. 300 keeps the steps in charge
# up to ~3.2 s per step.
for SEED in ${SEEDS:-2 3}; do  # SEEDS="2" runs that one alone (and skips steps 2-3)
  RUN=$WORK/F1s$SEED-spatial-e2-demos-only-seed$SEED
  M=$HERE/F1s$SEED-spatial-e2-demos-only-seed$SEED-ema
  train_from_e2 $DEMOS $RUN $WORK/F1s$SEED-train.log --budget-minutes 300 --max-steps 4860 --seed $SEED
  install_ar_model $RUN $M
  ar_policy_toml "libero_spatial AR F1s$SEED-ema (F1's recipe, --seed $SEED: ema weights)" \
    "F1s$SEED-ema: E2 warm-started on the 200 demos alone, LR 1e-3, --ema 0.999, 4860 steps, --seed $SEED" \
    "(results/seed-spread/run.sh); the moving average of the weights" > $M/policy.toml
  # EPISODE_GROUPS=45-49 runs the first group only
  closed_loop_groups_and_summaries $M $WORK/closed-loop-F1s$SEED "${EPISODE_GROUPS:-45-49 25-29}"
done

# 5. the tallies
.venv-sim/bin/python $HERE/summary.py > $HERE/summary.txt
