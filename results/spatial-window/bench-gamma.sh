#!/usr/bin/env bash
# results/spatial-window, part 3: with the windowed (w8) drafters, is 2 the best chain length?
# `wasd bench` over the 30 recorded LIBERO-Spatial frames, ROUNDS times (default 3): AR, the
# bundled chain-2 configs and the same with chains of 3 and 4 (*-chain{3,4}-w8-bench.toml), for
# Spec-VLA and WA-SpecDec (rho = 10). Needs the release binary (./scripts/main-job.sh).
set -euo pipefail
cd "$(dirname "$0")/../.."
HERE=results/spatial-window
# shellcheck source=../closed-loop-lib.sh
source results/closed-loop-lib.sh
bench_rounds $HERE/bench-gamma fixtures/observations/libero_spatial 10 \
  configs/libero-spatial-ar.toml configs/libero-spatial-specvla-rho10-chain2.toml \
  $HERE/specvla-rho10-chain3-w8-bench.toml $HERE/specvla-rho10-chain4-w8-bench.toml \
  configs/libero-spatial-wa-ar.toml configs/libero-spatial-wa-specdec-rho10-chain2.toml \
  $HERE/wa-specdec-rho10-chain3-w8-bench.toml $HERE/wa-specdec-rho10-chain4-w8-bench.toml
