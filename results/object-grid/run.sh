#!/usr/bin/env bash
# results/object-grid (README.md there): every decoding configuration of the paper's comparison in
# closed loop on LIBERO-Object, on the bundled models/libero_object set (the default models of the
# README; wasd_train.pipeline as of 3df3d84, a 70-minute budget: underfit, its AR target does not
# solve the tasks, results/ar-success), 10 tasks x the unseen init states 45-49.
# 1. the lossless check: WA AR and WA-SpecDec with exact verification (EAGLE-2 tree) on init state
#    45 of every task (10 episodes): the executed actions must be identical, episode for episode;
# 2. the grid: AR, WA AR, Spec-VLA rho 5/10/15/20, WA-SpecDec rho 5/10/15/20, WA KERV, WA HeiSD
#    through configs/libero-object-*.toml, every configuration on the same 50 episodes one after
#    the other in ONE run (two shards side by side), so the latency and speedup columns compare;
# 3. summaries: the lossless and cross-run determinism checks (step 1's WA AR episodes against the
#    grid's), Fisher tests against AR, per-task successes, per-stage ms per action.
# Resumable: re-running skips finished episodes. Needs .venv-sim with the wasd wheel (README).
set -euo pipefail
cd "$(dirname "$0")/../.."
HERE=results/object-grid
D=results/fitting-single-task/diagnostics.py
SUITE=libero_object
WORK=data/exp-object-grid
mkdir -p $HERE/lossless $WORK
read -r -a CONFIGS <<< "${CONFIGS:-ar wa-ar specvla-rho5 specvla-rho10 specvla-rho15 specvla-rho20 \
  wa-specdec-rho5 wa-specdec-rho10 wa-specdec-rho15 wa-specdec-rho20 wa-kerv wa-heisd}"

# 1. lossless check
L=$HERE/lossless
for i in 0 1; do
  .venv-sim/bin/python -m wasd_eval.run --suites $SUITE --tasks 0-9 --episodes 45 --shard $i/2 \
    --configs configs/libero-object-wa-ar.toml configs/libero-object-wa-exact-tree.toml \
    --out $L/shard$i.jsonl --no-progress > $L/shard$i.log 2>&1 &
done; wait
.venv-sim/bin/python -m wasd_eval.report $L/shard0.jsonl $L/shard1.jsonl --out $L/report.md

# 2. the grid
WASD_EVAL_SUITES=$SUITE WASD_EVAL_SHARDS=2 scripts/closed-loop-libero.sh $HERE "${CONFIGS[@]}"

# 3. summaries
.venv-sim/bin/python - $L/shard0.jsonl $L/shard1.jsonl $HERE/$SUITE.shard0-of-2.jsonl $HERE/$SUITE.shard1-of-2.jsonl \
  > $L/identical-actions.txt <<'PY'
import json, sys
rows = lambda fs: [json.loads(l) for f in fs for l in open(f)]
ll, grid = rows(sys.argv[1:3]), rows(sys.argv[3:5])
key = lambda r: (r["task"], r["episode"])
ar = {key(r): r for r in ll if r["config"] == "libero-object-wa-ar"}
ex = {key(r): r for r in ll if r["config"] == "libero-object-wa-exact-tree"}
g = {key(r): r for r in grid if r["config"] == "libero-object-wa-ar"}
same = [k for k in sorted(ar) if k in ex and ar[k]["actions_sha256"] == ex[k]["actions_sha256"]]
same_tok = [k for k in sorted(ar) if k in ex and ar[k]["tokens_sha256"] == ex[k]["tokens_sha256"]]
print("# lossless: configs/libero-object-wa-exact-tree.toml (WA-SpecDec, exact verification, EAGLE-2 tree)")
print("# vs configs/libero-object-wa-ar.toml (the same WA target, autoregressive), per episode the sha256 of")
print("# the executed actions and of the action tokens")
print(f"episodes: {len(ar)}; identical actions: {len(same)}; identical tokens: {len(same_tok)}")
print("exact-tree accepted length per episode: " + ", ".join(f"{ex[k]['accepted_length']:.2f}" for k in sorted(ex)))
print(f"exact-tree target passes per action (mean over episodes): "
      f"{sum(ex[k]['target_passes_per_action'] for k in ex) / max(len(ex), 1):.2f}")
for k in sorted(ar):
    if k not in same:
        print("differs:", k)
both = [k for k in sorted(ar) if k in g]
rep = [k for k in both if ar[k]["actions_sha256"] == g[k]["actions_sha256"]]
print("# determinism across runs: step 1's WA AR episodes vs the grid's (another run, other configs between)")
print(f"episodes in both: {len(both)}; identical actions: {len(rep)}")
PY
for c in "${CONFIGS[@]}"; do
  cat $HERE/$SUITE.shard*-of-2.jsonl | grep "\"config\":\"libero-object-$c\"" > $WORK/cl-$c.jsonl || true
done
{ for c in "${CONFIGS[@]:1}"; do echo "== ar vs $c"; .venv-sim/bin/python $D fisher $WORK/cl-ar.jsonl $WORK/cl-$c.jsonl; done
} > $HERE/fisher.txt 2>&1 || true
for c in "${CONFIGS[@]}"; do echo "== $c"; .venv-sim/bin/python $D per-task $WORK/cl-$c.jsonl; done > $HERE/per-task.txt
# per-stage wall time per action (the Rust policy's stage_us_sum over every step / steps), per configuration
.venv-sim/bin/python $D stage-ms $HERE/$SUITE.shard*-of-2.jsonl > $HERE/stage-ms-per-action.txt
