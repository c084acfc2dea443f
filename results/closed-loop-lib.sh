# Shared by results/suite-ar-*/run.sh (source it after setting SUITE, DEMOS and D): the closed loop
# of a committed model directory and the summaries written beside it. Needs .venv-sim (wasd_eval,
# the wasd wheel) and .venv-train (the metrics diagnostic). Run from the repository root.
# shellcheck shell=bash

# A closed loop of the policy config files CONFIG... on SUITE's 10 tasks x init states EPISODES
# (e.g. 45-49, the ones no demo used) in two shards side by side, every config on the same
# episodes: the parts in WORK/closed-loop-{0,1}.jsonl (resumable: finished episodes are skipped),
# joined into OUT_JSONL. CLOSED_LOOP_ARGS (optional) adds wasd_eval.run options, e.g.
# --diagnostic-hold-tilt.
closed_loop_configs() {
  local work=$1 out=$2 episodes=$3; shift 3
  mkdir -p $work
  for i in 0 1; do
    # shellcheck disable=SC2086  # CLOSED_LOOP_ARGS is a list of options
    .venv-sim/bin/python -m wasd_eval.run --suites $SUITE --tasks 0-9 --episodes $episodes --shard $i/2 \
      --configs "$@" --out $work/closed-loop-$i.jsonl --no-progress ${CLOSED_LOOP_ARGS:-} &
  done; wait
  cat $work/closed-loop-0.jsonl $work/closed-loop-1.jsonl > $out
}
# The closed loop of a model directory MODEL (its policy.toml), init states EPISODES (default
# 45-49): closed_loop_configs on that one config.
closed_loop() {
  local model=$1 work=$2 out=$3 episodes=${4:-45-49}
  closed_loop_configs $work $out $episodes $model/policy.toml
}
# A committed model directory MODEL (policy.toml + ar_target): closed loop on init states EPISODES
# (default 45-49; parts in WORK), then report.md, per-task.txt, metrics.txt beside it.
closed_loop_and_summaries() {
  local model=$1 work=$2 episodes=${3:-45-49}
  closed_loop $model $work $model/closed-loop.jsonl $episodes
  model_summaries $model
}
# report.md, per-task.txt (of MODEL/closed-loop.jsonl) and metrics.txt (of MODEL/ar_target)
# beside a model directory MODEL.
model_summaries() {
  local model=$1
  .venv-sim/bin/python -m wasd_eval.report $model/closed-loop.jsonl --out $model/report.md
  .venv-sim/bin/python $D per-task $model/closed-loop.jsonl > $model/per-task.txt
  .venv-train/bin/python $D metrics $model/ar_target > $model/metrics.txt
}
# The closed loop of a model directory MODEL on each group of init states in GROUPS (e.g.
# "45-49 25-29"), group G into MODEL/closed-loop-G.jsonl (parts in WORK-G; a group already there is
# kept), then every MODEL/closed-loop-*.jsonl joined into MODEL/closed-loop.jsonl and the summaries.
closed_loop_groups_and_summaries() {
  local model=$1 work=$2 groups=$3 g
  for g in $groups; do
    [ -s $model/closed-loop-$g.jsonl ] || closed_loop $model $work-$g $model/closed-loop-$g.jsonl $g
  done
  cat $model/closed-loop-*.jsonl > $model/closed-loop.jsonl
  model_summaries $model
}
# The demos of a demo-side run (results/seed-spread step 1's collection): 20 per task of SUITE from
# init states 0-44, seed 0, two collectors (tasks 0-4 and 5-9, logs in LOGS/collect-*.log;
# resumable), ARGS after --max-attempts 60 (the noise, the expert variant), into OUT; then their
# summary (expert success per task) in SUMMARY.
collect_demos() {
  local out=$1 logs=$2 summary=$3 part; shift 3
  for part in 0-4 5-9; do
    .venv-sim/bin/python -m wasd_sim.collect --suite $SUITE --tasks $part --episodes 20 --max-attempts 60 \
      "$@" --init-states 0-44 --seed 0 --out $out > $logs/collect-$part.log 2>&1 &
  done; wait
  .venv-sim/bin/python -m wasd_sim.collect --suite $SUITE --out $out --summary-only --summary $summary
}
# AR-only training continued from the AR target INIT (an ar_target directory, weights read from its
# ONNX files) on the demos DEMOS into RUN, LR 1e-3, --ema 0.999, 2 threads, then ARGS (the step
# count, budget, seed, ...), the log in LOG; skipped where RUN has finished (its
# pipeline_summary.json).
train_from() {
  local init=$1 demos=$2 run=$3 log=$4; shift 4
  [ -f $run/pipeline_summary.json ] || \
    .venv-train/bin/python -m wasd_train.pipeline --demos $demos --out $run --ar-only \
      --init-from $init --lr 1e-3 --ema 0.999 --threads 2 "$@" > $log 2>&1
}
# train_from E2 (results/ema/E2-spatial-dagger1-warm-ema-ema: the start of F1's recipe,
# results/round1-ablation): DEMOS RUN LOG ARGS...
train_from_e2() {
  train_from results/ema/E2-spatial-dagger1-warm-ema-ema/ar_target "$@"
}
# Open-loop replay of the same 20 demos (first and last of each task file in DEMOS) through MODEL's
# policy: prints only "MODEL steps xyz_mean_abs_err gripper_agreement" (the full JSON in
# WORK/replay-MODEL.json, the replay's per-demo lines in WORK/replay-MODEL.log). A replay already
# in WORK is reused, as the run scripts reuse finished closed loops.
replay_line() {
  local model=$1 work=$2 m; m=$(basename $1)
  [ -s $work/replay-$m.json ] || .venv-sim/bin/python -m wasd_eval.replay --config $model/policy.toml --demos $DEMOS --per-file 2 \
    --out $work/replay-$m.json > $work/replay-$m.log
  .venv-sim/bin/python -c "import json, sys; d = json.load(open(sys.argv[1]))['overall']; \
print(sys.argv[2], d['steps'], round(d['xyz_mean_abs_err'], 4), round(d['gripper_agreement'], 4))" \
    $work/replay-$m.json $m
}
# The replay table of MODEL... (replay_line each, WORK as there) on stdout, under a header naming
# the replay command: the replay-open-loop.txt of the run scripts.
replay_table() {
  local work=$1 m; shift
  echo "# .venv-sim/bin/python -m wasd_eval.replay --config <model>/policy.toml --demos $DEMOS --per-file 2 --out $work/replay-<model>.json"
  echo "# model  steps  xyz_mean_abs_err (normalized action units)  gripper_agreement"
  for m in "$@"; do replay_line $m $work; done
}
# The policy config of an AR-target-only model directory (ar_target beside it) on stdout:
# each COMMENT argument as a "# " line, then NAME and SUITE's unnorm key.
ar_policy_toml() {
  local name=$1 line; shift
  for line in "$@"; do echo "# $line"; done
  cat <<TOML
name = "$name"
[target]
dir = "ar_target"
unnorm_key = "$SUITE"
[world_bias]
kind = "none"
TOML
}
# A training run's exported AR target and its log (RUN/ar_target, RUN/pipeline.log) into the
# committed model directory MODEL (ar_target replaced whole).
install_ar_model() {
  local run=$1 model=$2
  mkdir -p $model
  rm -rf $model/ar_target && cp -r $run/ar_target $model/ar_target
  cp $run/pipeline.log $model/
}
# A finished AR-only training run RUN as the model directory MODEL (install_ar_model), its
# policy.toml (ar_policy_toml TITLE LINE...), its closed loop on each group of EPISODE_GROUPS
# (default "45-49 25-29"; parts in WORK-G) and the summaries (closed_loop_groups_and_summaries).
ar_model_closed_loop() {
  local run=$1 model=$2 work=$3 title=$4; shift 4
  install_ar_model $run $model
  ar_policy_toml "$title" "$@" > $model/policy.toml
  closed_loop_groups_and_summaries $model $work "${EPISODE_GROUPS:-45-49 25-29}"
}
# results/grasp-failures/trace_grasps.py over the episodes of the closed-loop file RUN_JSONL with
# the policy config POLICY (the run's own), two shards (parts in WORK), joined into OUT (one JSON
# line per episode); kept where OUT exists.
grasp_traces() {
  local policy=$1 run_jsonl=$2 out=$3 work=$4 i part
  [ -s $out ] && return 0
  mkdir -p $work
  part=$work/$(basename $out .jsonl)
  for i in 0 1; do
    MUJOCO_GL=egl .venv-sim/bin/python results/grasp-failures/trace_grasps.py $policy $run_jsonl $i/2 \
      > $part.$i 2> $part.$i.err &
  done; wait
  cat $part.0 $part.1 | grep '^{' > $out
}
# The press recipe's seeds (results/press-demos, results/object-press-demos): for each seed in SEEDS
# (default "0"), the AR target INIT continued on the press demos DEMOS alone (train_from, 4860
# steps, --budget-minutes 300 so that the step count ends the run) into WORK, then
# ar_model_closed_loop into HERE. Seed 0 is NAME (run WORK/NAME-STEM, model HERE/NAME-STEM-ema,
# titled "TITLE0"); seed N is NAMEsN (WORK/NAMEsN-STEM-seedN, HERE/NAMEsN-STEM-seedN-ema). WHO
# names INIT in the policy.toml's comment, DEMOS_TXT (default "200 demos of the press expert") the
# demos; TRAIN_EXTRA (default none) adds pipeline options (e.g. --proprio gripper).
press_recipe_seeds() {
  local name0=$1 stem=$2 init=$3 who=$4 title0=$5 seed name run model title seed_txt
  for seed in ${SEEDS:-0}; do
    if [ "$seed" = 0 ]; then
      name=$name0 run=$WORK/$name0-$stem model=$HERE/$name0-$stem-ema seed_txt="seed 0"
      title="$SUITE AR $name0-ema ($title0: ema weights)"
    else
      name=${name0}s$seed run=$WORK/${name0}s$seed-$stem-seed$seed model=$HERE/${name0}s$seed-$stem-seed$seed-ema
      seed_txt="--seed $seed" title="$SUITE AR $name-ema ($name0's recipe, --seed $seed: ema weights)"
    fi
    train_from $init $DEMOS $run $WORK/$name-train.log --budget-minutes 300 --max-steps 4860 --seed $seed ${TRAIN_EXTRA:-}
    ar_model_closed_loop $run $model $WORK/closed-loop-$name "$title" \
      "$name-ema: $who warm-started on ${DEMOS_TXT:-200 demos of the press expert} alone, LR 1e-3, --ema 0.999," \
      "4860 steps, $seed_txt ($HERE/run.sh); the moving average of the weights"
  done
}
# One line per training run directory RUN... (its pipeline.log): the data sha256 (and the content
# sha256 where the log has one: since session 18) and the train / held-out split.
data_lines() {
  local m
  for m in "$@"; do
    echo "$(basename $m): $(grep -o 'data sha256 [0-9a-f]*\(, content sha256 [0-9a-f]*\)\?' $m/pipeline.log); $(grep -o '[0-9]* demos -> train [0-9]* ([0-9]* frames), held-out [0-9]* ([0-9]* frames)' $m/pipeline.log)"
  done
}
# `wasd bench` over the recorded frames OBS (a fixtures/observations/* dir), REPEAT passes, every
# CONFIG in one process, ROUNDS times (default 3; each round a fresh process, so the spread between
# rounds is the machine's noise): OUT-$r.txt and OUT-$r.json per round, then OUT-summary.md
# (results/verify-shape/summary.py: every round's median and speedup side by side). Needs the
# release binary (./scripts/main-job.sh builds it).
bench_rounds() {
  local out=$1 obs=$2 repeat=$3 r; shift 3
  for r in $(seq 1 "${ROUNDS:-3}"); do
    ./target/release/wasd bench --observations "$obs" --repeat "$repeat" --config "$@" \
      --json "$out-$r.json" > "$out-$r.txt"
  done
  python3 results/verify-shape/summary.py $(seq -f "$out-%g.json" 1 "${ROUNDS:-3}") > "$out-summary.md"
}
