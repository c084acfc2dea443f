#!/usr/bin/env bash
# results/object-v1-set (README.md there): the bundled LIBERO-Object set (models/libero_object)
# rebuilt on V1 (results/object-proprio: Q1's recipe with the gripper state input, 70/100 closed
# loop on the unseen init states 45-49 + 25-29), and the decoding configurations in closed loop on it.
# 1. wasd_train.pipeline --ar-target-from V1 --proprio gripper: V1's AR target as is; the VAE, the
#    WA target (WAB + LoRA + next-frame latent loss), the no-video ablation and both EAGLE drafters
#    trained on it, on V1's data (the 200 press-expert demos), BUDGET minutes (default 60) on 2
#    threads, seed 0; every target takes the gripper state (manifest `proprio`, `requires`);
# 2. the prompt-window drafters (drafter_{ar,wa}_w8, the *-rho10-chain2 configs) distilled again
#    from those targets as they are (--targets-from, --drafter-prompt-window 8, W8_BUDGET minutes,
#    default 10, as the earlier set's);
# 3. the set installed as models/libero_object (the earlier set stays in git history), with its
#    HeiSD retrieval store (first 5 demos of every task, one collection per task), demos.json, and
#    the recorded frames of the main job re-recorded from these demos with the gripper state
#    (fixtures/observations/libero_object: the bench refuses a proprio target on frames without it);
# 4. the README's main job on the new set, alone on the machine (main-job.txt);
# 5. the configurations CONFIGS (default: AR, WA AR, Spec-VLA rho=10, WA-SpecDec rho=10) on the 10
#    tasks x init states 45-49 through configs/libero-object-*.toml, two shards side by side
#    (scripts/closed-loop-libero.sh: every configuration on the same episodes, resumable);
# 6. the AR rows against V1's own closed loop (the same weights must give the same actions), the
#    Fisher tests between configurations, per-task successes, per-stage times.
# 7. WA AR and WA-SpecDec chain 2 on 25-29 too (episodes-25-29/summary.txt).
# Needs .venv-train, .venv-sim (+ the wasd wheel) and the demos of results/object-proprio/run.sh
# step 1 (data/libero-press/libero_object).
set -euo pipefail
cd "$(dirname "$0")/../.."
HERE=results/object-v1-set
D=results/fitting-single-task/diagnostics.py
SUITE=libero_object
DEMOS=data/libero-press/$SUITE
BUDGET=${BUDGET:-60}
W8_BUDGET=${W8_BUDGET:-10}
read -r -a CONFIGS <<< "${CONFIGS:-ar wa-ar specvla-rho10 wa-specdec-rho10}"
V1=results/object-proprio/V1-object-o3-press-demos-proprio-ema
WORK=data/exp-promote
RUN=$WORK/object-v1
RUN8=$WORK/object-v1-w8
MODELS=models/$SUITE
mkdir -p $WORK $HERE/heisd-calibration

# 1. the set on V1
[ -f $RUN/pipeline_summary.json ] || \
  .venv-train/bin/python -m wasd_train.pipeline --demos $DEMOS --out $RUN \
    --ar-target-from $V1/ar_target --proprio gripper --budget-minutes $BUDGET --seed 0 --threads 2

# 2. the prompt-window drafters on its targets
[ -f $RUN8/pipeline_summary.json ] || \
  .venv-train/bin/python -m wasd_train.pipeline --demos $DEMOS --out $RUN8 --targets-from $RUN \
    --proprio gripper --drafter-prompt-window 8 --budget-minutes $W8_BUDGET --seed 0 --threads 2

# 3. installed as the bundled LIBERO-Object set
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
  .venv-sim/bin/python -m wasd_sim.collect --suite $SUITE --out data/libero-press --summary-only \
    --summary $MODELS/demos.json > /dev/null
  .venv-train/bin/python -m wasd_train.retrieval_store --model $MODELS/wa_target --world-bias \
    --demos $DEMOS/*.hdf5 --demos-per-file 5 --out $MODELS/retrieval_wa.wret > $MODELS/retrieval_wa.json
  rm -f fixtures/observations/$SUITE/*.png
  .venv-sim/bin/python scripts/record_libero_observations.py --demos $DEMOS --frames 3
fi

# 4. the README's main job on the new set (wasd bench, 7 configs x the 30 recorded frames x 5),
#    with the machine to itself: speedups side by side in one run (kept once written)
[ -s $HERE/main-job.txt ] || WASD_MAIN_REPEAT=5 ./scripts/main-job.sh > $HERE/main-job.txt 2>&1

# 5. the closed loop
WASD_EVAL_SUITES=$SUITE WASD_EVAL_SHARDS=2 scripts/closed-loop-libero.sh $HERE "${CONFIGS[@]}"

# 6. determinism against V1's own closed loop (diagnostics.py compare: per episode, the sha256 of the
#    executed actions), Fisher tests, per-task successes, stage times
for c in "${CONFIGS[@]}"; do
  cat $HERE/$SUITE.shard*-of-2.jsonl | grep "\"config\":\"libero-object-$c\"" > $WORK/object-cl-$c.jsonl || true
done
{ for c in "${CONFIGS[@]:1}"; do echo "== ar vs $c"; .venv-sim/bin/python $D fisher $WORK/object-cl-ar.jsonl $WORK/object-cl-$c.jsonl; done
  for c in "${CONFIGS[@]}"; do
    case $c in wa-specdec-*) echo "== wa-ar vs $c"
      .venv-sim/bin/python $D fisher $WORK/object-cl-wa-ar.jsonl $WORK/object-cl-$c.jsonl;; esac
  done
} > $HERE/fisher.txt 2>&1 || true
.venv-sim/bin/python $D compare $V1/closed-loop-45-49.jsonl $WORK/object-cl-ar.jsonl > $HERE/ar-vs-v1-closed-loop.txt
for c in "${CONFIGS[@]}"; do echo "== $c"; .venv-sim/bin/python $D per-task $WORK/object-cl-$c.jsonl; done > $HERE/per-task.txt
.venv-sim/bin/python $D stage-ms $HERE/$SUITE.shard*-of-2.jsonl > $HERE/stage-ms-per-action.txt

# 7. WA AR and WA-SpecDec rho=10 chain 2 on the unseen init states 25-29 too (AR there = V1's own
#    closed loop, whose actions the bundled AR config repeats: step 6), both halves pooled
M=$HERE/episodes-25-29
mkdir -p $M
for i in 0 1; do
  .venv-sim/bin/python -m wasd_eval.run --suites $SUITE --tasks 0-9 --episodes 25-29 --shard $i/2 \
    --configs configs/libero-object-wa-specdec-rho10-chain2.toml configs/libero-object-wa-ar.toml \
    --out $M/shard$i.jsonl --no-progress > $M/shard$i.log 2>&1 &
done; wait
.venv-sim/bin/python $M/summary.py > $M/summary.txt

# 8. HeiSD's verify-skip threshold for this store (session 40; as results/e2-set step 6): pairs
#    from demos 5-7 of every task (the store holds 0-4) through configs/libero-object-wa-heisd.toml
#    with verify-skip off and top_k = 1 -> models/libero_object/heisd_skip_calibration.json, whose
#    threshold the config carries (test_calibrate_skip.py checks it against the store's hash)
[ -s models/libero_object/heisd_skip_calibration.json ] || \
  .venv-sim/bin/python -m wasd_eval.calibrate_skip --config configs/libero-object-wa-heisd.toml --demos $DEMOS \
    --first-demo 5 --per-file 3 --out models/libero_object/heisd_skip_calibration.json > $HERE/heisd-calibration/held-out.log
