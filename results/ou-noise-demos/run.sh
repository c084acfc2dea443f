#!/usr/bin/env bash
# results/ou-noise-demos (README.md there): do demos whose executed xyz drifts off the expert's path
# (Ornstein-Uhlenbeck noise, std 0.3, step correlation 0.9: results/ou-noise-probe measured the
# drift at 1.6 cm mean / 4.1 cm max median path deviation, near F1's failed closed-loop episodes'
# 4.3 / 7.3 cm, where the usual independent 0.2 noise stays at 0.8 / 2.1) teach the AR target to
# steer back? U1 = F1's recipe (results/round1-ablation: E2 warm-started on 200 demos alone,
# LR 1e-3, --ema 0.999, 4860 steps, seed 0, 2 threads) on 200 such demos instead of the usual ones.
#   1. the demos: 20 per task from init states 0-44, --noise 0.3 --noise-rho 0.9 (two collectors,
#      resumable) into data/libero-ou; their summary (demos.json: expert success per task)
#   2. U1's training (data/exp-ou-noise-demos); --budget-minutes 300 so that the step count, not
#      the clock, ends the run and sets the LR schedule (results/seed-spread/run.sh step 4)
#   3. the committed model directory (ONNX files not committed: .gitignore), its closed loop on the
#      unseen 45-49, then 25-29 (two shards; EPISODE_GROUPS=45-49 runs the first only), summaries
#   4. summary.py: the tallies against F1, F1s1 and W2 on the same episodes, Fisher's exact test
#   5. probe.py --policy: U1's closed-loop path deviation from the noise-free expert on LIBERO-
#      Spatial x init states 0-2, as F1's line in results/ou-noise-probe, and F1's again on this VM
#      (PROBE=0 skips both)
#   6. the open-loop replay of 20 of these demos (first and last of each task file) through F1 and U1
# Needs .venv-train, .venv-sim (+ the wasd wheel: scripts/test-eval-smoke.sh).
set -euo pipefail
cd "$(dirname "$0")/../.."
HERE=results/ou-noise-demos
D=results/fitting-single-task/diagnostics.py
SUITE=libero_spatial
DEMOS=data/libero-ou/libero_spatial
source results/closed-loop-lib.sh
U1=$HERE/U1-spatial-e2-ou-demos-ema
F1=results/round1-ablation/F1-spatial-e2-demos-only-ema
WORK=data/exp-ou-noise-demos
mkdir -p $WORK

# 1. the demos (the usual collect command but for the noise: results/seed-spread step 1)
collect_demos data/libero-ou $WORK $HERE/demos.json --noise 0.3 --noise-rho 0.9

# 2. U1: F1's exact command on these demos (F1's --budget-minutes was 70; see above)
RUN=$WORK/U1-spatial-e2-ou-demos
train_from_e2 $DEMOS $RUN $WORK/U1-train.log --budget-minutes 300 --max-steps 4860 --seed 0

# 3. the committed model directory (the moving average, as F1's), closed loop, summaries
ar_model_closed_loop $RUN $U1 $WORK/closed-loop-U1 \
  "libero_spatial AR U1-ema (F1's recipe on OU-noise demos: ema weights)" \
  "U1-ema: E2 warm-started on 200 demos with OU xyz noise (0.3, rho 0.9) alone, LR 1e-3, --ema 0.999," \
  "4860 steps, seed 0 (results/ou-noise-demos/run.sh); the moving average of the weights"

# 4. the tallies
.venv-sim/bin/python $HERE/summary.py > $HERE/summary.txt

# 5. the closed-loop path deviation (results/ou-noise-probe/probe.py, as its F1 line)
[ "${PROBE:-1}" = 0 ] || [ -s $HERE/probe-policy-U1.jsonl ] || \
  .venv-sim/bin/python results/ou-noise-probe/probe.py --tasks 0-9 --init-states 0-2 --policy $U1/policy.toml --out $HERE/probe-policy-U1.jsonl \
    > $WORK/probe-U1.log
# F1's line again on this VM (its committed one is from session 31's VM): does the probe repeat?
[ "${PROBE:-1}" = 0 ] || [ -s $HERE/probe-policy-F1-this-vm.jsonl ] || \
  .venv-sim/bin/python results/ou-noise-probe/probe.py --tasks 0-9 --init-states 0-2 --policy $F1/policy.toml --out $HERE/probe-policy-F1-this-vm.jsonl \
    > $WORK/probe-F1.log

# 6. open-loop replay of the first and last demo of each task file (the last held out)
replay_table $WORK $F1 $U1 > $HERE/replay-open-loop.txt
