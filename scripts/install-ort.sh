#!/usr/bin/env bash
# Installs the ONNX Runtime shared library from the PyPI `onnxruntime` wheel into ./.ort
# (no virtualenv, no system change). wasd finds it through ORT_DYLIB_PATH or this folder.
set -euo pipefail
cd "$(dirname "$0")/.."
VERSION=1.32.0
if ls .ort/onnxruntime/capi/libonnxruntime.so.${VERSION} >/dev/null 2>&1; then
  exit 0
fi
python3 -m pip install --quiet --disable-pip-version-check --no-deps --target .ort "onnxruntime==${VERSION}"
ls .ort/onnxruntime/capi/libonnxruntime.so.${VERSION} >/dev/null
echo "ONNX Runtime ${VERSION} installed in .ort/"
