#!/usr/bin/env bash
# results/dagger-e2 (README.md there): does a DAgger round driven by the best policy help where the
# round driven by a weaker one hurt?
# E2 (results/ema, 13/50 on the Xeon VM, 14/50 on the AMD EPYC VM) drives every LIBERO-Spatial task
# from training init states 10-19 (round "2" of data/dagger-e2: the init states S3's round 2 used),
# the expert in labeler mode labels every state. D1 = E2 warm-started on the 200 demos + round 1
# (S2-driven, init states 0-9: E2's own data) + this E2-driven round, LR 1e-3, --ema 0.999, seed 0,
# capped at E3's 4860 steps: the paired comparison with E3 (results/continuation: E2 continued for
# 4860 steps on demos + round 1 alone, 12/50), only the data differs. Then D1 in closed loop (10
# tasks x init states 45-49, a fresh env per episode), the Fisher tests against E2 and E3 measured
# on this machine, and the open-loop replay of the same 20 demos.
# Needs .venv-train, .venv-sim (+ the wasd wheel) and the data of results/continuation/run.sh step 1
# (data/libero/libero_spatial, data/dagger/libero_spatial/round-1). Wall clock on the 2-core AMD
# EPYC VM (session 19, by the clock): ~25 min rollouts (two processes), ~35 min per training, ~15 min
# per closed loop alone (more while a .ci/run shares the machine).
set -euo pipefail
cd "$(dirname "$0")/../.."
HERE=results/dagger-e2
D=results/fitting-single-task/diagnostics.py
SUITE=libero_spatial
DEMOS=data/libero/libero_spatial
source results/closed-loop-lib.sh
E2=results/ema/E2-spatial-dagger1-warm-ema-ema
E3=results/continuation/E3-spatial-e2-continued-ema
ROUND1=data/dagger/$SUITE/round-1/$SUITE
DAGE2=data/dagger-e2/$SUITE
WORK=data/exp-dagger-e2
mkdir -p $WORK

# 1. the E2-driven round: init states 10-19 of every task (resumable: finished init states are skipped)
WASD_DAGGER=$DAGE2 WASD_ROLLOUTS_ONLY=1 scripts/dagger-libero.sh $SUITE $E2/policy.toml 2
for f in $DAGE2/round-2/$SUITE/*_dagger.hdf5; do
  echo "== $(basename "$f")"; .venv-sim/bin/python $D dagger "$f" 2>/dev/null | cut -c1-110
done > $HERE/dagger-by-e2-rollouts.txt

# 2. D1: E2 continued on demos + round 1 + the E2-driven round, E3's settings and step count
RUN=$WORK/D1-spatial-dagger-by-e2
[ -f $RUN/pipeline_summary.json ] || \
  .venv-train/bin/python -m wasd_train.pipeline --demos $DEMOS $ROUND1 $DAGE2/round-2/$SUITE --out $RUN \
    --ar-only --init-from $E2/ar_target --lr 1e-3 --ema 0.999 --budget-minutes 70 --max-steps 4860 \
    --seed 0 --threads 2 > $WORK/D1-train.log 2>&1

# 3. the committed model directory (the moving average, as E2's and E3's), closed loop, summaries
D1=$HERE/D1-spatial-dagger-by-e2-ema
install_ar_model $RUN $D1
ar_policy_toml "libero_spatial AR D1-ema (E2 + demos, DAgger round 1 and an E2-driven round: ema weights)" \
  "D1-ema: E2 warm-started on the demos + DAgger round 1 + E2's own DAgger round (init states 10-19)," \
  "LR 1e-3, --ema 0.999, 4860 steps (results/dagger-e2/run.sh); the moving average of the weights" > $D1/policy.toml
[ -s $D1/closed-loop.jsonl ] || closed_loop_and_summaries $D1 $WORK/closed-loop-D1
for m in E2:results/continuation/E2-closed-loop-this-vm.jsonl E3:$E3/closed-loop.jsonl; do
  .venv-sim/bin/python $D fisher ${m#*:} $D1/closed-loop.jsonl > $HERE/${m%%:*}-vs-D1-fisher.txt
done

# 4. D2: D1 with the failed rollouts' tails cut (--dagger-fail-max-steps 120: a failed rollout runs
#    to the 220-step limit, its tail is the policy stuck where it failed; successes stay whole, the
#    longest in these rounds: 157 and 217 steps), the paired comparison with D1
RUN2=$WORK/D2-spatial-dagger-by-e2-cut120
[ -f $RUN2/pipeline_summary.json ] || \
  .venv-train/bin/python -m wasd_train.pipeline --demos $DEMOS $ROUND1 $DAGE2/round-2/$SUITE --out $RUN2 \
    --ar-only --init-from $E2/ar_target --lr 1e-3 --ema 0.999 --budget-minutes 70 --max-steps 4860 \
    --dagger-fail-max-steps 120 --seed 0 --threads 2 > $WORK/D2-train.log 2>&1
D2=$HERE/D2-spatial-dagger-by-e2-cut120-ema
install_ar_model $RUN2 $D2
ar_policy_toml "libero_spatial AR D2-ema (D1 with failed DAgger rollouts cut to 120 steps: ema weights)" \
  "D2-ema: D1's recipe (results/dagger-e2/run.sh) with --dagger-fail-max-steps 120;" \
  "the moving average of the weights" > $D2/policy.toml
[ -s $D2/closed-loop.jsonl ] || closed_loop_and_summaries $D2 $WORK/closed-loop-D2
for m in E2:results/continuation/E2-closed-loop-this-vm.jsonl E3:$E3/closed-loop.jsonl D1:$D1/closed-loop.jsonl; do
  .venv-sim/bin/python $D fisher ${m#*:} $D2/closed-loop.jsonl > $HERE/${m%%:*}-vs-D2-fisher.txt
done
# open-loop replay of the first and last demo of each task file (the last one held out), D1 and D2;
# E2's and E3's replays of the same demos on this machine: results/continuation/replay-open-loop.txt
replay_table $WORK $D1 $D2 > $HERE/replay-open-loop.txt

# 5. what is in the DAgger labels: the share clipped by E2's action range (its q01/q99, which every
#    warm start here keeps: --norm-stats init), per data source; the policies' chatter in closed
#    loop; the DAgger labeler on the demos' own states (does it label them as the demos do?)
{ for a in $DEMOS $ROUND1 $DAGE2/round-2/$SUITE; do
    echo "== $a"; .venv-train/bin/python $D clip $E2/ar_target $a | grep -v '^pick'; done; } > $HERE/clip-by-source.txt
.venv-sim/bin/python $D chatter results/continuation/E2-closed-loop-this-vm.jsonl $E3/closed-loop.jsonl \
  $D1/closed-loop.jsonl $D2/closed-loop.jsonl > $HERE/chatter.txt
[ -s $HERE/labeler-on-demos.txt ] || for f in $DEMOS/*_demo.hdf5; do
  echo "== $(basename $f)"; .venv-sim/bin/python $D labeler-on-demos "$f" 2 2>/dev/null | grep -v '^\[info\]'
done > $HERE/labeler-on-demos.txt
