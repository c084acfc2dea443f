#!/usr/bin/env bash
# Episodes per hour of the closed-loop evaluator on this machine, up to five ways, same records:
# two `--shard` processes, `--ray` with 2 workers, `--ray --ray-policy-service` (2 simulator
# workers sharing one policy actor), and two `--shard` processes sharing `wasd serve` instances
# (`--policy-server`, one server per config, one worker each), and `--ray auto` against a Ray
# cluster started once before the timed runs (`ray start --head`, as docs/SCALING.md has users
# do; mode `cluster`: what a run costs when it does not start and stop Ray itself; the cluster's
# start-up is timed and printed apart); mode `rayquiet`: `--ray` with Ray's background reporting
# off (metrics, task events, event stats, usage stats, worker prestart: the RAY_* variables
# below, which the processes of the instance inherit), to see what that reporting costs. Runs the modes in the order A B C ... C B A (ROUNDS=2)
# so a load drift on a shared machine hits every mode alike, records the load average beside
# every run, and checks that every run wrote the first run's success and action hashes.
# MODES="shard ray service server cluster" (the default; rayquiet on request) picks modes.
# Needs the closed-loop environment (./scripts/setup-sim.sh). About 10-15 minutes on 2 quiet cores.
#   OUT=dir (default runs/eval-throughput), ROUNDS=2, EPISODES=25-28 (validation init states)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${WASD_SIM_VENV:-.venv-sim}/bin/python
OUT=${OUT:-runs/eval-throughput}
ROUNDS=${ROUNDS:-2}
EPISODES=${EPISODES:-25-28}
MODES=(${MODES:-shard ray service server cluster})
export OMP_NUM_THREADS=1 MUJOCO_GL=${MUJOCO_GL:-egl}
mkdir -p "$OUT"
rm -f "$OUT"/*.jsonl "$OUT/runs.tsv"
G=(--suites libero_spatial --tasks 0 --episodes "$EPISODES" --max-steps 50
   --configs configs/tiny-ar.toml configs/tiny-exact-tree.toml --no-progress)

run_mode() { # mode tag
  local mode=$1 tag=$2 start end load
  load=$(cut -d' ' -f1 /proc/loadavg)
  start=$(date +%s.%N)
  case $mode in
    shard)
      "$PY" -m wasd_eval.run "${G[@]}" --out "$OUT/$tag.s0.jsonl" --shard 0/2 > "$OUT/$tag.s0.log" 2>&1 &
      local p0=$!
      "$PY" -m wasd_eval.run "${G[@]}" --out "$OUT/$tag.s1.jsonl" --shard 1/2 > "$OUT/$tag.s1.log" 2>&1 &
      local p1=$!
      wait "$p0"; wait "$p1" ;;
    ray)
      "$PY" -m wasd_eval.run "${G[@]}" --out "$OUT/$tag.jsonl" --ray --ray-num-cpus 2 > "$OUT/$tag.log" 2>&1 ;;
    rayquiet)
      RAY_enable_metrics_collection=0 RAY_task_events_report_interval_ms=0 RAY_event_stats=0 \
        RAY_USAGE_STATS_ENABLED=0 RAY_enable_worker_prestart=0 \
        "$PY" -m wasd_eval.run "${G[@]}" --out "$OUT/$tag.jsonl" --ray --ray-num-cpus 2 > "$OUT/$tag.log" 2>&1 ;;
    cluster)
      "$PY" -m wasd_eval.run "${G[@]}" --out "$OUT/$tag.jsonl" --ray "$RAY_ADDRESS_STARTED" > "$OUT/$tag.log" 2>&1 ;;
    service)
      "$PY" -m wasd_eval.run "${G[@]}" --out "$OUT/$tag.jsonl" --ray --ray-num-cpus 2 \
        --ray-policy-service --ray-service-cpus 0 > "$OUT/$tag.log" 2>&1 ;;
    server)
      "$PY" -m wasd_eval.run "${G[@]}" --out "$OUT/$tag.s0.jsonl" --shard 0/2 \
        --policy-server "${SERVERS[@]}" > "$OUT/$tag.s0.log" 2>&1 &
      local q0=$!
      "$PY" -m wasd_eval.run "${G[@]}" --out "$OUT/$tag.s1.jsonl" --shard 1/2 \
        --policy-server "${SERVERS[@]}" > "$OUT/$tag.s1.log" 2>&1 &
      local q1=$!
      wait "$q0"; wait "$q1" ;;
  esac
  end=$(date +%s.%N)
  printf '%s\t%s\t%s\t%s\t%s\n' "$mode" "$tag" "$start" "$end" "$load" >> "$OUT/runs.tsv"
  echo "$tag: $(echo "$end - $start" | bc) s (load at start $load)"
}

# server mode: one `wasd serve` per config (1 worker each: the two decode threads of the others)
SERVERS=() SERVER_PIDS=()
RAY_ADDRESS_STARTED=""
stop_servers() {
  for p in "${SERVER_PIDS[@]}"; do kill "$p" 2> /dev/null || true; done
  # `ray stop` ends the processes of the cluster this script started (its only one on this machine)
  [ -z "$RAY_ADDRESS_STARTED" ] || "$(dirname "$PY")/ray" stop > /dev/null 2>&1 || true
}
trap stop_servers EXIT
if [[ " ${MODES[*]} " == *" server "* ]]; then
  BIN=${WASD_BIN:-target/release/wasd}
  [ -n "${WASD_BIN:-}" ] || cargo build --release -q -p wasd
  for c in configs/tiny-ar.toml configs/tiny-exact-tree.toml; do
    log="$OUT/server-$(basename "$c" .toml).log"
    "$BIN" serve --config "$c" --host 127.0.0.1 --port 0 --workers 1 > "$log" 2>&1 &
    SERVER_PIDS+=($!)
    for _ in $(seq 100); do grep -q "http://" "$log" && break; sleep 0.2; done
    url=$(grep -o "http://[0-9.:]*" "$log" | head -1)
    [ -n "$url" ] || { echo "wasd serve did not start: $log"; exit 1; }
    SERVERS+=("$url")
  done
  echo "servers: ${SERVERS[*]}"
fi

# cluster mode: one local Ray cluster for all its runs, workers at the shell's niceness like
# `--ray` without an address; the workers inherit this shell's OMP_NUM_THREADS and MUJOCO_GL
if [[ " ${MODES[*]} " == *" cluster "* ]]; then
  if RAY_AUTH_MODE=token "$(dirname "$PY")/ray" status > /dev/null 2>&1; then
    echo "a Ray cluster is already running on this machine: stop it or leave out mode cluster"; exit 1
  fi
  t0=$(date +%s.%N)
  RAY_worker_niceness=0 "$(dirname "$PY")/ray" start --head --port=0 --num-cpus=2 --include-dashboard=false \
    --object-store-memory=$((128 * 1024 * 1024)) --disable-usage-stats > "$OUT/ray-start.log" 2>&1
  grep -q "Ray runtime started" "$OUT/ray-start.log" || { echo "ray start failed: $OUT/ray-start.log"; exit 1; }
  # `auto`: the cluster this machine runs (the one just started); it also finds the cluster's
  # auth token, which Ray 2.60 needs and an explicit address does not look up without RAY_AUTH_MODE=token
  RAY_ADDRESS_STARTED=auto
  echo "ray cluster at $RAY_ADDRESS_STARTED, started in $(echo "$(date +%s.%N) - $t0" | bc) s (not in the runs)"
fi

reversed=()
for ((i = ${#MODES[@]} - 1; i >= 0; i--)); do reversed+=("${MODES[i]}"); done
for ((r = 1; r <= ROUNDS; r++)); do
  if ((r % 2 == 0)); then modes=("${reversed[@]}"); else modes=("${MODES[@]}"); fi
  for m in "${modes[@]}"; do run_mode "$m" "r$r-$m"; done
done
"$PY" - "$OUT" <<'EOF'
import json, pathlib, statistics, sys
out = pathlib.Path(sys.argv[1])
def lines(tag):  # the run's records: TAG.jsonl, or TAG.s0.jsonl ... (never another mode's TAGx)
    for f in sorted([*out.glob(f"{tag}.jsonl"), *out.glob(f"{tag}.s*.jsonl")]):
        yield from (json.loads(line) for line in f.read_text().splitlines())
def records(tag):
    return {(r["config"], r["task"], r["episode"]): (r["success"], r["actions_sha256"]) for r in lines(tag)}
def episode_walls(tag):  # seconds inside episodes, summed over the run's records
    return sum(r.get("episode_wall_s", 0.0) for r in lines(tag))
runs = [l.split("\t") for l in (out / "runs.tsv").read_text().splitlines()]
reference = records(runs[0][1])
by_mode = {}
print("| run | wall s | episodes/h | sum of episode walls s | load at start | records equal to the first run |")
print("| --- | --- | --- | --- | --- | --- |")
for mode, tag, start, end, load in runs:
    rec = records(tag)
    wall = float(end) - float(start)
    eph = len(rec) / wall * 3600
    by_mode.setdefault(mode, []).append(eph)
    print(f"| {tag} | {wall:.0f} | {eph:.0f} | {episode_walls(tag):.0f} | {float(load):.2f} | "
          f"{rec == reference} ({len(rec)}) |")
best = {m: max(v) for m, v in by_mode.items()}
ref = runs[0][0]
print()
for m, v in by_mode.items():
    print(f"{m}: median {statistics.median(v):.0f} ep/h, best {best[m]:.0f}; median / median {ref} = "
          f"{statistics.median(v) / statistics.median(by_mode[ref]):.2f}, best / best {ref} = {best[m] / best[ref]:.2f}")
EOF
