#!/usr/bin/env bash
# One recipe from nothing to a bundled model set, models/<suite>: the chain of training runs that
# produced today's libero_object and libero_spatial sets (their training_config.json files record
# each step's command; the experiment scripts that first ran them are in git history at 30ba686,
# results/{suite-ar-object,suite-ar-spatial,ema,object-e2-recipe,object-proprio,spatial-proprio,
# object-v1-set,spatial-w1-set}/run.sh), as stages of wasd_train.pipeline:
#    1 demos    20 scripted-expert demos per task (init states 0-44, xyz noise 0.2, noise-free
#               labels beside them), two collectors                     (wasd_sim.collect)
#    2 ar1      the AR target from scratch on them, 100 min             (O1 / S2)
#    3 dagger1  ar1 drives DAgger round 1 on init states 0-9, the expert labels every visited
#               state                                                    (scripts/dagger-libero.sh)
#    4 ar2      ar1 warm-started on demos + round 1, LR 1e-3, 90 min      (O2 / S3)
#    5 ar3      ar2 continued on the same data, LR 1e-3, --ema 0.999: 60 min (object) or
#               100 min capped at 13441 steps (spatial)                   (O3 / E2)
#    6 press    20 demos per task of the `press` expert variant, as stage 1
#    7 ar4      ar3 warm-started on the press demos with the gripper-state input (--proprio
#               gripper), LR 1e-3, --ema 0.999, 4860 steps               (V1 / W1)
#    8 set      ar4's AR target as is (--ar-target-from); the VAE, the WA target, the no-video
#               ablation and both EAGLE drafters trained on it, 60 min
#    9 w8       the prompt-window drafters (window 8) distilled again from the set's targets as
#               they are (--targets-from), 10 min
#    9b optimize the decoders' and drafters' shape arithmetic made constant, bit-exact
#               (scripts/optimize-graphs.py --tol 0)
#   10 install  the set copied into the output (default models/<suite>) with its logs and the
#               demos' summary (demos.json)
#   11 store    the HeiSD retrieval store of the WA target (first 5 demos of every task, one
#               collection per task)                                     (wasd_train.retrieval_store)
#   12 heisd    HeiSD's verify-skip calibration on demos 5-7 of every task (not in the store), and
#               for libero_spatial the hybrid drafter's boundary statistics and its calibration
#               first; the configs' threshold / metric lines set from them
#                                   (wasd_eval.calibrate_skip, wasd_eval.hybrid_stats)
#   13 frames   the recorded frames of `wasd bench` (fixtures/observations/<suite>), with the
#               gripper state, from the press demos' held-out demos
#
# libero_goal has no bundled set yet; its recipe is the shorter chain its experts allow (the
# LIBERO-Goal experts of wasd_sim.goal_experts have no `press` variant and cannot label a policy's
# states, so there is no DAgger round and no press demos):
#    1 demos    20 demos per task from the demonstration init states 0-19 only, failed init states
#               tried twice more with other noise seeds (--retries 2)
#    2 ar1      the AR target from scratch with the gripper-state input, 150 min
#    5 ar3      ar1 warm-started on the same demos, LR 1e-3, --ema 0.999, 90 min
#    8-13       as above on ar3's target and the stage-1 demos; the set's configs
#               (configs/libero-goal-*.toml) are made from libero_object's at install
# Expected ~6 h (demos ~35 min: 300-step episodes).
#
# Resumable: a stage whose output exists is skipped (delete a stage's directory to run it again);
# every stage's log is in WORK/logs. The budgets are wall-clock, so a rebuild repeats the recipe,
# not the bytes.
#
# Expected time, full budget, alone on the 2-core VM (from the runs that made the sets): demos and
# press ~22 min each, ar1 100 min, dagger1 ~23 min, ar2 90 min, ar3 60 / 100 min, ar4 ~63 / ~52 min,
# set 60 min, w8 10 min, store + heisd + frames ~15 min: ~7.8 h for libero_object, ~8.2 h for
# libero_spatial. Needs .venv-sim (scripts/setup-sim.sh, run here when missing) and .venv-train.
#
# --tiny (or BUDGET=tiny): every stage at a tiny budget (1 task x 2 demos per collection, tiny
# model dimensions, 2 training steps per stage, 8-step DAgger rollouts, one calibration demo) into a
# scratch directory, not models/: 410 s wall for libero_object (3.9 CPU-min), 291 s for
# libero_spatial (3.3 CPU-min), on the 2-core VM shared with other jobs (load 6-9), 2026-12-24;
# scripts/test-train.sh runs the libero_spatial one (a superset: the hybrid drafter's files too).
#
# Usage: scripts/build-bundled-set.sh [--tiny] libero_object|libero_spatial|libero_goal
# Knobs (environment): WASD_WORK (data and runs; default data/bundled/<suite>, with --tiny
#   target/bundled-tiny/<suite>), WASD_MODELS (the set; default models/<suite>, with --tiny
#   WORK/models), WASD_THREADS (torch threads, default 2), WASD_SEED (default 0), WASD_SIM_VENV /
#   WASD_TRAIN_VENV (default .venv-sim / .venv-train; the DAgger stage uses .venv-sim), WASD_UNTIL
#   (stop after the stage of that name, e.g. demos: collect now, train later).
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)
TINY=0
[ "${BUDGET:-}" = tiny ] && TINY=1
if [ "${1:-}" = --tiny ]; then TINY=1; shift; fi
SUITE=${1:?usage: scripts/build-bundled-set.sh [--tiny] libero_object|libero_spatial|libero_goal}
case "$SUITE" in libero_object | libero_spatial | libero_goal) ;; *) echo "unknown suite '$SUITE' (libero_object | libero_spatial | libero_goal)" >&2; exit 2 ;; esac
THREADS=${WASD_THREADS:-2}
SEED=${WASD_SEED:-0}
if [ "$TINY" = 1 ]; then
  WORK=${WASD_WORK:-target/bundled-tiny/$SUITE}
  MODELS=${WASD_MODELS:-$WORK/models}
else
  WORK=${WASD_WORK:-data/bundled/$SUITE}
  MODELS=${WASD_MODELS:-models/$SUITE}
fi
mkdir -p "$WORK/logs" "$MODELS"
WORK=$(cd "$WORK" && pwd)
MODELS=$(cd "$MODELS" && pwd)
LOGS=$WORK/logs
SIM_VENV=${WASD_SIM_VENV:-$ROOT/.venv-sim}
TRAIN_VENV=${WASD_TRAIN_VENV:-$ROOT/.venv-train}
SIM=$SIM_VENV/bin/python
TRAIN=$TRAIN_VENV/bin/python
T0=$(date +%s)
stage() { echo "== [bundled-set $SUITE +$(( $(date +%s) - T0 ))s] $*"; }
# after the stage named in WASD_UNTIL: stop here (resumable: the next run skips what is done)
until_here() { if [ "${WASD_UNTIL:-}" = "$1" ]; then stage "stopped after $1 (WASD_UNTIL)"; exit 0; fi; }
skip() { echo "   (skipped: $1 exists)"; }

# the environments
"$SIM" -c "import wasd, wasd_eval, wasd_sim" 2>/dev/null || WASD_SIM_VENV="$SIM_VENV" ./scripts/setup-sim.sh
if [ ! -x "$TRAIN" ]; then
  python3 -m venv "$TRAIN_VENV" && "$TRAIN_VENV/bin/pip" install -q -e "python/wasd-train[test]"
fi

# budgets: the full recipe's, or the tiny one's (every stage, a few steps, tiny dimensions)
if [ "$TINY" = 1 ]; then
  COLLECT=(--episodes 2 --max-attempts 6)
  COLLECTORS=(0)
  TINY_ARGS=(--budget-minutes 1 --max-steps 2 --image 32 --hidden 32 --layers 2 --heads 4 --kv-heads 2
             --intermediate 64 --vision-width 32 --wab-width 16 --lora-r 2 --batch 4 --batch-vae 4
             --batch-drafter 4 --token-merge 2)
  DAGGER_ENV=(WASD_TASKS=0 WASD_DAGGER_INITS=0 WASD_PROCS=1 WASD_MAX_STEPS=8)
  STORE_DEMOS=1 CAL=(--first-demo 1 --per-file 1) FRAMES=1
else
  COLLECT=(--episodes 20 --max-attempts 60)
  COLLECTORS=(0-4 5-9)
  TINY_ARGS=()
  DAGGER_ENV=()
  STORE_DEMOS=5 CAL=(--first-demo 5 --per-file 3) FRAMES=3
fi
case "$SUITE" in
  libero_object) AR3_BUDGET=(--budget-minutes 60) ;;
  libero_spatial) AR3_BUDGET=(--budget-minutes 100 --max-steps 13441) ;;
  libero_goal) AR3_BUDGET=(--budget-minutes 90) ;;
esac
# the demonstration init states: the searches that made the two sets (docs/RESULTS.md: LIBERO-
# Spatial's reached into 20-23), or for a new set the protocol's 0-19 with retries
if [ "$SUITE" = libero_goal ]; then INITS=(--init-states 0-19 --retries 2); else INITS=(--init-states 0-44); fi
DEMOS=$WORK/demos/$SUITE
PRESS=$WORK/press/$SUITE
[ "$SUITE" = libero_goal ] && PRESS=$DEMOS  # no press variant: the set trains on the stage-1 demos
ROUND1=$WORK/dagger/round-1/$SUITE

# one wasd_train.pipeline run into WORK/NAME unless it finished (pipeline_summary.json)
train() {
  local name=$1; shift
  stage "$name: wasd_train.pipeline $*"
  if [ -f "$WORK/$name/pipeline_summary.json" ]; then skip "$WORK/$name/pipeline_summary.json"; return; fi
  "$TRAIN" -m wasd_train.pipeline --out "$WORK/$name" --seed "$SEED" --threads "$THREADS" "$@" "${TINY_ARGS[@]}" \
    > "$LOGS/$name.log" 2>&1 || { tail -20 "$LOGS/$name.log" >&2; exit 1; }
}

# scripted-expert demonstrations into OUT/<suite> (two collectors side by side), then done.txt
collect() {
  local out=$1 name=$2 part pids=(); shift 2
  stage "$name: wasd_sim.collect $*"
  if [ -f "$out/$SUITE/done.txt" ]; then skip "$out/$SUITE/done.txt"; return; fi
  for part in "${COLLECTORS[@]}"; do
    "$SIM" -m wasd_sim.collect --suite "$SUITE" --tasks "$part" "${COLLECT[@]}" --noise 0.2 "${INITS[@]}" \
      --seed "$SEED" "$@" --out "$out" > "$LOGS/$name-$part.log" 2>&1 &
    pids+=($!)
  done
  for p in "${pids[@]}"; do wait "$p" || { tail -20 "$LOGS/$name"-*.log >&2; exit 1; }; done
  date -u > "$out/$SUITE/done.txt"
}

# a config of this set, NAME (e.g. wa-heisd): configs/<suite>-NAME.toml, or with --tiny (or another
# WASD_MODELS) a copy in WORK pointing at MODELS. libero_goal's are made from libero_object's (the
# same model layout), without their comments, which describe libero_object's runs.
heisd_config() {
  local src=configs/${SUITE//_/-}-$1.toml
  if [ "$SUITE" = libero_goal ]; then
    src=configs/libero-goal-$1.toml
    local made="# made by scripts/build-bundled-set.sh libero_goal from configs/libero-object-$1.toml"
    { echo "$made"; grep -v '^#' "configs/libero-object-$1.toml" | sed 's/libero_object/libero_goal/g; s/LIBERO-Object/LIBERO-Goal/g'; } > "$WORK/$1.toml"
    if [ "$TINY" = 0 ] && [ "$MODELS" = "$ROOT/models/$SUITE" ]; then
      if [ -f "$src" ] && ! head -1 "$src" | grep -qF "$made"; then cp "$src" "$WORK/$1.toml"; fi  # edited by hand: kept
      mv "$WORK/$1.toml" "$src"
    else
      src=$WORK/$1.toml
    fi
  fi
  if [ "$TINY" = 0 ] && [ "$MODELS" = "$ROOT/models/$SUITE" ]; then echo "$src"; return; fi
  mkdir -p "$WORK/configs"
  sed "s|\.\./models/$SUITE/|$MODELS/|g" "$src" > "$WORK/configs/$1.toml"
  echo "$WORK/configs/$1.toml"
}
GOAL_CONFIGS=(ar specvla-rho10-chain2 exact-chain3 wa-ar wa-novideo-ar wa-specdec-rho10-chain2 wa-exact-tree wa-kerv wa-heisd)

# a config's verify-skip threshold (threshold) or hybrid boundary lines (metric) set from a JSON file
set_lines() {
  "$SIM" - "$@" <<'PY'
import json, re, sys
kind, path, src = sys.argv[1:]
text, st = open(path).read(), json.load(open(src))
if kind == "threshold":
    new = re.sub(r"(\[verifier\.heisd\.skip\]\nthreshold = )\S+", lambda m: m.group(1) + repr(st["threshold"]), text)
else:
    assert re.search(rf"\nwindow = {st['window']}\nalpha = {st['alpha']}\n", text), "window/alpha differ"
    new = text
    for k in ("radius", "path"):
        new = re.sub(rf"\n{k} = \{{[^}}\n]*\}}", f"\n{k} = {{ min = {st[k]['min']!r}, p95 = {st[k]['p95']!r} }}", new)
assert new.count("\n") == text.count("\n")
open(path, "w").write(new)
PY
}

# 1. demos
collect "$WORK/demos" demos
until_here demos

if [ "$SUITE" = libero_goal ]; then
  # 2., 5. ar1 from scratch with the gripper state, ar3 its warm start (ar3 stands for ar4 below)
  train ar1 --demos "$DEMOS" --ar-only --proprio gripper --budget-minutes 150
  until_here ar1
  train ar3 --demos "$DEMOS" --ar-only --init-from "$WORK/ar1/ar_target" --lr 1e-3 --ema 0.999 --proprio gripper \
    "${AR3_BUDGET[@]}"
  until_here ar3
  mkdir -p "$WORK/ar4" && ln -sfn "$WORK/ar3/ar_target" "$WORK/ar4/ar_target"
else
# 2. ar1: from scratch
train ar1 --demos "$DEMOS" --ar-only --budget-minutes 100
until_here ar1

# 3. dagger1: ar1 drives, the expert labels (rollouts only; ar2 trains on them)
stage "dagger1: scripts/dagger-libero.sh $SUITE ar1 1 (rollouts only)"
if [ -f "$WORK/dagger/round-1/done.txt" ]; then skip "$WORK/dagger/round-1/done.txt"; else
  cat > "$WORK/ar1/policy.toml" <<EOF
# ar1's AR target (scripts/build-bundled-set.sh stage 2): the policy that drives DAgger round 1
name = "$SUITE AR ar1"
[target]
dir = "ar_target"
unnorm_key = "$SUITE"
[world_bias]
kind = "none"
EOF
  env "${DAGGER_ENV[@]}" WASD_DAGGER="$WORK/dagger" WASD_SEED="$SEED" WASD_ROLLOUTS_ONLY=1 \
    scripts/dagger-libero.sh "$SUITE" "$WORK/ar1/policy.toml" 1 > "$LOGS/dagger1.log" 2>&1 \
    || { tail -20 "$LOGS/dagger1.log" >&2; exit 1; }
  date -u > "$WORK/dagger/round-1/done.txt"
fi

# 4.-5. ar2, ar3: warm starts on the demos and round 1
train ar2 --demos "$DEMOS" "$ROUND1" --ar-only --init-from "$WORK/ar1/ar_target" --lr 1e-3 --budget-minutes 90
train ar3 --demos "$DEMOS" "$ROUND1" --ar-only --init-from "$WORK/ar2/ar_target" --lr 1e-3 --ema 0.999 "${AR3_BUDGET[@]}"

# 6.-7. the press expert's demos; ar4 = ar3 on them with the gripper state
collect "$WORK/press" press --expert-variant press
train ar4 --demos "$PRESS" --ar-only --init-from "$WORK/ar3/ar_target" --lr 1e-3 --ema 0.999 \
  --budget-minutes 300 --max-steps 4860 --proprio gripper
fi
until_here ar4

# 8.-9. the set on ar4's AR target, then the prompt-window drafters on its targets
train set --demos "$PRESS" --ar-target-from "$WORK/ar4/ar_target" --proprio gripper --budget-minutes 60
train set-w8 --demos "$PRESS" --targets-from "$WORK/set" --proprio gripper --drafter-prompt-window 8 --budget-minutes 10

# 9b. the exporter's run-time shape arithmetic made constant where that is bit-exact (the decoders
#     and drafters: half their nodes, the same outputs; scripts/optimize-graphs.py --tol 0 keeps a
#     rewritten graph only when every output is identical, else the original)
optimize() {  # SRC_SET DST_SET MODEL...
  local src=$1 dst=$2; shift 2
  for m in "$@"; do
    if [ -f "$dst/$m/manifest.json" ]; then skip "$dst/$m"; continue; fi
    rm -rf "$dst/$m.partial"
    "$TRAIN" scripts/optimize-graphs.py --tol 0 "$src/$m" "$dst/$m.partial" >> "$LOGS/optimize.log" 2>&1 \
      || { tail -20 "$LOGS/optimize.log" >&2; exit 1; }
    mv "$dst/$m.partial" "$dst/$m"
  done
}
stage "optimize: scripts/optimize-graphs.py --tol 0 (decoders, drafters)"
mkdir -p "$WORK/set-opt" "$WORK/set-w8-opt"
optimize "$WORK/set" "$WORK/set-opt" ar_target wa_target wa_novideo_target drafter_ar drafter_wa
optimize "$WORK/set-w8" "$WORK/set-w8-opt" drafter_ar drafter_wa

# 10. installed
stage "install: $WORK/set-opt + set-w8-opt -> $MODELS"
if cmp -s "$WORK/set-opt/wa_target/decoder_model_merged.onnx" "$MODELS/wa_target/decoder_model_merged.onnx" \
   && cmp -s "$WORK/set-w8-opt/drafter_wa/drafter.onnx" "$MODELS/drafter_wa_w8/drafter.onnx"; then
  skip "the set in $MODELS"
else
  for m in ar_target wa_target wa_novideo_target drafter_ar drafter_wa; do
    rm -rf "${MODELS:?}/$m" && cp -r "$WORK/set-opt/$m" "$MODELS/$m"
  done
  for m in drafter_ar drafter_wa; do
    rm -rf "${MODELS:?}/${m}_w8" && cp -r "$WORK/set-w8-opt/$m" "$MODELS/${m}_w8"
  done
  cp "$WORK/set/pipeline.log" "$WORK/set/pipeline_summary.json" "$WORK/set/vae_training_log.json" "$MODELS/"
  cp "$WORK/set-w8/pipeline.log" "$MODELS/pipeline-w8.log"
  cp "$WORK/set-w8/pipeline_summary.json" "$MODELS/pipeline_summary-w8.json"
  # the earlier set's HeiSD files describe its store: made again below
  rm -f "$MODELS/retrieval_wa.wret" "$MODELS"/heisd_*skip_calibration.json "$MODELS/hybrid_metric_stats.json"
  "$SIM" -m wasd_sim.collect --suite "$SUITE" --out "$(dirname "$PRESS")" --summary-only --summary "$MODELS/demos.json" > /dev/null
  if [ "$SUITE" = libero_goal ]; then for c in "${GOAL_CONFIGS[@]}"; do heisd_config "$c" > /dev/null; done; fi
fi

# 11. the HeiSD store
stage "store: wasd_train.retrieval_store (first $STORE_DEMOS demos of every task)"
if [ -s "$MODELS/retrieval_wa.wret" ]; then skip "$MODELS/retrieval_wa.wret"; else
  "$TRAIN" -m wasd_train.retrieval_store --model "$MODELS/wa_target" --world-bias --demos "$PRESS"/*.hdf5 \
    --demos-per-file "$STORE_DEMOS" --out "$MODELS/retrieval_wa.wret" > "$MODELS/retrieval_wa.json"
fi

# 12. HeiSD's calibration (and, for libero_spatial, the hybrid drafter's boundary first)
stage "heisd: wasd_eval.calibrate_skip ${CAL[*]}"
[ -s "$MODELS/heisd_skip_calibration.json" ] && skip "$MODELS/heisd_skip_calibration.json"
CFG=$(heisd_config wa-heisd)
if [ "$SUITE" = libero_spatial ]; then
  HYB=$(heisd_config wa-heisd-hybrid)
  [ -s "$MODELS/hybrid_metric_stats.json" ] || \
    "$SIM" -m wasd_eval.hybrid_stats --demos "$PRESS" --out "$MODELS/hybrid_metric_stats.json" > "$LOGS/hybrid-stats.log" 2>&1
  set_lines metric "$HYB" "$MODELS/hybrid_metric_stats.json"
  [ -s "$MODELS/heisd_hybrid_skip_calibration.json" ] || \
    "$SIM" -m wasd_eval.calibrate_skip --config "$HYB" --demos "$PRESS" "${CAL[@]}" \
      --out "$MODELS/heisd_hybrid_skip_calibration.json" > "$LOGS/hybrid-held-out.log" 2>&1
  set_lines threshold "$HYB" "$MODELS/heisd_hybrid_skip_calibration.json"
fi
[ -s "$MODELS/heisd_skip_calibration.json" ] || \
  "$SIM" -m wasd_eval.calibrate_skip --config "$CFG" --demos "$PRESS" "${CAL[@]}" \
    --out "$MODELS/heisd_skip_calibration.json" > "$LOGS/held-out.log" 2>&1
set_lines threshold "$CFG" "$MODELS/heisd_skip_calibration.json"

# 13. the bench's recorded frames (with the gripper state)
if [ "$TINY" = 1 ]; then OBS=$WORK/observations; else OBS=fixtures/observations/$SUITE; fi
stage "frames: scripts/record_libero_observations.py -> $OBS"
if [ -s "$OBS/observations.json" ] && [ "$OBS/observations.json" -nt "$MODELS/demos.json" ]; then skip "$OBS/observations.json"; else
  rm -f "$OBS"/*.png
  "$SIM" scripts/record_libero_observations.py --demos "$PRESS" --out "$OBS" --frames "$FRAMES" > "$LOGS/frames.log" 2>&1
fi

stage "done: $MODELS ($(( $(date +%s) - T0 )) s)"
