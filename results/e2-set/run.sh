#!/usr/bin/env bash
# results/e2-set (README.md there): the WA-SpecDec model set of LIBERO-Spatial rebuilt on E2 (results/ema,
# the best LIBERO-Spatial AR target: 13/50 on the Xeon VM, 14/50 on the AMD EPYC VM), and the
# decoding configurations in closed loop on it.
# 1. wasd_train.pipeline --ar-target-from E2: E2's AR target as is; the VAE, the WA target (WAB +
#    LoRA + next-frame latent loss), the no-video ablation and both EAGLE drafters trained on it, on
#    E2's data (the 200 demos + DAgger round 1), BUDGET minutes (default 60) on 2 threads, seed 0;
# 2. the set installed as models/libero_spatial (replacing the earlier set)
#    with its HeiSD retrieval store (the earlier set, pipeline as of 3df3d84, stays in git history);
# 3. the configurations CONFIGS (default: AR, WA AR, Spec-VLA rho=10, WA-SpecDec rho=10, WA HeiSD)
#    on the 10 tasks x init states 45-49 through configs/libero-spatial-*.toml, two shards side by
#    side (scripts/closed-loop-libero.sh: every configuration on the same episodes, resumable);
# 4. the AR rows against E2's own closed loop on this VM (results/continuation): the same weights
#    must give the same actions, and the Fisher tests between configurations.
# Steps 2-7 ran with the HeiSD store and config of commit c6fbd63 (one store over the 10 tasks,
# searched whole); since session 22 the bundled ones are task-scoped (results/heisd-spec), so
# a rerun of the HeiSD lines here measures those.
# Needs .venv-train, .venv-sim (+ the wasd wheel) and the data of results/continuation/run.sh step 1
# (data/libero/libero_spatial, data/dagger/libero_spatial/round-1).
set -euo pipefail
cd "$(dirname "$0")/../.."
HERE=results/e2-set
D=results/fitting-single-task/diagnostics.py
SUITE=libero_spatial
DEMOS=data/libero/$SUITE
BUDGET=${BUDGET:-60}
read -r -a CONFIGS <<< "${CONFIGS:-ar wa-ar specvla-rho10 wa-specdec-rho10 wa-heisd}"
E2=results/ema/E2-spatial-dagger1-warm-ema-ema
ROUND1=data/dagger/$SUITE/round-1/$SUITE
WORK=data/exp-promote
RUN=$WORK/spatial-e2
MODELS=models/$SUITE
mkdir -p $WORK

# 1. the set on E2
[ -f $RUN/pipeline_summary.json ] || \
  .venv-train/bin/python -m wasd_train.pipeline --demos $DEMOS $ROUND1 --out $RUN \
    --ar-target-from $E2/ar_target --budget-minutes $BUDGET --seed 0 --threads 2

# 2. installed as the bundled LIBERO-Spatial set, with the HeiSD store (first 5 demos of every task)
if ! cmp -s $RUN/wa_target/decoder_model_merged.onnx $MODELS/wa_target/decoder_model_merged.onnx; then
  for m in ar_target wa_target wa_novideo_target drafter_ar drafter_wa; do
    rm -rf ${MODELS:?}/$m && cp -r $RUN/$m $MODELS/$m
  done
  cp $RUN/pipeline.log $RUN/pipeline_summary.json $RUN/vae_training_log.json $MODELS/
  .venv-sim/bin/python -m wasd_sim.collect --suite $SUITE --out data/libero --summary-only --summary $MODELS/demos.json > /dev/null
  .venv-train/bin/python -m wasd_train.retrieval_store --model $MODELS/wa_target --world-bias \
    --demos $DEMOS/*.hdf5 --demos-per-file 5 --out $MODELS/retrieval_wa.wret > $MODELS/retrieval_wa.json
fi

# 3. the closed loop
WASD_EVAL_SUITES=$SUITE WASD_EVAL_SHARDS=2 scripts/closed-loop-libero.sh $HERE "${CONFIGS[@]}"

# 4. determinism against E2's own closed loop, Fisher tests, per-task successes
.venv-sim/bin/python - $HERE/$SUITE.shard*-of-2.jsonl > $HERE/ar-vs-e2-closed-loop.txt <<'PY'
import json, sys
rows = [json.loads(l) for f in sys.argv[1:] for l in open(f)]
ar = {(r["task"], r["episode"]): r for r in rows if r["config"] == "libero-spatial-ar"}
e2 = {(r["task"], r["episode"]): r for r in map(json.loads, open("results/continuation/E2-closed-loop-this-vm.jsonl"))}
same = [k for k in sorted(ar) if k in e2 and ar[k]["actions_sha256"] == e2[k]["actions_sha256"]]
print("# configs/libero-spatial-ar.toml (models/libero_spatial/ar_target, re-exported from E2 by --ar-target-from)")
print("# vs results/continuation/E2-closed-loop-this-vm.jsonl (E2's own export, same VM kind): per episode, the")
print("# sha256 of the executed actions")
print(f"episodes: {len(ar)}; in both: {sum(k in e2 for k in ar)}; identical actions: {len(same)}")
print(f"success: this run {sum(r['success'] for r in ar.values())}/{len(ar)}, E2's {sum(e2[k]['success'] for k in ar if k in e2)}/{sum(k in e2 for k in ar)}")
for k in sorted(ar):
    if k in e2 and k not in same:
        print("differs:", k, ar[k]["success"], e2[k]["success"], ar[k]["steps"], e2[k]["steps"])
PY
for c in "${CONFIGS[@]:1}"; do
  cat $HERE/$SUITE.shard*-of-2.jsonl | grep "\"config\":\"libero-spatial-$c\"" > $WORK/cl-$c.jsonl || true
done
cat $HERE/$SUITE.shard*-of-2.jsonl | grep '"config":"libero-spatial-ar"' > $WORK/cl-ar.jsonl || true
{ for c in "${CONFIGS[@]:1}"; do echo "== ar vs $c"; .venv-sim/bin/python $D fisher $WORK/cl-ar.jsonl $WORK/cl-$c.jsonl; done
  echo "== wa-ar vs wa-specdec-rho10"; .venv-sim/bin/python $D fisher $WORK/cl-wa-ar.jsonl $WORK/cl-wa-specdec-rho10.jsonl
} > $HERE/fisher.txt 2>&1 || true
for c in "${CONFIGS[@]}"; do echo "== $c"; .venv-sim/bin/python $D per-task $WORK/cl-$c.jsonl; done > $HERE/per-task.txt
# per-stage wall time per action (the Rust policy's stage_us_sum over every step / steps) and the
# HeiSD verify-skip share, per configuration
.venv-sim/bin/python $D stage-ms $HERE/$SUITE.shard*-of-2.jsonl > $HERE/stage-ms-per-action.txt

# 5. HeiSD with verify-skip off (results/e2-set/wa-heisd-noskip.toml), the same episodes; its latency
#    is not compared with the rows above (measured in another run, in session 20 while a .ci/run
#    shared the machine): success, accepted length and target passes only
NS=$HERE/heisd-noskip
mkdir -p $NS
for i in 0 1; do
  .venv-sim/bin/python -m wasd_eval.run --suites $SUITE --tasks 0-9 --episodes 45-49 --shard $i/2 \
    --configs $HERE/wa-heisd-noskip.toml --out $NS/shard$i.jsonl --no-progress > $NS/shard$i.log 2>&1 &
done; wait
.venv-sim/bin/python -m wasd_eval.report $NS/shard0.jsonl $NS/shard1.jsonl --out $NS/report.md
cat $NS/shard0.jsonl $NS/shard1.jsonl > $WORK/cl-wa-heisd-noskip.jsonl
{ .venv-sim/bin/python $D fisher $WORK/cl-ar.jsonl $WORK/cl-wa-heisd-noskip.jsonl
  .venv-sim/bin/python $D fisher $WORK/cl-wa-ar.jsonl $WORK/cl-wa-heisd-noskip.jsonl; } > $NS/fisher.txt 2>&1 || true
.venv-sim/bin/python $D per-task $WORK/cl-wa-heisd-noskip.jsonl > $NS/per-task.txt

# 6. HeiSD's verify-skip threshold calibrated (session 21, wasd_eval.calibrate_skip): pairs from
#    demos 5-7 of every task (the store holds 0-4) through the config's own policy with verify-skip
#    off and top_k = 1 -> heisd-calibration/held-out.json (written to
#    models/libero_spatial/heisd_skip_calibration.json in session 21; moved here in session 22,
#    when the bundled store became task-scoped: results/heisd-spec), whose threshold
#    configs/libero-spatial-wa-heisd.toml carries (1.01: no threshold reaches 90 % precision, never
#    skip); the same on stored demos 0-2 (the top-1 entry is the frame itself: the ceiling of skip
#    precision with perfect retrieval) -> heisd-calibration/stored-frames.json; then the calibrated
#    config on the first init state of every task (10 episodes), which must repeat the
#    verify-skip-off rows (step 5) action for action.
CAL=$HERE/heisd-calibration
mkdir -p $CAL
[ -s $CAL/held-out.json ] || \
  .venv-sim/bin/python -m wasd_eval.calibrate_skip --config configs/libero-spatial-wa-heisd.toml --demos $DEMOS \
    --first-demo 5 --per-file 3 --out $CAL/held-out.json > $CAL/held-out.log
[ -s $CAL/stored-frames.json ] || \
  .venv-sim/bin/python -m wasd_eval.calibrate_skip --config configs/libero-spatial-wa-heisd.toml --demos $DEMOS \
    --first-demo 0 --per-file 3 --out $CAL/stored-frames.json > $CAL/stored-frames.log
HC=$HERE/heisd-calibrated
mkdir -p $HC
.venv-sim/bin/python -m wasd_eval.run --suites $SUITE --tasks 0-9 --episodes 45 \
  --configs configs/libero-spatial-wa-heisd.toml --out $HC/closed-loop.jsonl --no-progress > $HC/closed-loop.log 2>&1
.venv-sim/bin/python - $HC/closed-loop.jsonl $NS/shard0.jsonl $NS/shard1.jsonl > $HC/vs-noskip.txt <<'PY'
import json, sys
cal = [json.loads(l) for l in open(sys.argv[1])]
ns = {(r["task"], r["episode"]): r for f in sys.argv[2:] for r in map(json.loads, open(f))}
same = [r for r in cal if ns[(r["task"], r["episode"])]["actions_sha256"] == r["actions_sha256"]]
print("# configs/libero-spatial-wa-heisd.toml (T_skip calibrated: 1.01) vs results/e2-set/wa-heisd-noskip.toml (verify-skip off)")
print(f"episodes: {len(cal)}; identical executed actions (sha256): {len(same)}; "
      f"skipped rounds: {sum(r.get('skipped_rounds') or 0 for r in cal)}; "
      f"success: calibrated {sum(r['success'] for r in cal)}, skip off {sum(ns[(r['task'], r['episode'])]['success'] for r in cal)}")
PY

# 7. latency side by side (session 21): every configuration on the first init state of every task
#    (10 episodes) in one run with the machine to itself, so the speedups compare; and those
#    episodes against the grid's (identical executed actions expected: determinism across runs).
WASD_EVAL_SUITES=$SUITE WASD_EVAL_EPISODES=45 WASD_EVAL_SHARDS=2 scripts/closed-loop-libero.sh $HERE/side-by-side \
  ar wa-ar wa-novideo-ar specvla-rho5 specvla-rho10 specvla-rho15 specvla-rho20 \
  wa-specdec-rho5 wa-specdec-rho10 wa-specdec-rho15 wa-specdec-rho20 wa-kerv wa-heisd
.venv-sim/bin/python $HERE/side-by-side/compare-with-grid.py > $HERE/side-by-side/vs-grid.txt
