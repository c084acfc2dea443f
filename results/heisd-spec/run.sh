#!/usr/bin/env bash
# results/heisd-spec (README.md there): HeiSD closer to its spec on the bundled LIBERO-Spatial set
# (results/e2-set): retrieval scoped to the task ("one collection per LIBERO task", queried within
# the known task), and the hybrid drafter (retrieval on straight fast segments, the EAGLE drafter on
# curved slow ones, by the kinematic fused metric) beside the pure retrieval drafter.
# 1. the bundled store rebuilt with one collection per task (wasd_train.retrieval_store
#    --collections task, the default now: format version 2), same model, same demos (the first 5
#    of every task file); its entries must equal the version-1 store's (git, V1_COMMIT), entry for
#    entry: only the task tags are new;
# 2. the verify-skip threshold calibrated again with the bundled retrieval config, which now sets
#    [drafter.retrieval] scope = "task" (held-out demos 5-7 of every task, and stored demos 0-2:
#    the perfect-retrieval ceiling), and the config's threshold checked against it;
# 3. the hybrid boundary's per-suite statistics from every demo (wasd_eval.hybrid_stats: the
#    running sum of the actions' xyz, as the drafter integrates executed actions), checked against
#    the hybrid config's [drafter.hybrid.metric] table, and that config's own skip calibration;
# 4. both configs in closed loop on the 10 tasks x init states 45-49, two shards, against e2-set's
#    HeiSD rows (verify-skip off, whole-suite store: 8/50), its WA-SpecDec rho=10 and AR rows.
set -euo pipefail
cd "$(dirname "$0")/../.."
HERE=results/heisd-spec
D=results/fitting-single-task/diagnostics.py
SUITE=libero_spatial
DEMOS=data/libero/$SUITE
MODELS=models/$SUITE
CFG=configs/libero-spatial-wa-heisd.toml
HYB=configs/libero-spatial-wa-heisd-hybrid.toml
V1_COMMIT=c6fbd63  # the last commit with the version-1 store
WORK=data/exp-heisd-task
# shellcheck source=../closed-loop-lib.sh
source results/closed-loop-lib.sh
mkdir -p $WORK $HERE

# 1. the task-scoped store
git show $V1_COMMIT:$MODELS/retrieval_wa.wret > $WORK/retrieval_wa.v1.wret
if ! cmp -s <(head -c 12 $MODELS/retrieval_wa.wret) <(printf 'WASDRET1\x02\x00\x00\x00'); then
  .venv-train/bin/python -m wasd_train.retrieval_store --model $MODELS/wa_target --world-bias \
    --demos $DEMOS/*.hdf5 --demos-per-file 5 --out $MODELS/retrieval_wa.wret > $MODELS/retrieval_wa.json
fi
.venv-train/bin/python - $WORK/retrieval_wa.v1.wret $MODELS/retrieval_wa.wret > $HERE/store-v1-vs-v2.txt <<'PY'
import struct, sys
from collections import Counter
from wasd_train.retrieval_store import read_header
v1, v2 = sys.argv[1:]
h1, h2 = read_header(v1), read_header(v2)
assert h1["version"] == 1 and h2["version"] == 2
same = all(h1[k] == h2[k] for k in ("key_dim", "tokens_per_action", "lookahead", "feature_dim", "entries"))
entry = 4 * (h1["key_dim"] + h1["tokens_per_action"] * (1 + h1["lookahead"]) + h1["feature_dim"])
a, b = open(v1, "rb").read(), open(v2, "rb").read()
at = 36 + 4 + sum(4 + len(n.encode()) for n in h2["collections"])
ids, equal = [], 0
for i in range(h1["entries"]):
    j = at + i * (4 + entry)
    ids.append(struct.unpack("<I", b[j:j + 4])[0])
    equal += a[36 + i * entry:36 + (i + 1) * entry] == b[j + 4:j + 4 + entry]
print(f"# {v1} (git) vs {v2}: header fields equal: {same}; entries {h1['entries']}; "
      f"entries byte-identical after the task tag: {equal}")
for c, n in sorted(Counter(ids).items()):
    print(f"collection {c} ({h2['collections'][c]}): {n} entries")
assert same and equal == h1["entries"]
PY

# 2. the calibration with scope = "task"
[ -s $MODELS/heisd_skip_calibration.json ] || \
  .venv-sim/bin/python -m wasd_eval.calibrate_skip --config $CFG --demos $DEMOS \
    --first-demo 5 --per-file 3 --out $MODELS/heisd_skip_calibration.json > $HERE/held-out.log
[ -s $HERE/stored-frames.json ] || \
  .venv-sim/bin/python -m wasd_eval.calibrate_skip --config $CFG --demos $DEMOS \
    --first-demo 0 --per-file 3 --out $HERE/stored-frames.json > $HERE/stored-frames.log
.venv-sim/bin/python - $MODELS/heisd_skip_calibration.json $CFG <<'PY'
import json, sys, tomllib
cal = json.load(open(sys.argv[1]))
cfg = tomllib.load(open(sys.argv[2], "rb"))
want, have = cal["threshold"], cfg["verifier"]["heisd"]["skip"]["threshold"]
assert cfg["drafter"]["retrieval"]["scope"] == "task"
assert have == want, f"{sys.argv[2]}: threshold {have}, the calibration says {want}"
PY

# 3. the hybrid boundary's statistics and the hybrid config's skip calibration
[ -s $MODELS/hybrid_metric_stats.json ] || \
  .venv-sim/bin/python -m wasd_eval.hybrid_stats --demos $DEMOS --out $MODELS/hybrid_metric_stats.json > $HERE/hybrid-stats.log
[ -s $MODELS/heisd_hybrid_skip_calibration.json ] || \
  .venv-sim/bin/python -m wasd_eval.calibrate_skip --config $HYB --demos $DEMOS \
    --first-demo 5 --per-file 3 --out $MODELS/heisd_hybrid_skip_calibration.json > $HERE/hybrid-held-out.log
.venv-sim/bin/python - $MODELS/hybrid_metric_stats.json $MODELS/heisd_hybrid_skip_calibration.json $HYB <<'PY'
import json, sys, tomllib
st, cal = (json.load(open(p)) for p in sys.argv[1:3])
cfg = tomllib.load(open(sys.argv[3], "rb"))
m = cfg["drafter"]["hybrid"]["metric"]
assert (m["window"], m["alpha"]) == (st["window"], st["alpha"]), (m, st["window"], st["alpha"])
assert m["radius"] == st["radius"] and m["path"] == st["path"], (m, st["radius"], st["path"])
assert cfg["verifier"]["heisd"]["skip"]["threshold"] == cal["threshold"], cal["threshold"]
PY

# 4. the closed loop, against e2-set's HeiSD rows with verify-skip off over the whole-suite store
closed_loop_configs $WORK/closed-loop $HERE/closed-loop.jsonl 45-49 $CFG $HYB
.venv-sim/bin/python -m wasd_eval.report $HERE/closed-loop.jsonl --out $HERE/report.md
cat results/e2-set/heisd-noskip/shard0.jsonl results/e2-set/heisd-noskip/shard1.jsonl > $WORK/noskip-all.jsonl
cat results/e2-set/$SUITE.shard*-of-2.jsonl > $WORK/e2-set.jsonl
pick() { grep "\"config\":\"$1\"" "$2" || true; }
pick libero-spatial-ar $WORK/e2-set.jsonl > $WORK/ar.jsonl
pick libero-spatial-wa-specdec-rho10 $WORK/e2-set.jsonl > $WORK/wa-specdec-rho10.jsonl
pick libero-spatial-wa-heisd $HERE/closed-loop.jsonl > $WORK/task.jsonl
pick libero-spatial-wa-heisd-hybrid $HERE/closed-loop.jsonl > $WORK/hybrid.jsonl
{ echo "== HeiSD verify-skip off, whole-suite store (e2-set, first) vs task-scoped, calibrated (second)"
  .venv-sim/bin/python $D fisher $WORK/noskip-all.jsonl $WORK/task.jsonl
  echo "== task-scoped retrieval HeiSD (first) vs task-scoped hybrid HeiSD (second)"
  .venv-sim/bin/python $D fisher $WORK/task.jsonl $WORK/hybrid.jsonl
  for x in task hybrid; do
    echo "== AR (e2-set, first) vs $x (second)"; .venv-sim/bin/python $D fisher $WORK/ar.jsonl $WORK/$x.jsonl
    echo "== WA-SpecDec rho=10 (e2-set, first) vs $x (second)"; .venv-sim/bin/python $D fisher $WORK/wa-specdec-rho10.jsonl $WORK/$x.jsonl
  done; } > $HERE/fisher.txt 2>&1 || true
{ for x in task hybrid; do echo "== $x"; .venv-sim/bin/python $D per-task $WORK/$x.jsonl; done; } > $HERE/per-task.txt
.venv-sim/bin/python $D side-by-side "HeiSD retrieval, whole-suite store, verify-skip off (e2-set)=$WORK/noskip-all.jsonl" \
  "HeiSD retrieval, task-scoped (bundled)=$WORK/task.jsonl" "HeiSD hybrid, task-scoped (bundled)=$WORK/hybrid.jsonl" \
  "WA-SpecDec rho=10 (e2-set)=$WORK/wa-specdec-rho10.jsonl" > $HERE/side-by-side.txt

# 5-6. variants of the hybrid, one closed loop each on the same episodes, against the hybrid of
#    step 4 and AR: hybrid_variant NAME LABEL runs $HERE/wa-heisd-hybrid-NAME.toml into
#    $HERE/hybrid-NAME.{jsonl,txt} and fisher-NAME.txt
hybrid_variant() {
  local name=$1 label=$2 out=$HERE/hybrid-$1.jsonl
  closed_loop_configs $WORK/closed-loop-$name $out 45-49 $HERE/wa-heisd-hybrid-$name.toml
  { echo "== task-scoped hybrid of step 4 (first) vs $label (second)"
    .venv-sim/bin/python $D fisher $WORK/hybrid.jsonl $out
    echo "== AR (e2-set, first) vs hybrid, $label (second)"
    .venv-sim/bin/python $D fisher $WORK/ar.jsonl $out; } > $HERE/fisher-$name.txt 2>&1 || true
  .venv-sim/bin/python $D decoding $out "HeiSD hybrid, task-scoped, $label" > $HERE/hybrid-$name.txt
}
# 5. drafter-mode rounds relaxed to rho = 10
hybrid_variant drafter-rho10 "drafter rho = 10"
# 6. tau_F = 0.3 (more retrieval)
hybrid_variant tau03 "tau 0.3"
# 7. (session 25) retrieval in every round of a retrieval-mode action (retrieve_every_round)
hybrid_variant every-round "retrieval every round"
