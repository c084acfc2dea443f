#!/usr/bin/env bash
# How the per-action cost of AR and of lossless speculation grows with the target: random-weight
# targets in the bundled contract from the bundled size up to a few hundred million decoder
# parameters (python -m wasd_train.scaling_models), each with an EAGLE drafter head at its width,
# benchmarked with `wasd bench` on the 30 recorded LIBERO-Object frames while `--agreement` holds
# the drafter's agreement with the target at the rate the bundled drafter measures
# (drafter_ar_w8, `--agreement native` on the bundled exact chain). Results: docs/results/scaling.md.
#
#   ./scripts/scaling-study.sh                      # all sizes (~40 min on a 2-core machine)
#   SIZES="128:6 512:12" ./scripts/scaling-study.sh # hidden:layers pairs
#   WORK=dir (default /tmp/wasd-scaling: models, configs, bench JSON; never committed)
#   OUT=dir  (default docs/results: scaling.md, scaling.png, scaling.json)
# Needs .venv-train (scripts/test-train.sh makes it) and a release build of wasd.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
PY=${WASD_TRAIN_VENV:-.venv-train}/bin/python
WORK=${WORK:-/tmp/wasd-scaling}
OUT=${OUT:-docs/results}
SIZES=${SIZES:-"128:6 256:8 512:12 768:16 1024:20"}
FRAMES=fixtures/observations/libero_object
./scripts/install-ort.sh
cargo build --release -p wasd --quiet
WASD=$ROOT/target/release/wasd
mkdir -p "$WORK"

# 1. the bundled drafter's agreement with its target, per action position
"$WASD" bench --config configs/libero-object-exact-chain3.toml --observations "$FRAMES" \
  --repeat 3 --agreement native --json "$WORK/native.json" > "$WORK/native.txt"
RATES=$("$PY" - "$WORK/native.json" <<'EOF'
import json, math, sys
rows = json.load(open(sys.argv[1]))
rates = next(r["agreement_native"] for r in rows if r["agreement_native"])
print(",".join(f"{0.0 if r is None or math.isnan(r) else r:.3f}" for r in rates))
EOF
)
echo "bundled drafter agreement by action position 1..6: $RATES"

# 2. per size: models, configs, one bench run (AR, exact chain 2 / 3, exact auto side by side)
repeat_for() { # fewer timed passes where a pass is long
  local h=$1
  if ((h <= 256)); then echo 10; elif ((h <= 512)); then echo 4; else echo 2; fi
}
for size in $SIZES; do
  h=${size%:*} l=${size#*:} dir="$WORK/h$h-l$l"
  [[ -f "$dir/scaling_model.json" ]] ||
    "$PY" -m wasd_train.scaling_models "$dir" --hidden "$h" --layers "$l" > "$dir.log" 2>&1
  for shape in ar chain2 chain3 auto; do
    {
      echo "name = \"h$h-l$l $shape\""
      printf '[target]\ndir = "target"\nunnorm_key = "scaling"\n[world_bias]\nkind = "none"\n'
      case $shape in
        ar) ;;
        chain*) printf '[drafter]\nkind = "eagle"\ndir = "drafter"\nshape = "chain"\ngamma = %s\n[verifier]\nkind = "exact"\n' "${shape#chain}" ;;
        auto) printf '[drafter]\nkind = "eagle"\ndir = "drafter"\nshape = "auto"\ngamma = 4\n[verifier]\nkind = "exact"\n' ;;
      esac
    } > "$dir/$shape.toml"
  done
  echo "h$h-l$l: bench ($(repeat_for "$h") timed passes)"
  "$WASD" bench --config "$dir"/{ar,chain2,chain3,auto}.toml --observations "$FRAMES" \
    --repeat "$(repeat_for "$h")" --agreement "$RATES" --json "$dir/bench.json" > "$dir/bench.txt"
  cut -d' ' -f1-3 /proc/loadavg > "$dir/loadavg" # the machine's load over the run (1, 5, 15 min)
done

# 3. the table and the plot
"$PY" -c "import matplotlib" 2> /dev/null || "$PY" -m pip install -q --disable-pip-version-check "matplotlib==3.11.2"
"$PY" -m wasd_train.scaling_report "$WORK" --rates "$RATES" --commit "$(git rev-parse --short HEAD)" \
  --out "$OUT"
