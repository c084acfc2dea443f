#!/usr/bin/env bash
# The training side in CI: installs python/wasd-train with its pinned toolchain (torch is the
# large part: ~2-3 min and ~5.8 GB, kept out of ./scripts/test.sh) into .venv-train, then runs
#   - the torch-free checks of the committed fixtures against their manifests and references,
#   - the HDF5 -> retrieval-store converter test,
#   - the pipeline smoke: a few training steps of every model (VAE, AR target, WA target,
#     no-video ablation, both drafters) on a tiny batch, exported and loaded in onnxruntime,
#   - the fixture parity tests that need torch (the slow full rebuild is deselected),
#   - the bundled-set recipe at a tiny budget (scripts/build-bundled-set.sh --tiny libero_spatial:
#     every stage, demos to HeiSD calibration, into a scratch directory; ~5 min on 2 cores; then
#     libero_goal's shorter chain, ~2 min; needs .venv-sim, which scripts/setup-sim.sh makes when
#     it is missing; WASD_SKIP_RECIPE=1 skips both).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${WASD_TRAIN_VENV:-$PWD/.venv-train}"
if [ ! -x "$VENV/bin/python" ]; then
  python3 -m venv "$VENV"
fi
STAMP="$VENV/.wasd-train-installed"
HASH=$(sha256sum python/wasd-train/pyproject.toml | cut -d' ' -f1)
if [ "$(cat "$STAMP" 2>/dev/null)" != "$HASH" ]; then
  # PyPI's Linux torch wheel is the CUDA build: the installed venv is 5.8 GB and the 71 wheels pip
  # downloads first are 2.9 GB more (2026-12-17: du -sh .venv-train, and du -sh of a
  # pip download -d DIR of this pyproject's pins), so 9 GiB free
  ./scripts/check-disk.sh 9 "$VENV" "the training toolchain (torch)"
  "$VENV/bin/pip" install -q --disable-pip-version-check -e "python/wasd-train[test]"
  echo "$HASH" > "$STAMP"
fi
(cd python/wasd-train && "$VENV/bin/python" -m pytest -q tests -m "not slow" -p no:cacheprovider)
if [ "${WASD_SKIP_RECIPE:-0}" != 1 ]; then
  for suite in libero_spatial libero_goal; do
    TINY_WORK=$(mktemp -d "${TMPDIR:-/tmp}/wasd-bundled-tiny.XXXXXX")
    WASD_TRAIN_VENV="$VENV" WASD_WORK="$TINY_WORK" ./scripts/build-bundled-set.sh --tiny "$suite"
    rm -rf "$TINY_WORK"
  done
fi
