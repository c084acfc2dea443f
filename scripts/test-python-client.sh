#!/usr/bin/env bash
# Compatibility test of `wasd serve` with an OpenVLA-style Python client (requests + json_numpy
# from PyPI): creates .venv-client, installs python/wasd-client, builds the release binary and
# runs the client's pytest (loopback only).
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/install-ort.sh
if [ ! -x .venv-client/bin/python ]; then
    python3 -m venv .venv-client
fi
.venv-client/bin/pip install --quiet --disable-pip-version-check -e "python/wasd-client[test]"
cargo build --release -p wasd
export WASD_BIN="${CARGO_TARGET_DIR:-$PWD/target}/release/wasd"
.venv-client/bin/python -m pytest -q python/wasd-client/tests "$@"
