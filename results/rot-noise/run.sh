#!/usr/bin/env bash
# results/rot-noise (README.md there): LIBERO-Object demos with rotation noise on the expert's
# executed actions, their summary and tilt; then R1: O1's recipe on them, and its closed loop.
# Needs .venv-sim (python/wasd-sim/install.sh) and, for R1, .venv-train and the wasd wheel.
set -euo pipefail
cd "$(dirname "$0")/../.."
HERE=results/rot-noise
D=results/fitting-single-task/diagnostics.py
mkdir -p data/exp-rot
# the probe (expert episodes with rotation noise, no rendering)
{ echo "# .venv-sim/bin/python results/rot-noise/probe.py libero_object 0.3 0.9 0,4 3   (session 14, Xeon VM, beside a training run)"
  .venv-sim/bin/python $HERE/probe.py libero_object 0.3 0.9 0,4 3 2>/dev/null | grep "^sig"; } > $HERE/probe-object-0.3.txt
# --- demos (session 14, Xeon VM, ~40 min beside a CI run): O1's collection command + --rot-noise 0.3
for t in 0-4 5-9; do
  .venv-sim/bin/python -m wasd_sim.collect --suite libero_object --tasks $t --episodes 20 --max-attempts 60 \
    --noise 0.2 --rot-noise 0.3 --init-states 0-44 --seed 0 --out data/libero-rot > data/exp-rot/collect-$t.log 2>&1 &
done; wait
.venv-sim/bin/python -m wasd_sim.collect --suite libero_object --out data/libero-rot --summary-only \
  --summary $HERE/demos-object-rot0.3-summary.json > /dev/null
{ echo "# diagnostics.py tilt data/libero-rot/libero_object   (demos with --rot-noise 0.3)"
  .venv-sim/bin/python $D tilt data/libero-rot/libero_object; } > $HERE/tilt-demos-object-rot0.3.txt
# --- R1 (session 15, Xeon VM, alone but for ~10 min of test runs early on): O1's recipe from
# scratch on these demos, then the closed loop as in ../suite-ar-object/run.sh
SUITE=libero_object
DEMOS=data/libero-rot/libero_object
source results/closed-loop-lib.sh
.venv-train/bin/python -m wasd_train.pipeline --demos data/libero-rot/libero_object --out data/exp-rot/R1-object-rot-ar-100min \
  --ar-only --budget-minutes 100 --threads 2 --seed 0 > data/exp-rot/R1-train.log
R1=$HERE/R1-object-rot-ar-100min   # policy.toml committed there (dir = "ar_target")
rm -rf $R1/ar_target && cp -r data/exp-rot/R1-object-rot-ar-100min/ar_target $R1/
cp data/exp-rot/R1-object-rot-ar-100min/pipeline.log $R1/
closed_loop_and_summaries $R1 data/exp-rot/R1
O1=results/suite-ar-object/O1-object-ar-100min
.venv-sim/bin/python $D fisher $O1/closed-loop.jsonl $R1/closed-loop.jsonl > $R1/O1-vs-R1-fisher.txt
.venv-sim/bin/python $D tilt $R1/closed-loop.jsonl > $R1/tilt.txt
python3 results/suite-ar-object/summaries.py receptacle $R1/closed-loop.jsonl > $R1/receptacle-distance.txt
