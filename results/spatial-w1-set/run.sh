#!/usr/bin/env bash
# results/spatial-w1-set (README.md there): the bundled LIBERO-Spatial set (models/libero_spatial)
# rebuilt on W1 (results/spatial-proprio: the press-demo recipe with the gripper state input,
# 57/100 closed loop on the unseen init states 45-49 + 25-29), as results/object-v1-set did for
# LIBERO-Object, and the decoding configurations in closed loop on it.
# 1. wasd_train.pipeline --ar-target-from W1 --proprio gripper: W1's AR target as is; the VAE, the
#    WA target (WAB + LoRA + next-frame latent loss), the no-video ablation and both EAGLE drafters
#    trained on it, on W1's data (the 200 press-expert demos), BUDGET minutes (default 60) on 2
#    threads, seed 0; every target takes the gripper state (manifest `proprio`, `requires`);
# 2. the prompt-window drafters (drafter_{ar,wa}_w8, the *-rho10-chain2 configs) distilled again
#    from those targets as they are (--targets-from, --drafter-prompt-window 8, W8_BUDGET minutes,
#    default 10);
# 3. the set installed as models/libero_spatial (the earlier set, E2's, stays in git history), with
#    its HeiSD retrieval store (first 5 demos of every task, one collection per task), demos.json,
#    and the recorded frames of the spatial bench re-recorded from these demos with the gripper
#    state (fixtures/observations/libero_spatial: the bench refuses a proprio target without it);
# 4. HeiSD's per-suite files for the new store and demos (results/heisd-spec steps 2-3): the hybrid
#    boundary's statistics (wasd_eval.hybrid_stats, every demo), the verify-skip calibration of the
#    retrieval and the hybrid config (wasd_eval.calibrate_skip, demos 5-7 of every task: not in the
#    store), and both configs' threshold / metric lines set to what those files chose;
# 5. the configurations CONFIGS (default: WA AR, WA-SpecDec rho=10 chain 2, Spec-VLA rho=10 chain 2)
#    on the 10 tasks x init states 45-49 through configs/libero-spatial-*.toml, two shards side by
#    side (scripts/closed-loop-libero.sh: every configuration on the same episodes, in turn per
#    episode, resumable); the AR config on init state 45 of every task;
# 6. those AR rows against W1's own closed loop (the same weights must give the same actions), the
#    Fisher tests between configurations, per-task successes, per-stage times;
# 7. wasd bench on the re-recorded frames (the main job's 7 configurations, spatial), four runs,
#    kept once written (run it with the machine to itself: the speedups are read from it).
# Needs .venv-train, .venv-sim (+ the wasd wheel) and the demos of results/press-demos/run.sh
# step 1 (data/libero-press/libero_spatial).
set -euo pipefail
cd "$(dirname "$0")/../.."
HERE=results/spatial-w1-set
D=results/fitting-single-task/diagnostics.py
SUITE=libero_spatial
DEMOS=data/libero-press/$SUITE
BUDGET=${BUDGET:-60}
W8_BUDGET=${W8_BUDGET:-10}
read -r -a CONFIGS <<< "${CONFIGS:-wa-ar wa-specdec-rho10-chain2 specvla-rho10-chain2}"
W1=results/spatial-proprio/W1-spatial-e2-press-demos-proprio-ema
WORK=data/exp-promote
RUN=$WORK/spatial-w1
RUN8=$WORK/spatial-w1-w8
MODELS=models/$SUITE
CFG=configs/libero-spatial-wa-heisd.toml
HYB=configs/libero-spatial-wa-heisd-hybrid.toml
mkdir -p $WORK

# 1. the set on W1
[ -f $RUN/pipeline_summary.json ] || \
  .venv-train/bin/python -m wasd_train.pipeline --demos $DEMOS --out $RUN \
    --ar-target-from $W1/ar_target --proprio gripper --budget-minutes $BUDGET --seed 0 --threads 2

# 2. the prompt-window drafters on its targets
[ -f $RUN8/pipeline_summary.json ] || \
  .venv-train/bin/python -m wasd_train.pipeline --demos $DEMOS --out $RUN8 --targets-from $RUN \
    --proprio gripper --drafter-prompt-window 8 --budget-minutes $W8_BUDGET --seed 0 --threads 2

# 3. installed as the bundled LIBERO-Spatial set
if ! cmp -s $RUN/wa_target/decoder_model_merged.onnx $MODELS/wa_target/decoder_model_merged.onnx; then
  for m in ar_target wa_target wa_novideo_target drafter_ar drafter_wa; do
    rm -rf ${MODELS:?}/$m && cp -r $RUN/$m $MODELS/$m
  done
  for m in drafter_ar_w8 drafter_wa_w8; do
    rm -rf ${MODELS:?}/$m && cp -r $RUN8/${m%_w8} $MODELS/$m
  done
  cp $RUN/pipeline.log $RUN/pipeline_summary.json $RUN/vae_training_log.json $MODELS/
  cp $RUN8/pipeline.log $MODELS/pipeline-w8.log
  cp $RUN8/pipeline_summary.json $MODELS/pipeline_summary-w8.json
  # the earlier set's HeiSD files describe its store and demos: made again in step 4
  rm -f $MODELS/heisd_skip_calibration.json $MODELS/heisd_hybrid_skip_calibration.json $MODELS/hybrid_metric_stats.json
  .venv-sim/bin/python -m wasd_sim.collect --suite $SUITE --out data/libero-press --summary-only \
    --summary $MODELS/demos.json > /dev/null
  .venv-train/bin/python -m wasd_train.retrieval_store --model $MODELS/wa_target --world-bias \
    --demos $DEMOS/*.hdf5 --demos-per-file 5 --out $MODELS/retrieval_wa.wret > $MODELS/retrieval_wa.json
  rm -f fixtures/observations/$SUITE/*.png
  .venv-sim/bin/python scripts/record_libero_observations.py --demos $DEMOS \
    --out fixtures/observations/$SUITE --frames 3
fi

# 4. HeiSD's files: the hybrid metric's statistics, then both skip calibrations, each config's
#    lines set from them (the threshold does not change the pairs: calibrate_skip turns skip off)
set_lines() {
  .venv-sim/bin/python - "$@" <<'PY'
import json, re, sys
kind, path, src = sys.argv[1:]
text, st = open(path).read(), json.load(open(src))
if kind == "threshold":
    new = re.sub(r"(\[verifier\.heisd\.skip\]\nthreshold = )\S+", lambda m: m.group(1) + repr(st["threshold"]), text)
else:
    assert re.search(rf"\nwindow = {st['window']}\nalpha = {st['alpha']}\n", text), "window/alpha differ"
    for k in ("radius", "path"):
        new = re.sub(rf"\n{k} = \{{[^}}\n]*\}}", f"\n{k} = {{ min = {st[k]['min']!r}, p95 = {st[k]['p95']!r} }}", text)
        text = new
assert new.count("\n") == text.count("\n")
open(path, "w").write(new)
PY
}
[ -s $MODELS/hybrid_metric_stats.json ] || \
  .venv-sim/bin/python -m wasd_eval.hybrid_stats --demos $DEMOS --out $MODELS/hybrid_metric_stats.json > $HERE/hybrid-stats.log
set_lines metric $HYB $MODELS/hybrid_metric_stats.json
[ -s $MODELS/heisd_skip_calibration.json ] || \
  .venv-sim/bin/python -m wasd_eval.calibrate_skip --config $CFG --demos $DEMOS \
    --first-demo 5 --per-file 3 --out $MODELS/heisd_skip_calibration.json > $HERE/held-out.log
[ -s $MODELS/heisd_hybrid_skip_calibration.json ] || \
  .venv-sim/bin/python -m wasd_eval.calibrate_skip --config $HYB --demos $DEMOS \
    --first-demo 5 --per-file 3 --out $MODELS/heisd_hybrid_skip_calibration.json > $HERE/hybrid-held-out.log
set_lines threshold $CFG $MODELS/heisd_skip_calibration.json
set_lines threshold $HYB $MODELS/heisd_hybrid_skip_calibration.json

# 5. the closed loop; the AR config on init state 45 of every task (10 episodes) beside it: its
#    45-49 and 25-29 episodes are W1's own closed loop (results/spatial-proprio) if it repeats W1's
#    actions there (the same weights, re-exported by --ar-target-from)
WASD_EVAL_SUITES=$SUITE WASD_EVAL_SHARDS=2 scripts/closed-loop-libero.sh $HERE "${CONFIGS[@]}"
WASD_EVAL_SUITES=$SUITE WASD_EVAL_EPISODES=45 WASD_EVAL_SHARDS=2 scripts/closed-loop-libero.sh $HERE/ar-check ar

# 6. determinism against W1's own closed loop (diagnostics.py compare: per episode, the sha256 of
#    the executed actions), Fisher tests against AR (W1's 45-49 rows) and WA AR, per-task
#    successes, stage times
cat $HERE/ar-check/$SUITE.shard*-of-2.jsonl > $WORK/spatial-cl-ar-check.jsonl
.venv-sim/bin/python $D compare $W1/closed-loop-45-49.jsonl $WORK/spatial-cl-ar-check.jsonl > $HERE/ar-vs-w1-closed-loop.txt
for c in "${CONFIGS[@]}"; do
  cat $HERE/$SUITE.shard*-of-2.jsonl | grep "\"config\":\"libero-spatial-$c\"" > $WORK/spatial-cl-$c.jsonl || true
done
{ for c in "${CONFIGS[@]}"; do echo "== ar (W1) vs $c"; .venv-sim/bin/python $D fisher $W1/closed-loop-45-49.jsonl $WORK/spatial-cl-$c.jsonl; done
  for c in "${CONFIGS[@]}"; do
    case $c in wa-specdec-*) echo "== wa-ar vs $c"
      .venv-sim/bin/python $D fisher $WORK/spatial-cl-wa-ar.jsonl $WORK/spatial-cl-$c.jsonl;; esac
  done
} > $HERE/fisher.txt 2>&1 || true
{ echo "== ar (W1)"; .venv-sim/bin/python $D per-task $W1/closed-loop-45-49.jsonl
  for c in "${CONFIGS[@]}"; do echo "== $c"; .venv-sim/bin/python $D per-task $WORK/spatial-cl-$c.jsonl; done; } > $HERE/per-task.txt
.venv-sim/bin/python $D stage-ms $HERE/$SUITE.shard*-of-2.jsonl > $HERE/stage-ms-per-action.txt

# 7. the spatial bench on the re-recorded frames (7 configs x 30 frames x 5), kept once written:
#    bench.txt right after the closed loop, bench-2..4.txt the same command three times more
#    (machine idle; the VM's noise shows between runs), then each fast configuration's speedup
#    against its lossless reference per run (bench_ratios.py -> bench-ratios.txt)
bench() {
  [ -s "$1" ] || WASD_MAIN_REPEAT=5 WASD_MAIN_OBSERVATIONS=fixtures/observations/$SUITE \
    WASD_MAIN_CONFIGS="configs/libero-spatial-ar.toml configs/libero-spatial-specvla-rho10.toml \
configs/libero-spatial-specvla-rho10-chain2.toml configs/libero-spatial-wa-ar.toml \
configs/libero-spatial-wa-exact-tree.toml configs/libero-spatial-wa-specdec-rho10.toml \
configs/libero-spatial-wa-specdec-rho10-chain2.toml" ./scripts/main-job.sh > "$1" 2>&1
}
bench $HERE/bench.txt
for i in 2 3 4; do bench $HERE/bench-$i.txt; done
.venv-sim/bin/python $HERE/bench_ratios.py > $HERE/bench-ratios.txt
