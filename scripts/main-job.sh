#!/usr/bin/env bash
# The README's main job: install what is needed (ONNX Runtime from PyPI into .ort/), build the
# `wasd` binary, then decode the bundled recorded observations with the AR target and the
# speculative configurations side by side, printing latency, speedup, accepted length, target
# passes and deviation from AR.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/install-ort.sh
cargo build --release -q -p wasd
MODEL=${WASD_MAIN_MODEL:-tiny}
OBS=${WASD_MAIN_OBSERVATIONS:-fixtures/observations/tiny}
CONFIGS=(configs/${MODEL}-ar.toml configs/${MODEL}-exact-chain.toml configs/${MODEL}-exact-tree.toml configs/${MODEL}-rho10-tree.toml configs/${MODEL}-kerv-tree.toml)
EXISTING=()
for c in "${CONFIGS[@]}"; do [ -f "$c" ] && EXISTING+=("$c"); done
exec ./target/release/wasd bench --config "${EXISTING[@]}" --observations "$OBS" --repeat "${WASD_MAIN_REPEAT:-20}" "$@"
