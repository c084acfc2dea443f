#!/usr/bin/env bash
# results/heisd-task-scope (README.md there): HeiSD's retrieval scoped to the task, as the spec
# has it ("one collection per LIBERO task", queried within the known task), on the bundled
# LIBERO-Spatial set (results/e2-set).
# 1. the bundled store rebuilt with one collection per task (wasd_train.retrieval_store
#    --collections task, the default now: format version 2), same model, same demos (the first 5
#    of every task file); its entries must equal the version-1 store's (git, V1_COMMIT), entry for
#    entry: only the task tags are new;
# 2. the verify-skip threshold calibrated again with the bundled config, which now sets
#    [drafter.retrieval] scope = "task" (held-out demos 5-7 of every task, and stored demos 0-2:
#    the perfect-retrieval ceiling), and the config's threshold checked against it;
# 3. the bundled config in closed loop on the 10 tasks x init states 45-49, two shards, against
#    e2-set's HeiSD rows with verify-skip off and the whole-suite store (8/50).
# Needs .venv-train, .venv-sim (+ the wasd wheel) and data/libero/libero_spatial.
set -euo pipefail
cd "$(dirname "$0")/../.."
HERE=results/heisd-task-scope
D=results/fitting-single-task/diagnostics.py
SUITE=libero_spatial
DEMOS=data/libero/$SUITE
MODELS=models/$SUITE
CFG=configs/libero-spatial-wa-heisd.toml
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

# 3. the closed loop, against e2-set's HeiSD rows with verify-skip off over the whole-suite store
closed_loop_configs $WORK/closed-loop $HERE/closed-loop.jsonl 45-49 $CFG
.venv-sim/bin/python -m wasd_eval.report $HERE/closed-loop.jsonl --out $HERE/report.md
cat results/e2-set/heisd-noskip/shard0.jsonl results/e2-set/heisd-noskip/shard1.jsonl > $WORK/noskip-all.jsonl
cat results/e2-set/$SUITE.shard*-of-2.jsonl | grep '"config":"libero-spatial-ar"' > $WORK/ar.jsonl
{ echo "== HeiSD verify-skip off, whole-suite store (e2-set, first) vs task-scoped, calibrated (second)"
  .venv-sim/bin/python $D fisher $WORK/noskip-all.jsonl $HERE/closed-loop.jsonl
  echo "== AR (e2-set, first) vs task-scoped HeiSD (second)"
  .venv-sim/bin/python $D fisher $WORK/ar.jsonl $HERE/closed-loop.jsonl; } > $HERE/fisher.txt 2>&1 || true
.venv-sim/bin/python $D per-task $HERE/closed-loop.jsonl > $HERE/per-task.txt
.venv-sim/bin/python - $HERE/closed-loop.jsonl $WORK/noskip-all.jsonl > $HERE/vs-scope-all.txt <<'PY'
import json, sys
new, old = ({(r["task"], r["episode"]): r for r in map(json.loads, open(f))} for f in sys.argv[1:])
keys = sorted(set(new) & set(old))
tot = lambda rows, k: sum(r[k] or 0 for r in rows)
print("# task-scoped, calibrated (this run) vs verify-skip off over the whole-suite store (e2-set), same episodes")
print(f"episodes {len(keys)}; identical executed actions: {sum(new[k]['actions_sha256'] == old[k]['actions_sha256'] for k in keys)}")
for name, rows in (("task-scoped", [new[k] for k in keys]), ("whole-suite", [old[k] for k in keys])):
    print(f"{name}: success {sum(r['success'] for r in rows)}/{len(rows)}, steps {sum(r['steps'] for r in rows)}, "
          f"accepted length {(tot(rows, 'accepted_tokens') + tot(rows, 'rounds')) / tot(rows, 'rounds'):.3f}, "
          f"target passes per action {tot(rows, 'target_passes') / tot(rows, 'actions'):.3f}, "
          f"skipped rounds {tot(rows, 'skipped_rounds')}")
PY
