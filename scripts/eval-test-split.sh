#!/usr/bin/env bash
# The bundled AR targets' closed-loop success on the TEST split: 10 tasks x init states 30-39 per
# suite (100 episodes each). Run once per released model; never used to choose anything.
# Needs the closed-loop environment (./scripts/setup-sim.sh). Resumable: rerun to continue.
# ~30-60 min per suite and config on a 2-core machine with both shards running.
#   OUT=dir (default runs/test-split), SUITES="libero_object libero_spatial", SHARDS=2,
#   CONFIGS="ar" (config suffixes: configs/libero-<suite>-<suffix>.toml, run one after the other on
#   the same episodes; e.g. the rho sweep: CONFIGS="specvla-rho5-chain2 wa-specdec-rho5-chain2 ...")
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${WASD_SIM_VENV:-.venv-sim}/bin/python
OUT=${OUT:-runs/test-split}
SHARDS=${SHARDS:-2}
mkdir -p "$OUT"
for suite in ${SUITES:-libero_object libero_spatial}; do
  short=${suite#libero_}
  cfgs=()
  for c in ${CONFIGS:-ar}; do cfgs+=("configs/libero-$short-$c.toml"); done
  pids=()
  for ((i = 0; i < SHARDS; i++)); do
    "$PY" -m wasd_eval.run --suites "$suite" --tasks 0-9 --episodes 30-39 \
      --configs "${cfgs[@]}" --shard "$i/$SHARDS" --no-progress \
      --out "$OUT/$suite.shard$i.jsonl" > "$OUT/$suite.shard$i.log" 2>&1 &
    pids+=($!)
  done
  for p in "${pids[@]}"; do wait "$p"; done
  "$PY" -m wasd_eval.report "$OUT/$suite".shard*.jsonl --out "$OUT/$suite-report.md" \
    --png "$OUT/$suite-accepted_vs_success.png"
done
echo "reports: $OUT/*-report.md"
