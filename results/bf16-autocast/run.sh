#!/usr/bin/env bash
# results/bf16-autocast (README.md there): does `wasd_train.pipeline --autocast bf16` (the target
# stages' forward passes in bfloat16 under torch.autocast; weights, optimizer, losses, evaluation
# and export float32) buy AR-target steps on a CPU with AMX, and does a budget-matched bf16 model
# fit and act as well as the float32 one? The single-task bench of results/fitting-single-task
# (LIBERO-Spatial task 2, 20 demos, AR only, the pipeline's defaults), on this session's VM:
#   0. the task's 20 demos (the suite's collect command, task 2 only)
#   1. step time: 150-step AR-only runs, float32 then bf16, 2 threads, nothing else running;
#      s/step over the training log's steps 25-125 (step-time.txt)
#   2. P (float32) and Q (bf16): the same BUDGET minutes (default 14), one thread each, side by side
#   3. held-out metrics (metrics.txt) and the closed loop on init states 25-49 (no demo used
#      them: the demos are the first 20 successes of 0-44, here 0-19), two shards (closed-loop.jsonl,
#      per-task success, Fisher's exact test: summary.txt)
# Needs .venv-sim (+ the wasd wheel: scripts/test-eval-smoke.sh) and .venv-train. Model
# directories in data/exp-bf16 (not committed: single-task models).
set -euo pipefail
cd "$(dirname "$0")/../.."
HERE=results/bf16-autocast
W=data/exp-bf16
BUDGET=${BUDGET:-14}
D=results/fitting-single-task/diagnostics.py
TASK_FILE=data/libero/libero_spatial/pick_up_the_black_bowl_from_table_center_and_place_it_on_the_plate_demo.hdf5
mkdir -p $W
# 0. the demos
[ -f $TASK_FILE ] || .venv-sim/bin/python -m wasd_sim.collect --suite libero_spatial --tasks 2 --episodes 20 \
  --max-attempts 60 --noise 0.2 --init-states 0-44 --seed 0 --out data/libero > $W/collect.log 2>&1
sha256sum $TASK_FILE > $HERE/data-sha256.txt
# 1. step time
train() {  # name, threads, extra args
  [ -f $W/$1/pipeline_summary.json ] || .venv-train/bin/python -m wasd_train.pipeline --demos $TASK_FILE \
    --out $W/$1 --ar-only --seed 0 --threads "$2" "${@:3}" > $W/$1.log 2>&1
}
train step-fp32 2 --max-steps 150 --budget-minutes 10
train step-bf16 2 --max-steps 150 --budget-minutes 10 --autocast bf16
.venv-train/bin/python - $W/step-fp32 $W/step-bf16 > $HERE/step-time.txt <<'PY'
import json, sys
print("# s/step of the AR target stage between its logged steps 25 and 125 (training_log.json history), 2 threads")
rates = []
for d in sys.argv[1:]:
    h = {e["step"]: e["t"] for e in json.load(open(f"{d}/ar_target/training_log.json"))["history"]}
    rates.append((h[125] - h[25]) / 100)
    print(f"{d}: {rates[-1]:.4f} s/step")
print(f"bf16 / float32: {rates[1] / rates[0]:.3f} of the time per step ({rates[0] / rates[1]:.2f}x the steps per budget)")
PY
# 2. the budget-matched pair, side by side
train P-fp32 1 --budget-minutes $BUDGET &
train Q-bf16 1 --budget-minutes $BUDGET --autocast bf16; wait
for m in P-fp32 Q-bf16; do
  cat > $W/$m/$m.toml <<TOML
name = "task-2 AR $m"
[target]
dir = "ar_target"
unnorm_key = "libero_spatial"
[world_bias]
kind = "none"
TOML
done
.venv-train/bin/python $D metrics $W/P-fp32/ar_target $W/Q-bf16/ar_target > $HERE/metrics.txt
# 3. closed loop on the 25 unseen init states
for i in 0 1; do
  .venv-sim/bin/python -m wasd_eval.run --suites libero_spatial --tasks 2 --episodes 25-49 --shard $i/2 \
    --configs $W/P-fp32/P-fp32.toml $W/Q-bf16/Q-bf16.toml --out $W/closed-loop-$i.jsonl --no-progress &
done; wait
cat $W/closed-loop-0.jsonl $W/closed-loop-1.jsonl > $HERE/closed-loop.jsonl
{ for m in P-fp32 Q-bf16; do
    echo "$m: $(grep -o 'ar_target: [0-9]* steps' $W/$m/pipeline.log | head -1)"
  done
  .venv-sim/bin/python - $HERE/closed-loop.jsonl <<'PY'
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
} > $HERE/summary.txt
