#!/usr/bin/env bash
# results/spatial-window, part 2: `wasd bench` over the 30 recorded LIBERO-Spatial frames
# (fixtures/observations/libero_spatial), the bundled Spatial configs side by side in one process,
# ROUNDS times (default 3): AR, Spec-VLA rho = 10 (10-node tree, whole-prompt drafter) and its
# chain-2 windowed-drafter config, WA AR, WA-SpecDec exact (tree), WA-SpecDec rho = 10 (tree) and
# its chain-2 config. Needs the release binary (./scripts/main-job.sh builds it).
set -euo pipefail
cd "$(dirname "$0")/../.."
HERE=results/spatial-window
ROUNDS=${ROUNDS:-3}
for r in $(seq 1 "$ROUNDS"); do
  ./target/release/wasd bench --observations fixtures/observations/libero_spatial --repeat 10 \
    --config configs/libero-spatial-ar.toml configs/libero-spatial-specvla-rho10.toml \
      configs/libero-spatial-specvla-rho10-chain2.toml configs/libero-spatial-wa-ar.toml \
      configs/libero-spatial-wa-exact-tree.toml configs/libero-spatial-wa-specdec-rho10.toml \
      configs/libero-spatial-wa-specdec-rho10-chain2.toml \
    --json $HERE/bench-$r.json > $HERE/bench-$r.txt
done
python3 results/verify-shape/summary.py $(for r in $(seq 1 "$ROUNDS"); do echo $HERE/bench-$r.json; done) > $HERE/bench-summary.md
