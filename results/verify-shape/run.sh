#!/usr/bin/env bash
# results/verify-shape (README.md there): is a chain of gamma drafted tokens a cheaper verification
# than the bundled 10-node EAGLE-2 tree on these CPU models? `wasd bench` over the 12 recorded
# LIBERO-Object frames with the bundled models/libero_object set: the plain AR target and the WA AR
# target as baselines, rho = 10 under the bundled tree and chains of 2, 3, 4 tokens, for both the
# plain (Spec-VLA) and the world-aware (WA-SpecDec) pair, all in one run, ROUNDS times over
# (default 3: each round a fresh process; the machine's noise shows as the spread between rounds).
# Needs the release binary and ONNX Runtime: ./scripts/main-job.sh builds both.
set -euo pipefail
cd "$(dirname "$0")/../.."
HERE=results/verify-shape
# shellcheck source=../closed-loop-lib.sh
source results/closed-loop-lib.sh
bench_rounds $HERE/bench fixtures/observations/libero_object 20 \
  configs/libero-object-ar.toml configs/libero-object-specvla-rho10.toml \
  $HERE/ar-rho10-chain2.toml $HERE/ar-rho10-chain3.toml $HERE/ar-rho10-chain4.toml \
  configs/libero-object-wa-ar.toml configs/libero-object-wa-specdec-rho10.toml \
  $HERE/wa-rho10-chain2.toml $HERE/wa-rho10-chain3.toml $HERE/wa-rho10-chain4.toml
