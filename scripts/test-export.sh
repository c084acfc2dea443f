#!/usr/bin/env bash
# Bring-your-own-checkpoint export in CI (docs/BRING_YOUR_MODEL.md): builds the seeded tiny
# OpenVLA-layout checkpoint, exports it with `wasd-export openvla`, runs `wasd inspect` and
# `wasd act` on the export, and checks ONNX Runtime against a PyTorch forward of the checkpoint
# (prefill, chain and tree logits within 1e-4, greedy AR tokens and actions equal) and the
# converted tokenizer.json against sentencepiece; then distils a drafter for the export with
# `wasd-distill-drafter` (a few steps on the recorded LIBERO-Object frames, written as LIBERO HDF5
# files), checks drafter.onnx against its PyTorch module and that exact speculation with it
# through `wasd act` repeats the AR tokens on held-out frames, accepting more than the drafter's
# random initialisation.
#
# Reuses .venv-train (scripts/test-train.sh makes it; its install is repeated here, under the same
# stamp, when the venv is missing or stale) and adds timm, sentencepiece and python/wasd-export.
# torchvision (timm's dependency) goes in with --no-deps so that pip can never swap the pinned torch.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${WASD_TRAIN_VENV:-$PWD/.venv-train}"
if [ ! -x "$VENV/bin/python" ]; then
  python3 -m venv "$VENV"
fi
STAMP="$VENV/.wasd-train-installed"
HASH=$(sha256sum python/wasd-train/pyproject.toml | cut -d' ' -f1)
if [ "$(cat "$STAMP" 2>/dev/null)" != "$HASH" ]; then
  ./scripts/check-disk.sh 9 "$VENV" "the training toolchain (torch)"
  "$VENV/bin/pip" install -q --disable-pip-version-check -e "python/wasd-train[test]"
  echo "$HASH" > "$STAMP"
fi
XSTAMP="$VENV/.wasd-export-installed"
XHASH=$(cat python/wasd-export/pyproject.toml "$0" | sha256sum | cut -d' ' -f1)
if [ "$(cat "$XSTAMP" 2>/dev/null)" != "$XHASH" ]; then
  "$VENV/bin/pip" install -q --disable-pip-version-check --no-deps "torchvision==0.29.2"
  "$VENV/bin/pip" install -q --disable-pip-version-check -e "python/wasd-export[test]"
  echo "$XHASH" > "$XSTAMP"
fi
./scripts/install-ort.sh
cargo build --release -p wasd
export WASD_BIN="${CARGO_TARGET_DIR:-$PWD/target}/release/wasd"
(cd python/wasd-export && "$VENV/bin/python" -m pytest -q tests -p no:cacheprovider "$@")
