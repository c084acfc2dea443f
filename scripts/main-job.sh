#!/usr/bin/env bash
# The README's main job: install what is needed (ONNX Runtime from PyPI into .ort/), build the
# `wasd` binary, then decode the bundled recorded LIBERO-Object observations with the bundled
# default models (models/libero_object) under AR and the speculative configurations side by
# side, printing latency, speedup, accepted length, target passes and deviation from AR.
#   WASD_MAIN_CONFIGS="a.toml b.toml" / WASD_MAIN_OBSERVATIONS=dir / WASD_MAIN_REPEAT=n override.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/install-ort.sh
cargo build --release -q -p wasd
DEFAULT="configs/libero-object-ar.toml configs/libero-object-specvla-rho10.toml \
configs/libero-object-specvla-rho10-chain2.toml configs/libero-object-wa-ar.toml \
configs/libero-object-wa-exact-tree.toml configs/libero-object-wa-specdec-rho10.toml \
configs/libero-object-wa-specdec-rho10-chain2.toml"
read -r -a CONFIGS <<< "${WASD_MAIN_CONFIGS:-$DEFAULT}"
OBS=${WASD_MAIN_OBSERVATIONS:-fixtures/observations/libero_object}
exec ./target/release/wasd bench --config "${CONFIGS[@]}" --observations "$OBS" --repeat "${WASD_MAIN_REPEAT:-10}" "$@"
