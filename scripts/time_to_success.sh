#!/usr/bin/env bash
# Wall-clock time until a DOCIR Pick policy learns from pixels: `train --stop-at-success`
# per seed, evaluation included in the time, then 100 held-out test episodes on the policy it
# stopped with (outside the time). Prints one JSON line per seed (`reached`, `env_steps`,
# `wall_s`, `selection_success`, `test_success`, ...). A running grid pool is paused
# (SIGSTOP) for the measurement and resumed on exit.
#
#   cargo build --release --example train
#   bash scripts/time_to_success.sh [--cubes C] [--plates P] [--seeds "S ..."] [--threads T]
#                                   [--target X] [--steps N] [--eval-every N]
#                                   [--eval-episodes N] [--out DIR] [-- TRAIN_ARGS...]
set -euo pipefail
cd "$(dirname "$0")/.."

CUBES=2
PLATES=1
SEEDS="101 102 103"
THREADS=2
TARGET=0.9
STEPS=300000
EVAL_EVERY=10240
EVAL_EPISODES=50
OUT=runs/time-to-success
EXTRA=()
while [ $# -gt 0 ]; do
  case "$1" in
    --cubes) CUBES=$2; shift 2 ;;
    --plates) PLATES=$2; shift 2 ;;
    --seeds) SEEDS=$2; shift 2 ;;
    --threads) THREADS=$2; shift 2 ;;
    --target) TARGET=$2; shift 2 ;;
    --steps) STEPS=$2; shift 2 ;;
    --eval-every) EVAL_EVERY=$2; shift 2 ;;
    --eval-episodes) EVAL_EPISODES=$2; shift 2 ;;
    --out) OUT=$2; shift 2 ;;
    --) shift; EXTRA=("$@"); break ;;
    *) echo "time_to_success: unknown argument $1 (see the script's header)" >&2; exit 2 ;;
  esac
done
BIN=target/release/examples/train
[ -x "$BIN" ] || { echo "time_to_success: build it first: cargo build --release --example train" >&2; exit 1; }

PIDS="$(pgrep -d' ' -f "examples/grid|bin/grid" || true)"
if [ -n "$PIDS" ]; then
  kill -STOP $PIDS
  trap "kill -CONT $PIDS" EXIT
fi
for s in $SEEDS; do
  dir="$OUT/docir-pick-varying-${CUBES}c${PLATES}p-t${THREADS}-s$s"
  rm -rf "$dir"
  RAYON_NUM_THREADS=$THREADS "$BIN" --method docir --task pick --target varying \
    --cubes "$CUBES" --plates "$PLATES" --steps "$STEPS" --seed "$s" --out "$dir" \
    --eval-every "$EVAL_EVERY" --eval-episodes "$EVAL_EPISODES" \
    --stop-at-success "$TARGET" --test-episodes 100 ${EXTRA[@]+"${EXTRA[@]}"} \
    2>/dev/null | tail -1 | python3 -c '
import json, sys
s = json.load(sys.stdin)
keep = ("reached", "env_steps", "wall_s", "selection_success", "test_success", "out")
print(json.dumps({"seed": int(sys.argv[1]), "threads": int(sys.argv[2]),
                  **{k: s.get(k) for k in keep}}))' "$s" "$THREADS"
done
