#!/usr/bin/env bash
# One command for the closed-loop environment (.venv-sim): everything `wasd_eval.run`,
# `wasd_sim.collect`, `wasd_eval.dagger`, `wasd_eval.calibrate_skip` and the closed-loop scripts need.
#   1. the simulation venv: python/wasd-sim/install.sh (Debian EGL packages, LIBERO / robosuite /
#      MuJoCo pinned; idempotent, quick when installed) and ONNX Runtime (scripts/install-ort.sh)
#   2. maturin, matplotlib and wasd-eval (editable) in it
#   3. the `wasd` Python bindings: the wheel of crates/py built with `maturin build --release`
#      (a cold release build takes ~3-9 min on 2 cores; cargo reuses it afterwards) and installed
# Usage: scripts/setup-sim.sh        (then e.g. .venv-sim/bin/python -m wasd_eval.run --help)
# Knobs (environment): WASD_SIM_VENV (default <repo>/.venv-sim), CARGO_TARGET_DIR (default target).
# About 2.2 GB for the venv (python/wasd-sim/install.sh checks the disk first).
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT="$(pwd)"
VENV="${WASD_SIM_VENV:-$ROOT/.venv-sim}"
PY="$VENV/bin/python"
TARGET="${CARGO_TARGET_DIR:-$ROOT/target}"

bash python/wasd-sim/install.sh
./scripts/install-ort.sh
"$PY" -m pip install -q --disable-pip-version-check "maturin>=1.7,<2" "matplotlib>=3.7"
"$PY" -m pip install -q --disable-pip-version-check --no-deps -e python/wasd-eval

echo "[setup-sim] wheel: maturin build --release (crates/py) + pip install into $VENV"
rm -f "$TARGET"/wheels/wasd_py-*.whl
(cd crates/py && "$VENV/bin/maturin" build --release --quiet --out "$TARGET/wheels" -i "$PY")
"$PY" -m pip install -q --disable-pip-version-check --force-reinstall --no-deps "$TARGET"/wheels/wasd_py-*.whl
"$PY" -c "import wasd, wasd_eval, wasd_sim"
echo "[setup-sim] ready: $VENV (wasd, wasd_eval, wasd_sim)"
