#!/usr/bin/env bash
# CI smoke of the Python side (~5 min on 2 cores, ~3 of them the Ray tests, once the Rust is built; a cold release build of
# the wheel adds ~3-9 min):
#   1.-2. the closed-loop environment: scripts/setup-sim.sh (.venv-sim via python/wasd-sim/install.sh,
#      maturin + wasd-eval editable, the `wasd` wheel of crates/py built with maturin build --release)
#   3. the bindings' tests (they compare against `wasd act --json`) and the evaluator's tests
#      (unit, closed-loop lossless check: AR vs exact tree, 20 steps; the grid on a two-node
#      local Ray cluster with a worker killed mid-episode, after installing the [ray] extra)
#   4. one task x one episode (30 steps) x {tiny-ar, tiny-exact-tree}, then the report
# Outputs: ${WASD_SMOKE_OUT:-target/eval-smoke}/{smoke.jsonl,report.md,accepted_vs_success.png}
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT="$(pwd)"
VENV="${WASD_SIM_VENV:-$ROOT/.venv-sim}"
PY="$VENV/bin/python"
OUT="${WASD_SMOKE_OUT:-$ROOT/target/eval-smoke}"
T0=$(date +%s)
step() { echo "== [eval-smoke +$(( $(date +%s) - T0 ))s] $*"; }

step "closed-loop environment: scripts/setup-sim.sh (sim venv, wasd-eval, the wasd wheel)"
WASD_SIM_VENV="$VENV" ./scripts/setup-sim.sh

TARGET="${CARGO_TARGET_DIR:-$ROOT/target}"
step "wasd CLI (reference for the binding tests)"
# Reuse a built CLI (./scripts/test.sh leaves target/debug/wasd) instead of a release build.
if [ -z "${WASD_BIN:-}" ]; then
  for b in "$TARGET/release/wasd" "$TARGET/debug/wasd"; do
    if [ -x "$b" ]; then WASD_BIN="$b"; break; fi
  done
fi
if [ -z "${WASD_BIN:-}" ]; then
  cargo build --release -q -p wasd
  WASD_BIN="$TARGET/release/wasd"
fi
export WASD_BIN
echo "using $WASD_BIN"

step "ray (the [ray] extra of wasd-eval) for the evaluator's Ray tests (tests/test_ray.py, ~3 min)"
"$PY" -m pip install -q --disable-pip-version-check -e "python/wasd-eval[ray]"

step "pytest: bindings + evaluator"
WASD_PY_SKIP_BUILD=1 "$PY" -m pytest -q crates/py/tests python/wasd-eval/tests

step "closed loop: libero_spatial task 0, episode 0, 30 steps, tiny-ar vs tiny-exact-tree"
mkdir -p "$OUT"
rm -f "$OUT/smoke.jsonl"
nice -n 10 "$PY" -m wasd_eval.run --suites libero_spatial --tasks 0 --episodes 0 --max-steps 30 \
  --configs configs/tiny-ar.toml configs/tiny-exact-tree.toml --out "$OUT/smoke.jsonl"
"$PY" -m wasd_eval.report "$OUT/smoke.jsonl" --out "$OUT/report.md" --png "$OUT/accepted_vs_success.png"
"$PY" - "$OUT/smoke.jsonl" <<'PYEOF'
import sys
from wasd_eval.run import read_records
rs = read_records(sys.argv[1])
assert [r["config"] for r in rs] == ["tiny-ar", "tiny-exact-tree"], rs
assert all(r["error"] is None and r["steps"] == 30 for r in rs), [r["error"] for r in rs]
assert rs[0]["actions_sha256"] == rs[1]["actions_sha256"], "exact verification changed the actions"
print(f"smoke ok: accepted length {rs[1]['accepted_length']:.2f}, "
      f"target passes/action {rs[0]['target_passes_per_action']:.1f} -> {rs[1]['target_passes_per_action']:.1f}")
PYEOF
step "done: $OUT/report.md"
