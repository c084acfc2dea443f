#!/usr/bin/env bash
# results/verify-shape (README.md there), part 2: does a drafter that prefills only the prompt's
# last 8 rows (--drafter-prompt-window 8) buy speed, and what does it cost in accepted length?
# Both drafters of the bundled models/libero_object set re-distilled twice on the same targets
# (wasd_train.pipeline --targets-from: the targets as they are, only the drafters trained), the
# two runs side by side with the same budget (10 min: ~250 s per drafter, as the bundled ones got):
# the control on the whole prompt ("full") and the windowed one ("w8"); the drafters are committed
# in drafters/{full,w8}. Then `wasd bench` over the 12 recorded LIBERO-Object frames, every config
# in one process, ROUNDS times (default 3): chain 2 and the 10-node tree under rho = 10, and the
# tree under exact verification (tokens != AR must stay 0 %), for both drafters of both pairs.
# Needs .venv-train, the demos in data/libero/libero_object (results/object-e2-recipe/run.sh step 1)
# and the release binary (./scripts/main-job.sh).
set -euo pipefail
cd "$(dirname "$0")/../.."
HERE=results/verify-shape
W=data/exp-verify-shape
mkdir -p $W
for arm in full:"" w8:"--drafter-prompt-window 8"; do
  name=${arm%%:*}; extra=${arm#*:}
  [ -f $W/$name/pipeline_summary.json ] && continue
  # shellcheck disable=SC2086
  .venv-train/bin/python -m wasd_train.pipeline --demos data/libero/libero_object --targets-from models/libero_object \
    --out $W/$name --budget-minutes 10 --seed 0 --threads 1 $extra > $W/$name.log 2>&1 &
done; wait
for name in full w8; do
  mkdir -p $HERE/drafters/$name
  for dr in drafter_ar drafter_wa; do rm -rf $HERE/drafters/$name/$dr && cp -r $W/$name/$dr $HERE/drafters/$name/; done
  cp $W/$name/pipeline.log $HERE/drafters/$name/
done
V=$HERE/window
# shellcheck source=../closed-loop-lib.sh
source results/closed-loop-lib.sh
bench_rounds $HERE/window-bench fixtures/observations/libero_object 20 \
  configs/libero-object-ar.toml $V/ar-chain2-full.toml $V/ar-chain2-w8.toml $V/ar-tree10-full.toml \
  $V/ar-tree10-w8.toml $V/ar-exact-tree10-full.toml $V/ar-exact-tree10-w8.toml \
  configs/libero-object-wa-ar.toml $V/wa-chain2-full.toml $V/wa-chain2-w8.toml $V/wa-tree10-full.toml \
  $V/wa-tree10-w8.toml $V/wa-exact-tree10-full.toml $V/wa-exact-tree10-w8.toml
