#!/usr/bin/env bash
# The budgeted closed-loop LIBERO run over both suites through the Rust policy (Python bindings):
# every configuration of a suite runs the same episodes (init states, env seeds) one after the
# other, results are appended to JSONL as episodes finish (re-run the same command to resume),
# then wasd_eval.report writes the tables (per suite and mean over suites) and the plot into
# RUN_DIR/report.md and RUN_DIR/accepted_vs_success.png.
# Usage: scripts/closed-loop-libero.sh RUN_DIR [CONFIG_SUFFIX...]
#   CONFIG_SUFFIX picks configs/libero-<suite>-<suffix>.toml (default: the set below, AR first:
#   the speedup baseline).
# Knobs: WASD_EVAL_TASKS (default 0-9), WASD_EVAL_EPISODES (default 45-49: the init states the
#   demonstrations never used), WASD_EVAL_SUITES (default "libero_object libero_spatial"),
#   WASD_EVAL_SHARDS (processes per suite, default 1; all suites' processes run side by side).
set -euo pipefail
cd "$(dirname "$0")/.."
RUN=${1:?usage: scripts/closed-loop-libero.sh RUN_DIR [CONFIG_SUFFIX...]}
shift
SUFFIXES=("$@")
if [ ${#SUFFIXES[@]} -eq 0 ]; then
  SUFFIXES=(ar wa-ar wa-novideo-ar specvla-rho10 specvla-rho10-chain2 wa-specdec-rho5-chain2 wa-specdec-rho10
            wa-specdec-rho10-chain2 wa-specdec-rho15-chain2 wa-specdec-rho20-chain2 wa-kerv wa-heisd)
fi
TASKS=${WASD_EVAL_TASKS:-0-9}
EPISODES=${WASD_EVAL_EPISODES:-45-49}
read -r -a SUITES <<< "${WASD_EVAL_SUITES:-libero_object libero_spatial}"
SHARDS=${WASD_EVAL_SHARDS:-1}
PY=${WASD_EVAL_PYTHON:-.venv-sim/bin/python}
mkdir -p "$RUN"
pids=()
for suite in "${SUITES[@]}"; do
  short=${suite#libero_}
  cfgs=()
  for s in "${SUFFIXES[@]}"; do cfgs+=("configs/libero-$short-$s.toml"); done
  for ((i = 0; i < SHARDS; i++)); do
    "$PY" -m wasd_eval.run --suites "$suite" --tasks "$TASKS" --episodes "$EPISODES" \
      --configs "${cfgs[@]}" --out "$RUN/$suite.shard$i-of-$SHARDS.jsonl" --shard "$i/$SHARDS" \
      --no-progress > "$RUN/$suite.shard$i-of-$SHARDS.log" 2>&1 &
    pids+=($!)
  done
done
status=0
for p in "${pids[@]}"; do wait "$p" || status=1; done
"$PY" -m wasd_eval.report "$RUN"/*.jsonl --out "$RUN/report.md" --png "$RUN/accepted_vs_success.png"
exit $status
