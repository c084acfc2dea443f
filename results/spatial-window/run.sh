#!/usr/bin/env bash
# results/spatial-window (README.md there): the bundled LIBERO-Spatial set's drafters re-distilled
# with --drafter-prompt-window 8 (each drafter prefills only the prompt's last 8 rows), then the
# closed loop with them verified as a chain of 2 (results/verify-shape: the cheapest verification
# on these CPU models) against the bundled configurations (10-node tree, whole-prompt drafters).
#   1. wasd_train.pipeline --targets-from models/libero_spatial: the targets as they are, only the
#      two drafters trained, 22-min budget (~550 s per drafter, the seconds the bundled ones got),
#      on the bundled set's own data (the 200 demos + E2's DAgger round 1); committed in drafters/w8.
#   2. success: Spec-VLA rho = 10 and WA-SpecDec rho = 10 with the w8 chain 2, and exact
#      verification with it (lossless: every episode's executed actions must equal AR's), on the
#      10 tasks x init states 45-49, two shards (closed-loop/).
#   3. latency side by side: AR, WA AR, the bundled rho = 10 trees and these chains on init state 45
#      of every task, one run, the machine to itself (side-by-side/).
# Needs .venv-train, .venv-sim (wasd_eval + a wasd wheel built with prompt_window support:
# scripts/test-eval-smoke.sh), the data (results/e2-set/run.sh step 1 / results/continuation/run.sh).
set -euo pipefail
cd "$(dirname "$0")/../.."
HERE=results/spatial-window
W=data/exp-spatial-window
SUITE=libero_spatial
mkdir -p $W
# 1. the windowed drafters
if [ ! -f $W/w8/pipeline_summary.json ]; then
  .venv-train/bin/python -m wasd_train.pipeline \
    --demos data/libero/libero_spatial data/dagger/libero_spatial/round-1/libero_spatial \
    --targets-from models/libero_spatial --out $W/w8 --budget-minutes 22 --seed 0 --threads 2 \
    --drafter-prompt-window 8 > $W/w8.log 2>&1
fi
mkdir -p $HERE/drafters/w8
for dr in drafter_ar drafter_wa; do rm -rf $HERE/drafters/w8/$dr && cp -r $W/w8/$dr $HERE/drafters/w8/; done
cp $W/w8/pipeline.log $HERE/drafters/w8/
# 2. success on the 50 unseen episodes (parts in $W/closed-loop-{0,1}.jsonl; resumable)
D=results/fitting-single-task/diagnostics.py
source results/closed-loop-lib.sh
mkdir -p $HERE/closed-loop
closed_loop_configs $W/closed-loop $HERE/closed-loop/libero_spatial.jsonl 45-49 \
  $HERE/specvla-rho10-chain2-w8.toml $HERE/wa-specdec-rho10-chain2-w8.toml $HERE/exact-chain2-w8.toml
.venv-sim/bin/python -m wasd_eval.report $HERE/closed-loop/libero_spatial.jsonl --out $HERE/closed-loop/report.md
# 3. latency side by side on init state 45 of every task, every config in one run
mkdir -p $HERE/side-by-side
closed_loop_configs $W/side-by-side $HERE/side-by-side/libero_spatial.jsonl 45 \
  configs/libero-spatial-ar.toml configs/libero-spatial-specvla-rho10.toml $HERE/specvla-rho10-chain2-bundled.toml \
  $HERE/specvla-rho10-chain2-w8.toml $HERE/exact-chain2-w8.toml configs/libero-spatial-wa-ar.toml \
  configs/libero-spatial-wa-specdec-rho10.toml $HERE/wa-specdec-rho10-chain2-bundled.toml $HERE/wa-specdec-rho10-chain2-w8.toml
.venv-sim/bin/python -m wasd_eval.report $HERE/side-by-side/libero_spatial.jsonl --out $HERE/side-by-side/report.md
# 4. the lossless and determinism checks, success against the bundled grid (Fisher), stage times
.venv-sim/bin/python $HERE/summary.py > $HERE/summary.txt
