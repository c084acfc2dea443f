#!/usr/bin/env bash
# results/ema (README.md there): does deploying an exponential moving average of the weights
# (wasd_train.pipeline --ema) instead of the last weights raise the AR target's closed-loop success?
# One training run exports both (ar_target = the average, ar_target_raw = the same run's last
# weights), so the comparison is paired: same data, same steps, same seed; only the averaging differs.
# E1: S3 (the best LIBERO-Spatial AR target, 7/50) warm-started on the 200 demos + DAgger rounds 1
# and 2 (S5's data: round 1 driven by S2 from init states 0-9, round 2 by S3 from 10-19), LR 1e-3
# (S4's), 100 min on 2 threads, --ema 0.999. Then both closed loops (10 tasks x init states 45-49,
# a fresh env per episode) and the Fisher tests against each other and against S3.
# Needs .venv-train, .venv-sim (+ the wasd wheel), the demos in data/libero and the DAgger rounds in
# data/dagger/libero_spatial (results/suite-ar-spatial/run.sh S3/S4/S5 blocks regenerate them).
set -euo pipefail
cd "$(dirname "$0")/../.."
HERE=results/ema
D=results/fitting-single-task/diagnostics.py
SUITE=libero_spatial
DEMOS=data/libero/libero_spatial
source results/closed-loop-lib.sh
S3=results/suite-ar-spatial/S3-spatial-dagger1-warm
RUN=data/exp-ema/E1-spatial-dagger12-warm-ema
E1=$HERE/E1-spatial-dagger12-warm-ema
[ -f $RUN/pipeline_summary.json ] || \
  .venv-train/bin/python -m wasd_train.pipeline --demos $DEMOS data/dagger/libero_spatial/round-1/libero_spatial \
    data/dagger/libero_spatial/round-2/libero_spatial --out $RUN --budget-minutes 100 --seed 0 --threads 2 \
    --ar-only --init-from $S3/ar_target --lr 1e-3 --ema 0.999
for arm in ema raw; do
  m=$E1-$arm
  mkdir -p $m
  src=$RUN/ar_target; [ $arm = raw ] && src=$RUN/ar_target_raw
  rm -rf $m/ar_target && cp -r $src $m/ar_target
  cp $RUN/pipeline.log $m/
  ar_policy_toml "libero_spatial AR E1-$arm (S3 + DAgger 1-2, warm start, --ema 0.999: $arm weights)" \
    "E1-$arm: S3 warm-started on the demos + DAgger rounds 1-2 with --ema 0.999 (results/ema/run.sh);" \
    "the $([ $arm = ema ] && echo "moving average of the weights" || echo "last weights, not averaged")" > $m/policy.toml
  [ -s $m/closed-loop.jsonl ] || closed_loop_and_summaries $m data/exp-ema/closed-loop-$arm
done
.venv-sim/bin/python $D fisher $E1-raw/closed-loop.jsonl $E1-ema/closed-loop.jsonl > $HERE/raw-vs-ema-fisher.txt
.venv-sim/bin/python $D compare $E1-raw/closed-loop.jsonl $E1-ema/closed-loop.jsonl > $HERE/raw-vs-ema-episodes.txt
for arm in ema raw; do
  .venv-sim/bin/python $D fisher $S3/closed-loop-fresh-env.jsonl $E1-$arm/closed-loop.jsonl > $HERE/S3-vs-E1-$arm-fisher.txt
done
# open-loop replay of the same 20 demos as results/suite-ar-spatial/S4-*/replay-open-loop.txt (the
# first and last demo of each task file; E1 trained on the first and held out the last)
{ echo "# .venv-sim/bin/python -m wasd_eval.replay --config $E1-<arm>/policy.toml --demos $DEMOS --per-file 2 --out data/exp-ema/replay-<model>.json"
  echo "# model  steps  xyz_mean_abs_err (normalized action units)  gripper_agreement"
  for arm in ema raw; do replay_line $E1-$arm data/exp-ema; done; } > $HERE/replay-open-loop.txt
