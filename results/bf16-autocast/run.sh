#!/usr/bin/env bash
# results/bf16-autocast (README.md there): how many more AR-target steps does
# `wasd_train.pipeline --autocast bf16` (the target stages' forward passes in bfloat16 under
# torch.autocast; weights, optimizer, losses, evaluation and export float32) buy on a CPU with AMX?
#   0. the demos of one task (LIBERO-Spatial task 2, the single-task bench of
#      results/fitting-single-task; the suite's collect command, task 2 only)
#   1. 150-step AR-only pipeline runs, float32 then bf16, 2 threads, nothing else running, at the
#      default dims (hidden 128, MLP 384, 4 heads / 2 KV heads) and at twice the width (hidden 256,
#      MLP 768, 8 heads / 4 KV heads); s/step over the training log's steps 25-125 (step-time.txt)
#   2. the pilot the step time points at: a default-dims float32 AR target (P) and a twice-as-wide
#      bf16 one (W) on the same demos, the same BUDGET minutes (default 14), one thread each, side
#      by side; held-out metrics (metrics.txt) and the closed loop on task 2's init states 25-49
#      (no demo used them: the demos are the first 20 successes of 0-44, here 0-19), two shards
#      (closed-loop.jsonl, pilot.txt)
# Needs .venv-sim (the collector) and .venv-train. Runs in data/exp-bf16 (not committed).
set -euo pipefail
cd "$(dirname "$0")/../.."
HERE=results/bf16-autocast
W=data/exp-bf16
TASK_FILE=data/libero/libero_spatial/pick_up_the_black_bowl_from_table_center_and_place_it_on_the_plate_demo.hdf5
SUITE=libero_spatial
# shellcheck source=../closed-loop-lib.sh
source results/closed-loop-lib.sh
mkdir -p $W
# 0. the demos
[ -f $TASK_FILE ] || .venv-sim/bin/python -m wasd_sim.collect --suite libero_spatial --tasks 2 --episodes 20 \
  --max-attempts 60 --noise 0.2 --init-states 0-44 --seed 0 --out data/libero > $W/collect.log 2>&1
sha256sum $TASK_FILE > $HERE/data-sha256.txt
# 1. step time
train() {  # name, extra args
  [ -f $W/$1/pipeline_summary.json ] || .venv-train/bin/python -m wasd_train.pipeline --demos $TASK_FILE \
    --out $W/$1 --ar-only --seed 0 --threads 2 --max-steps 150 --budget-minutes 10 "${@:2}" > $W/$1.log 2>&1
}
WIDE="--hidden 256 --intermediate 768 --heads 8 --kv-heads 4"
train step-fp32
train step-bf16 --autocast bf16
# shellcheck disable=SC2086  # WIDE is a list of options
train step-h256-fp32 $WIDE
# shellcheck disable=SC2086
train step-h256-bf16 $WIDE --autocast bf16
.venv-train/bin/python - $W <<'PY' > $HERE/step-time.txt
import json, sys
w = sys.argv[1]
print("# s/step of the AR target stage between its logged steps 25 and 125 (training_log.json history), 2 threads")
def rate(run):
    h = {e["step"]: e["t"] for e in json.load(open(f"{w}/{run}/ar_target/training_log.json"))["history"]}
    return (h[125] - h[25]) / 100
for dims, pre in (("default dims (hidden 128)", "step"), ("hidden 256", "step-h256")):
    f32, b16 = rate(f"{pre}-fp32"), rate(f"{pre}-bf16")
    print(f"{dims}: float32 {f32:.4f} s/step, bf16 {b16:.4f} s/step; bf16 takes {b16 / f32:.3f} of the time "
          f"({f32 / b16:.2f}x the steps per budget)")
PY

# 2. the pilot: default float32 (P) against wide bf16 (W), same minutes, side by side
BUDGET=${BUDGET:-14}
pilot() {  # name, extra args
  [ -f $W/$1/pipeline_summary.json ] || .venv-train/bin/python -m wasd_train.pipeline --demos $TASK_FILE \
    --out $W/$1 --ar-only --seed 0 --threads 1 --budget-minutes $BUDGET "${@:2}" > $W/$1.log 2>&1
  ar_policy_toml "task-2 AR $1" "results/bf16-autocast/run.sh step 2" > $W/$1/$1.toml
}
pilot P-fp32 &
# shellcheck disable=SC2086
pilot W-h256-bf16 $WIDE --autocast bf16; wait
.venv-train/bin/python results/fitting-single-task/diagnostics.py metrics $W/P-fp32/ar_target $W/W-h256-bf16/ar_target > $HERE/metrics.txt
for i in 0 1; do
  .venv-sim/bin/python -m wasd_eval.run --suites libero_spatial --tasks 2 --episodes 25-49 --shard $i/2 \
    --configs $W/P-fp32/P-fp32.toml $W/W-h256-bf16/W-h256-bf16.toml --out $W/closed-loop-$i.jsonl --no-progress &
done; wait
cat $W/closed-loop-0.jsonl $W/closed-loop-1.jsonl > $HERE/closed-loop.jsonl
.venv-sim/bin/python - $HERE/closed-loop.jsonl <<'PY' > $HERE/pilot.txt
import sys
sys.path.insert(0, "results/fitting-single-task")
from diagnostics import fisher_p, rows
by = {}
for r in rows([sys.argv[1]]):
    by.setdefault(r["config"], []).append(r)
print("# closed loop, LIBERO-Spatial task 2, init states 25-49 (unseen), 220 steps")
for c, rs in by.items():
    print(f"{c}: {sum(r['success'] for r in rs)}/{len(rs)} successes (steps {sorted(r['steps'] for r in rs if r['success'])}), "
          f"contact (min finger-bowl <= 0) in {sum(r['min_finger_object_m'] <= 0 for r in rs)}")
(a, n), (b, m) = ((sum(r["success"] for r in rs), len(rs)) for rs in by.values())
print(f"Fisher exact two-sided p = {fisher_p(a, n, b, m):.3f}")
PY
