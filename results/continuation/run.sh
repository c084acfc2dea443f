#!/usr/bin/env bash
# results/continuation (README.md there): does more of E2's own recipe keep climbing?
# E3 = E2 (results/ema, the best LIBERO-Spatial AR target, 13/50) warm-started again on E2's data
# recipe (the 200 demos + DAgger round 1 driven by S2 from init states 0-9, regenerated with the same
# commands on the machine at hand: see step 1), E2's settings (LR 1e-3,
# --ema 0.999, seed 0, 2 threads), for a budget of BUDGET minutes (default 70: what one session on a
# fresh VM leaves after regenerating the data). Then E2 and E3 in closed loop on the same machine (10 tasks x
# init states 45-49, a fresh env per episode), the Fisher tests and the open-loop replay of 20 demos.
# Needs .venv-train, .venv-sim (+ the wasd wheel: scripts/test-eval-smoke.sh builds both venvs' parts).
# Wall clock on the 2-core AMD EPYC VM (session 18): ~45 min demos (two collectors; the wheel's
# release build shared the first 20 min), ~32 min round-1 rollouts (two processes), BUDGET + ~3 min
# training, ~15 min per closed loop alone (two shards).
set -euo pipefail
cd "$(dirname "$0")/../.."
HERE=results/continuation
D=results/fitting-single-task/diagnostics.py
SUITE=libero_spatial
DEMOS=data/libero/libero_spatial
BUDGET=${BUDGET:-70}
source results/closed-loop-lib.sh
S2=results/suite-ar-spatial/S2-spatial-ar-100min
E2=results/ema/E2-spatial-dagger1-warm-ema-ema
DAG=data/dagger/libero_spatial
WORK=data/exp-continuation
mkdir -p $WORK

# 1. the data, regenerated with the commands that made it. On one machine these commands repeat
#    (session 12 regenerated round 1 with a byte-identical summary); on another CPU they drift: on the
#    session-18 AMD EPYC VM 11 of the 100 round-1 rollouts went otherwise than on the Xeon VM that
#    made E2's data (dagger-round1-xeon-vs-epyc.diff) and the demos have 37090 training frames against
#    37108. The pipeline's data content sha256 (new in session 18) tells the next regeneration apart.
if [ "$(ls $DEMOS/*_demo.hdf5 2>/dev/null | wc -l)" -lt 10 ]; then
  for t in 0-4 5-9; do
    .venv-sim/bin/python -m wasd_sim.collect --suite $SUITE --tasks $t --episodes 20 --max-attempts 60 \
      --noise 0.2 --init-states 0-44 --seed 0 --out data/libero > $WORK/collect-$t.log 2>&1 &
  done; wait
  # the collectors' final JSON summaries, one line per task
  { echo "# .venv-sim/bin/python -m wasd_sim.collect --suite $SUITE --tasks 0-4|5-9 --episodes 20 --max-attempts 60 --noise 0.2 --init-states 0-44 --seed 0 --out data/libero"
    echo "# (two collectors side by side; their final JSON summaries)"; echo "# task demos attempts failed_init_states"
    for t in 0-4 5-9; do tr '\r' '\n' < $WORK/collect-$t.log | awk '/^\{/{p=1} p'; done | .venv-sim/bin/python -c "
import json, sys
txt, dec, i, n_d, n_a = sys.stdin.read(), json.JSONDecoder(), 0, 0, 0
while txt[i:].strip():
    rest = txt[i:].lstrip(); o, n = dec.raw_decode(rest); i = len(txt) - len(rest) + n
    for t in o['tasks']:
        print(t['task_id'], t['demos'], t['attempts'], t['failed']); n_d += t['demos']; n_a += t['attempts']
print('all', n_d, n_a)"; } > $HERE/collect-this-vm.txt
fi
WASD_ROLLOUTS_ONLY=1 scripts/dagger-libero.sh $SUITE $S2/policy.toml 1
for f in $DAG/round-1/$SUITE/*_dagger.hdf5; do
  echo "== $(basename "$f")"; .venv-sim/bin/python $D dagger "$f" 2>/dev/null | cut -c1-110
done > $HERE/dagger-round1-rollouts-this-vm.txt
{ echo "# diff results/suite-ar-spatial/S5-spatial-dagger12-warm/dagger-round1-rollouts.txt (Xeon VM, session 12: E2's round 1) $HERE/dagger-round1-rollouts-this-vm.txt (AMD EPYC VM, session 18)"
  diff results/suite-ar-spatial/S5-spatial-dagger12-warm/dagger-round1-rollouts.txt $HERE/dagger-round1-rollouts-this-vm.txt || true
} > $HERE/dagger-round1-xeon-vs-epyc.diff

# 1b. E2 in closed loop on this machine: E2's 13/50 was measured on the Xeon VM, and the simulation
#     and the policy's kernels differ between CPUs, so E3 is compared with E2 measured here
[ -s $HERE/E2-closed-loop-this-vm.jsonl ] || closed_loop $E2 $WORK/closed-loop-E2 $HERE/E2-closed-loop-this-vm.jsonl
.venv-sim/bin/python $D fisher $E2/closed-loop.jsonl $HERE/E2-closed-loop-this-vm.jsonl > $HERE/E2-xeon-vs-this-vm-fisher.txt
.venv-sim/bin/python $D compare $E2/closed-loop.jsonl $HERE/E2-closed-loop-this-vm.jsonl > $HERE/E2-xeon-vs-this-vm-episodes.txt
.venv-sim/bin/python $D per-task $HERE/E2-closed-loop-this-vm.jsonl > $HERE/E2-per-task-this-vm.txt
.venv-sim/bin/python -m wasd_eval.report $HERE/E2-closed-loop-this-vm.jsonl --out $HERE/E2-report-this-vm.md

# 2. E3: E2 continued on the same data with the same settings
RUN=$WORK/E3-spatial-e2-continued
[ -f $RUN/pipeline_summary.json ] || \
  .venv-train/bin/python -m wasd_train.pipeline --demos $DEMOS $DAG/round-1/$SUITE --out $RUN \
    --ar-only --init-from $E2/ar_target --lr 1e-3 --ema 0.999 --budget-minutes $BUDGET \
    --seed 0 --threads 2 > $WORK/E3-train.log 2>&1
{ echo "# the data of each training run, from its pipeline.log (the same commands: E2's data made on the Xeon VM,"
  echo "# E3's on the session-18 AMD EPYC VM; the content sha256 is logged since session 18 only)"
  data_lines $E2 $RUN
} > $HERE/data-sha256.txt

# 3. the committed model directory (the moving average, as E2's), its closed loop and summaries
E3=$HERE/E3-spatial-e2-continued-ema
mkdir -p $E3
rm -rf $E3/ar_target && cp -r $RUN/ar_target $E3/ar_target
cp $RUN/pipeline.log $E3/
ar_policy_toml "libero_spatial AR E3-ema (E2 continued on its own data: ema weights)" \
  "E3-ema: E2 warm-started again on the demos + DAgger round 1, LR 1e-3, --ema 0.999 (results/continuation/run.sh);" \
  "the moving average of the weights" > $E3/policy.toml
[ -s $E3/closed-loop.jsonl ] || closed_loop_and_summaries $E3 $WORK/closed-loop-E3
.venv-sim/bin/python $D fisher $HERE/E2-closed-loop-this-vm.jsonl $E3/closed-loop.jsonl > $HERE/E2-vs-E3-fisher.txt

# 4. open-loop replay of the first and last demo of each task file (the last one held out), both
#    models on this machine's demos
replay_table $WORK $E2 $E3 > $HERE/replay-open-loop.txt
