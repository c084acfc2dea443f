#!/usr/bin/env bash
# The project's test command (the README's): every Rust test in the workspace, including the
# property-test conformance suite, and a compile check of the benchmarks.
set -euo pipefail
cd "$(dirname "$0")/.."
# ONNX Runtime (the PyPI wheel's shared library, into .ort/) for the ONNX adapter tests.
./scripts/install-ort.sh
cargo test --workspace --all-targets
cargo test --workspace --doc
