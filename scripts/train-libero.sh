#!/usr/bin/env bash
# Builds the LIBERO models of one suite from nothing: the recipe of the bundled set, models/<suite>
# (scripts/build-bundled-set.sh: demonstrations, the chain of AR targets with DAgger round 1, the
# warm starts and the gripper-state input, the WA targets, the drafters, the HeiSD store and its
# calibration). This name is kept for older notes; it only calls that script.
# Usage: scripts/train-libero.sh [--tiny] libero_object|libero_spatial   (knobs: see build-bundled-set.sh)
set -euo pipefail
exec "$(dirname "$0")/build-bundled-set.sh" "$@"
