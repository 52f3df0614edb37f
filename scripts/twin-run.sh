#!/usr/bin/env bash
# Runs a policy zero-shot on the MuJoCo twin of the rig (twin/): starts the twin (FCI arm,
# Robotiq Modbus responder, HTTP cameras, judge), runs `sim_to_real --robot twin` against it
# unattended through the real drivers, stops the twin, and prints sim_to_real's JSON summary
# as the last line ("robot": "twin").
#
#   bash scripts/twin-run.sh [--episodes N] [--config TOML] [--policy DIR] [--segmenter DIR]
#                            [--true-masks] [--task pick] [--seed S] [--out DIR]
#                            [--period-ms MS] [--scene TOML]
#
# Everything else sim_to_real takes can follow `--`. The twin needs real time: run it on an
# otherwise idle machine (a running grid is paused for it).
set -euo pipefail
cd "$(dirname "$0")/.."

EPISODES=10
CONFIG=twin/lab.toml
POLICY=checkpoints/docir-pick-varying-3c2p
SEGMENTER=checkpoints/segmenter-sim
SCENE=
TRUE_MASKS=
TASK=pick
SEED=7
PERIOD_MS=50
OUT=runs/twin
EXTRA=()
while [ $# -gt 0 ]; do
  case "$1" in
    --episodes) EPISODES=$2; shift 2 ;;
    --config) CONFIG=$2; shift 2 ;;
    --policy) POLICY=$2; shift 2 ;;
    --segmenter) SEGMENTER=$2; shift 2 ;;
    --true-masks) TRUE_MASKS=1; shift ;;
    --task) TASK=$2; shift 2 ;;
    --seed) SEED=$2; shift 2 ;;
    --period-ms) PERIOD_MS=$2; shift 2 ;;
    --scene) SCENE=$2; shift 2 ;;
    --out) OUT=$2; shift 2 ;;
    --) shift; EXTRA=("$@"); break ;;
    *) echo "twin-run: unknown argument $1 (see the script's header)" >&2; exit 2 ;;
  esac
done
if [ "$TASK" != pick ]; then
  echo "twin-run: --task $TASK: only pick runs on the twin so far" >&2
  exit 2
fi

bash scripts/twin-setup.sh >&2
cargo build --release --features hardware --example sim_to_real >&2
mkdir -p "$OUT"

# Ports of their own, so a twin left over from another run cannot answer.
HTTP_PORT=${TWIN_HTTP_PORT:-8780}
CAMERA_PORT=${TWIN_CAMERA_PORT:-8781}
MODBUS_PORT=${TWIN_MODBUS_PORT:-63352}
twin/.venv/bin/python -m twin --config "$CONFIG" --http-port "$HTTP_PORT" \
  --camera-port "$CAMERA_PORT" --modbus-port "$MODBUS_PORT" > "$OUT/twin.log" 2>&1 &
TWIN=$!
# The twin runs in real time: a running grid (its pool and every job it started) is paused
# (SIGSTOP) for the run and resumed on exit.
GRID="$(pgrep -d' ' -f "examples/grid|bin/grid" || true)"
[ -n "$GRID" ] && kill -STOP $GRID
stop_twin() {
  kill -TERM "$TWIN" 2>/dev/null || true
  wait "$TWIN" 2>/dev/null || true
  if [ -n "$GRID" ]; then kill -CONT $GRID 2>/dev/null || true; fi
}
trap stop_twin EXIT
for _ in $(seq 1 600); do
  grep -q '^twin: ready' "$OUT/twin.log" && break
  kill -0 "$TWIN" 2>/dev/null || { echo "twin-run: the twin exited:" >&2; tail -20 "$OUT/twin.log" >&2; exit 1; }
  sleep 0.1
done
grep -q '^twin: ready' "$OUT/twin.log" || { echo "twin-run: the twin was not ready within 60 s" >&2; exit 1; }

target/release/examples/sim_to_real --robot twin --episodes "$EPISODES" --seed "$SEED" \
  --policy "$POLICY" --segmenter "$SEGMENTER" --out "$OUT" --log "$OUT/run.jsonl" \
  --twin-url "http://127.0.0.1:$HTTP_PORT" --gripper "tcp:127.0.0.1:$MODBUS_PORT" \
  --camera-base "http://127.0.0.1:$CAMERA_PORT/camera/base/snapshot.jpg" \
  --camera-wrist "http://127.0.0.1:$CAMERA_PORT/camera/wrist/snapshot.jpg" \
  --ignore-realtime --max-state-age-ms 100 --recover-into-envelope --period-ms "$PERIOD_MS" ${TRUE_MASKS:+--true-masks} \
  ${SCENE:+--scene "$SCENE"} \
  ${EXTRA[@]+"${EXTRA[@]}"} | tee "$OUT/sim_to_real.out"
