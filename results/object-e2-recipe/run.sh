#!/usr/bin/env bash
# results/object-e2-recipe (README.md there): E2's recipe, the best LIBERO-Spatial AR target's
# (results/ema: S2 -> S3 = DAgger round 1 warm start -> E2 = S3 continued on its own data with
# --ema 0.999), carried to LIBERO-Object, where its first two steps exist: O1 (= S2, 1/50) and
# O2 (= S3, 0/50; results/suite-ar-object). O3 = O2 warm-started on O2's own data (the 200 demos +
# O1's DAgger round 1, regenerated with the commands that made them), LR 1e-3, --ema 0.999, seed 0,
# 2 threads, BUDGET minutes (default 60: what one session on a fresh VM leaves after the data).
# Then O3 in closed loop (10 tasks x init states 45-49, a fresh env per episode, two shards), the
# Fisher tests against O1 and O2, the held-out metrics, the gripper tilt and the open-loop replay.
# Needs .venv-sim (+ the wasd wheel) and .venv-train: scripts/test-eval-smoke.sh builds both.
# Wall clock on the 2-core AMD EPYC VM (session 24): see README.md (clock.txt has the readings).
set -euo pipefail
cd "$(dirname "$0")/../.."
HERE=results/object-e2-recipe
D=results/fitting-single-task/diagnostics.py
SUITE=libero_object
DEMOS=data/libero/libero_object
BUDGET=${BUDGET:-60}
O1=results/suite-ar-object/O1-object-ar-100min
O2=results/suite-ar-object/O2-object-dagger1-warm
DAG=data/dagger/libero_object
WORK=data/exp-object-e2
# shellcheck source=../closed-loop-lib.sh
source results/closed-loop-lib.sh
mkdir -p $WORK $HERE

# 1. the data, with the commands that made O2's (results/suite-ar-object/run.sh): 20 demos per task
#    from init states 0-44, two collectors; O1 drives DAgger round 1 on training init states 0-9
if [ "$(ls $DEMOS/*_demo.hdf5 2>/dev/null | wc -l)" -lt 10 ]; then
  for t in 0-4 5-9; do
    .venv-sim/bin/python -m wasd_sim.collect --suite $SUITE --tasks $t --episodes 20 --max-attempts 60 \
      --noise 0.2 --init-states 0-44 --seed 0 --out data/libero > $WORK/collect-$t.log 2> $WORK/collect-$t.err &
  done; wait
fi
.venv-sim/bin/python -m wasd_sim.collect --suite $SUITE --out data/libero --summary-only --summary $HERE/demos.json
WASD_ROLLOUTS_ONLY=1 scripts/dagger-libero.sh $SUITE $O1/policy.toml 1
for f in $DAG/round-1/$SUITE/*_dagger.hdf5; do
  echo "== $(basename "$f")"; .venv-sim/bin/python $D dagger "$f" 2>/dev/null | cut -c1-110
done > $HERE/dagger-round1-rollouts-this-vm.txt
{ echo "# diff $O1/dagger-round1-rollouts.txt (Xeon VM, session 13: O2's round 1) $HERE/dagger-round1-rollouts-this-vm.txt (AMD EPYC VM, session 24)"
  diff $O1/dagger-round1-rollouts.txt $HERE/dagger-round1-rollouts-this-vm.txt || true
} > $HERE/dagger-round1-xeon-vs-epyc.diff

# 2. O3: O2 continued on its own data with E2's settings
RUN=$WORK/O3-object-o2-continued
[ -f $RUN/pipeline_summary.json ] || \
  .venv-train/bin/python -m wasd_train.pipeline --demos $DEMOS $DAG/round-1/$SUITE --out $RUN \
    --ar-only --init-from $O2/ar_target --lr 1e-3 --ema 0.999 --budget-minutes $BUDGET \
    --seed 0 --threads 2 > $WORK/O3-train.log 2>&1
{ echo "# the data of each training run, from its pipeline.log (the same commands: O2's data made on the Xeon VM,"
  echo "# O3's on the session-24 AMD EPYC VM; the content sha256 is logged since session 18 only)"
  data_lines $O2 $RUN
} > $HERE/data-sha256.txt

# 3. the committed model directory (the moving average, as E2's), its closed loop and summaries
O3=$HERE/O3-object-o2-continued-ema
install_ar_model $RUN $O3
ar_policy_toml "libero_object AR O3-ema (O2 continued on its own data: ema weights)" \
  "O3-ema: O2 warm-started on the demos + O1's DAgger round 1, LR 1e-3, --ema 0.999 (results/object-e2-recipe/run.sh);" \
  "the moving average of the weights" > $O3/policy.toml
[ -s $O3/closed-loop.jsonl ] || closed_loop_and_summaries $O3 $WORK/closed-loop-O3
for m in $O1 $O2; do
  .venv-sim/bin/python $D fisher $m/closed-loop.jsonl $O3/closed-loop.jsonl
done > $O3/fisher.txt
.venv-sim/bin/python $D fisher results/ema/E2-spatial-dagger1-warm-ema-ema/closed-loop.jsonl $O3/closed-loop.jsonl >> $O3/fisher.txt
.venv-sim/bin/python $D tilt $O3/closed-loop.jsonl > $O3/tilt.txt
python3 results/suite-ar-object/summaries.py receptacle $O3/closed-loop.jsonl > $O3/receptacle-distance.txt

# 4. open-loop replay of the first and last demo of each task file (the last one held out), O2 and
#    O3 on this machine's demos
replay_table $WORK $O2 $O3 > $HERE/replay-open-loop.txt

# 5. the paired control: the same run's last weights (ar_target_raw), closed loop on the same episodes
O3R=$HERE/O3-object-o2-continued-raw
mkdir -p $O3R
rm -rf $O3R/ar_target && cp -r $RUN/ar_target_raw $O3R/ar_target
cp $RUN/pipeline.log $O3R/
ar_policy_toml "libero_object AR O3-raw (O2 continued on its own data: last weights)" \
  "O3-raw: the same run as O3-ema (results/object-e2-recipe/run.sh), its last weights, not averaged" > $O3R/policy.toml
[ -s $O3R/closed-loop.jsonl ] || closed_loop_and_summaries $O3R $WORK/closed-loop-O3-raw
.venv-sim/bin/python $D fisher $O3R/closed-loop.jsonl $O3/closed-loop.jsonl > $HERE/raw-vs-ema-fisher.txt
.venv-sim/bin/python $D compare $O3R/closed-loop.jsonl $O3/closed-loop.jsonl > $HERE/raw-vs-ema-episodes.txt
