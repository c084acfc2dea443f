#!/usr/bin/env bash
# One DAgger round for a LIBERO suite: the policy of CONFIG drives every task of the suite from a
# range of init states, the scripted expert in labeler mode labels every state it visits
# (wasd_eval.dagger, --beta 0: only the policy's actions are executed), then the AR target is
# retrained on the demonstrations plus every DAgger round so far.
# On one LIBERO-Spatial task one round took closed-loop success from 40 % to 57 % at the same
# compute (`fitting-single-task` in docs/RESULTS.md, runs K and N).
# Usage: scripts/dagger-libero.sh SUITE CONFIG ROUND
#   SUITE  libero_object | libero_spatial
#   CONFIG the wasd policy TOML of the model that drives (e.g. the previous round's policy.toml)
#   ROUND  1, 2, ...: rollouts go to $WASD_DAGGER/round-ROUND, the retrained model to
#          $WASD_DAGGER/round-ROUND/model (with a policy.toml beside it)
# Knobs (environment): WASD_DAGGER (default data/dagger/<suite>), WASD_TASKS (default 0-9),
#   WASD_DAGGER_INITS (init states per task, default: 10 per round, 0-9 for round 1, 10-19 for
#   round 2, ...; keep them below 45: 45-49 are the closed-loop evaluation's),
#   WASD_PROCS (rollout processes side by side, default 2), WASD_DATA (default data/libero),
#   WASD_BUDGET_MIN (retraining budget, default 180), WASD_THREADS (default 2), WASD_SEED (default 0),
#   WASD_MAX_STEPS (cap env steps per rollout; smoke tests), WASD_TRAIN_ARGS (extra
#   wasd_train.pipeline arguments; the default trains the AR target only: --ar-only; add
#   --init-from <the driving model's ar_target> to continue from it instead of from scratch),
#   WASD_ROLLOUTS_ONLY=1 (stop after the rollouts; the same command without it later trains).
# Resumable: wasd_eval.dagger skips init states already in its file.
set -euo pipefail
cd "$(dirname "$0")/.."
SUITE=${1:?usage: scripts/dagger-libero.sh SUITE CONFIG ROUND}
CONFIG=${2:?usage: scripts/dagger-libero.sh SUITE CONFIG ROUND}
ROUND=${3:?usage: scripts/dagger-libero.sh SUITE CONFIG ROUND}
case "$ROUND" in '' | *[!0-9]* | 0) echo "ROUND must be a positive integer, got '$ROUND'" >&2; exit 2 ;; esac
[ -f "$CONFIG" ] || { echo "no policy config at $CONFIG" >&2; exit 2; }
DAGGER=${WASD_DAGGER:-data/dagger/$SUITE}
TASKS=${WASD_TASKS:-0-9}
INITS=${WASD_DAGGER_INITS:-$(((ROUND - 1) * 10))-$((ROUND * 10 - 1))}
PROCS=${WASD_PROCS:-2}
DATA=${WASD_DATA:-data/libero}
BUDGET=${WASD_BUDGET_MIN:-180}
THREADS=${WASD_THREADS:-2}
SEED=${WASD_SEED:-0}
TRAIN_ARGS=${WASD_TRAIN_ARGS:---ar-only}
OUT=$DAGGER/round-$ROUND
mkdir -p "$OUT"

# 1. rollouts: one process per task (MuJoCo + the Rust policy: one core each), PROCS side by side,
#    the next task starting as soon as any ends; per-task logs in $OUT/task<t>.log and one summary
#    line per call in $OUT/rollouts.jsonl (both appended: a resumed round keeps the first run's)
steps=()
[ -n "${WASD_MAX_STEPS:-}" ] && steps=(--max-steps "$WASD_MAX_STEPS")
.venv-sim/bin/python -m wasd_eval.dagger --config "$CONFIG" --suite "$SUITE" --tasks "$TASKS" --procs "$PROCS" \
  --init-states "$INITS" --out "$OUT" --seed "$SEED" "${steps[@]}" >> "$OUT/rollouts.jsonl"
if [ "${WASD_ROLLOUTS_ONLY:-0}" = 1 ]; then echo "round $ROUND: rollouts in $OUT/$SUITE (not retrained)"; exit 0; fi

# 2. retrain on the demonstrations and every round so far
rounds=()
for r in $(seq 1 "$ROUND"); do [ -d "$DAGGER/round-$r/$SUITE" ] && rounds+=("$DAGGER/round-$r/$SUITE"); done
# shellcheck disable=SC2086
.venv-train/bin/python -m wasd_train.pipeline --demos "$DATA/$SUITE" "${rounds[@]}" --out "$OUT/model" \
  --budget-minutes "$BUDGET" --seed "$SEED" --threads "$THREADS" $TRAIN_ARGS

# 3. a policy config for the retrained AR target (paths relative to the config's directory)
cat > "$OUT/policy.toml" <<EOF
# AR target after DAgger round $ROUND on $SUITE (scripts/dagger-libero.sh; rollouts driven by $CONFIG)
name = "$SUITE AR, DAgger round $ROUND"
[target]
dir = "model/ar_target"
unnorm_key = "$SUITE"
[world_bias]
kind = "none"
EOF
echo "round $ROUND: rollouts in $OUT/$SUITE, model in $OUT/model, config $OUT/policy.toml"
