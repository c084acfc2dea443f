#!/usr/bin/env bash
# openpi's websocket policy protocol: `openpi-client` from PyPI (unmodified) against `wasd serve`
# (loopback only). Creates .venv-openpi, builds the release binary (or uses $WASD_BIN).
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/install-ort.sh
if [ ! -x .venv-openpi/bin/python ]; then
    python3 -m venv .venv-openpi
fi
# (openpi-client 0.1.2 imports typing_extensions without declaring it)
.venv-openpi/bin/pip install --quiet --disable-pip-version-check "openpi-client==0.1.2" "typing_extensions>=4.7"
if [ -z "${WASD_BIN:-}" ]; then
    cargo build --release -p wasd
    WASD_BIN="${CARGO_TARGET_DIR:-$PWD/target}/release/wasd"
fi
.venv-openpi/bin/python scripts/test_openpi_client.py "$WASD_BIN"
