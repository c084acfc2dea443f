#!/usr/bin/env bash
# results/spatial-window, part 2: `wasd bench` over the 30 recorded LIBERO-Spatial frames
# (fixtures/observations/libero_spatial), the bundled Spatial configs side by side in one process,
# ROUNDS times (default 3): AR, Spec-VLA rho = 10 (10-node tree, whole-prompt drafter) and its
# chain-2 windowed-drafter config, WA AR, WA-SpecDec exact (tree), WA-SpecDec rho = 10 (tree) and
# its chain-2 config. Needs the release binary (./scripts/main-job.sh builds it).
set -euo pipefail
cd "$(dirname "$0")/../.."
HERE=results/spatial-window
# shellcheck source=../closed-loop-lib.sh
source results/closed-loop-lib.sh
bench_rounds $HERE/bench fixtures/observations/libero_spatial 10 \
  configs/libero-spatial-ar.toml configs/libero-spatial-specvla-rho10.toml \
  configs/libero-spatial-specvla-rho10-chain2.toml configs/libero-spatial-wa-ar.toml \
  configs/libero-spatial-wa-exact-tree.toml configs/libero-spatial-wa-specdec-rho10.toml \
  configs/libero-spatial-wa-specdec-rho10-chain2.toml
