#!/usr/bin/env bash
# results/ema (README.md there): does deploying an exponential moving average of the weights
# (wasd_train.pipeline --ema) instead of the last weights raise the AR target's closed-loop success?
# One training run exports both (ar_target = the average, ar_target_raw = the same run's last
# weights), so the comparison is paired: same data, same steps, same seed; only the averaging differs.
# E1: S3 (the best LIBERO-Spatial AR target, 7/50) warm-started on the 200 demos + DAgger rounds 1
# and 2 (S5's data: round 1 driven by S2 from init states 0-9, round 2 by S3 from 10-19), LR 1e-3
# (S4's), 100 min on 2 threads, --ema 0.999. Then both closed loops (10 tasks x init states 45-49,
# a fresh env per episode) and the Fisher tests against each other and against S3.
# E2 (the control): the same from S3 on S3's own data (demos + round 1), E1's 13441 steps.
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
DAG=data/dagger/libero_spatial

# One run's two exports as committed model directories $HERE/<NAME>-{ema,raw} (policy.toml, the
# training log), each with its closed loop and summaries. WHAT: the run in the config's name, HOW:
# the run in the config's comment, ARMS: which exports (default both).
arms() {
  local run=$1 name=$2 what=$3 how=$4 arm m src
  for arm in ${5:-ema raw}; do
    m=$HERE/$name-$arm
    mkdir -p $m
    src=$run/ar_target; [ $arm = raw ] && src=$run/ar_target_raw
    rm -rf $m/ar_target && cp -r $src $m/ar_target
    cp $run/pipeline.log $m/
    ar_policy_toml "libero_spatial AR ${name%%-*}-$arm ($what: $arm weights)" \
      "${name%%-*}-$arm: $how (results/ema/run.sh);" \
      "the $([ $arm = ema ] && echo "moving average of the weights" || echo "last weights, not averaged")" > $m/policy.toml
    [ -s $m/closed-loop.jsonl ] || closed_loop_and_summaries $m data/exp-ema/closed-loop-${name%%-*}-$arm
  done
}

# E1: S3 + DAgger rounds 1 and 2 (S5's data)
RUN=data/exp-ema/E1-spatial-dagger12-warm-ema
E1=$HERE/E1-spatial-dagger12-warm-ema
[ -f $RUN/pipeline_summary.json ] || \
  .venv-train/bin/python -m wasd_train.pipeline --demos $DEMOS $DAG/round-1/libero_spatial \
    $DAG/round-2/libero_spatial --out $RUN --budget-minutes 100 --seed 0 --threads 2 \
    --ar-only --init-from $S3/ar_target --lr 1e-3 --ema 0.999
arms $RUN E1-spatial-dagger12-warm-ema "S3 + DAgger 1-2, warm start, --ema 0.999" \
  "S3 warm-started on the demos + DAgger rounds 1-2 with --ema 0.999"
.venv-sim/bin/python $D fisher $E1-raw/closed-loop.jsonl $E1-ema/closed-loop.jsonl > $HERE/raw-vs-ema-fisher.txt
.venv-sim/bin/python $D compare $E1-raw/closed-loop.jsonl $E1-ema/closed-loop.jsonl > $HERE/raw-vs-ema-episodes.txt
for arm in ema raw; do
  .venv-sim/bin/python $D fisher $S3/closed-loop-fresh-env.jsonl $E1-$arm/closed-loop.jsonl > $HERE/S3-vs-E1-$arm-fisher.txt
done

# E2, the control: E1's settings (capped at its 13441 steps) on S3's own data, the demos + round 1 only.
# If E2 also falls from S3's 7/50, further training from S3 is what loses; if it holds, round 2 is.
RUN2=data/exp-ema/E2-spatial-dagger1-warm-ema
E2=$HERE/E2-spatial-dagger1-warm-ema
[ -f $RUN2/pipeline_summary.json ] || \
  .venv-train/bin/python -m wasd_train.pipeline --demos $DEMOS $DAG/round-1/libero_spatial --out $RUN2 \
    --ar-only --init-from $S3/ar_target --lr 1e-3 --ema 0.999 --budget-minutes 100 --max-steps 13441 \
    --seed 0 --threads 2
# (the average only: session 17 had the time for one closed loop of E2; ar_target_raw stays in $RUN2)
arms $RUN2 E2-spatial-dagger1-warm-ema "S3 + DAgger 1 (its own data), warm start, --ema 0.999" \
  "S3 warm-started on its own data, the demos + DAgger round 1, with --ema 0.999" ema
for arm in ema; do
  .venv-sim/bin/python $D fisher $S3/closed-loop-fresh-env.jsonl $E2-$arm/closed-loop.jsonl > $HERE/S3-vs-E2-$arm-fisher.txt
  .venv-sim/bin/python $D fisher $E1-$arm/closed-loop.jsonl $E2-$arm/closed-loop.jsonl > $HERE/E1-vs-E2-$arm-fisher.txt
done
# how the DAgger drivers fail (S2 drove round 1, S3 round 2): standing still, and whether holding the bowl
for r in 1 2; do .venv-sim/bin/python $D stalls $DAG/round-$r/libero_spatial > $HERE/stalls-dagger-round$r.txt; done

# open-loop replay of the same 20 demos as results/suite-ar-spatial/S4-*/replay-open-loop.txt (the
# first and last demo of each task file; E1 and E2 trained on the first and held out the last)
{ echo "# .venv-sim/bin/python -m wasd_eval.replay --config $HERE/<model>/policy.toml --demos $DEMOS --per-file 2 --out data/exp-ema/replay-<model>.json"
  echo "# model  steps  xyz_mean_abs_err (normalized action units)  gripper_agreement"
  for m in $E1-ema $E1-raw $E2-ema; do replay_line $m data/exp-ema; done; } > $HERE/replay-open-loop.txt
