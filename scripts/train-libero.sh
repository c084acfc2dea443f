#!/usr/bin/env bash
# Builds the LIBERO models of one suite from nothing, the way models/libero_<suite>/ was made:
#   1. scripted-expert demonstrations (resumable; skipped when enough are there),
#   2. every model of the training pipeline (VAE, AR target, WA target, no-video ablation, both
#      drafters; ONNX export with parity checks) under one compute budget,
#   3. the HeiSD retrieval store of the WA target.
# Usage: scripts/train-libero.sh libero_object|libero_spatial
# Knobs (environment): WASD_DEMOS (demos per task, default 50), WASD_BUDGET_MIN (default 180),
#   WASD_THREADS (torch threads, default 2; use 1 per suite when two suites train side by side),
#   WASD_DATA (default data/libero), WASD_MODELS (default models/<suite>), WASD_SEED (default 0).
# Demos come from init states 0-44 only; 45-49 are kept for the closed-loop evaluation.
set -euo pipefail
cd "$(dirname "$0")/.."
SUITE=${1:?usage: scripts/train-libero.sh libero_object|libero_spatial}
DEMOS=${WASD_DEMOS:-50}
BUDGET=${WASD_BUDGET_MIN:-180}
THREADS=${WASD_THREADS:-2}
DATA=${WASD_DATA:-data/libero}
OUT=${WASD_MODELS:-models/$SUITE}
SEED=${WASD_SEED:-0}
[ -x .venv-sim/bin/python ] || bash python/wasd-sim/install.sh
[ -x .venv-train/bin/python ] || { python3 -m venv .venv-train && .venv-train/bin/pip install -q -e "python/wasd-train[test]"; }

# 1. demonstrations (noise on the executed xyz, noise-free labels beside them)
.venv-sim/bin/python -m wasd_sim.collect --suite "$SUITE" --tasks 0-9 --episodes "$DEMOS" \
  --max-attempts 60 --noise 0.2 --init-states 0-44 --seed "$SEED" --out "$DATA"

# 2. models
.venv-train/bin/python -m wasd_train.pipeline --demos "$DATA/$SUITE" --out "$OUT" \
  --budget-minutes "$BUDGET" --seed "$SEED" --threads "$THREADS"

# 3. HeiSD store: world-biased keys of the first 5 demos of every task (kept small to commit)
.venv-train/bin/python -m wasd_train.retrieval_store --model "$OUT/wa_target" --world-bias \
  --demos "$DATA/$SUITE"/*.hdf5 --demos-per-file 5 --out "$OUT/retrieval_wa.wret" \
  > "$OUT/retrieval_wa.json"
