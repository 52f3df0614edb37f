#!/usr/bin/env bash
# Two builds of `bench_train` alternated (issue 14): ROUNDS rounds of two runs side by side on
# one thread each (--steps 16384), then ROUNDS rounds of one run alone (--steps 8192). Prints
# env steps/s, policy and update seconds per iteration and the FMA peak per run. A running
# grid pool is paused (SIGSTOP) for the measurement and resumed on exit.
#   cp target/release/examples/bench_train /tmp/bt_before   # build A, then build B
#   bash scripts/bench_train_ab.sh /tmp/bt_before target/release/examples/bench_train [ROUNDS]
set -uo pipefail
A=${1:?bench_train binary A}
B=${2:?bench_train binary B}
ROUNDS=${3:-3}
PIDS="$(pgrep -d' ' -f "examples/grid|bin/grid" || true)"
if [ -n "$PIDS" ]; then
  kill -STOP $PIDS
  trap "kill -CONT $PIDS" EXIT
fi
sleep 1
TMP=$(mktemp -d)
js() {
  python3 -c "import json,sys; d=json.loads(sys.stdin.read().strip().splitlines()[-1]); print(round(d['env_steps_per_s']), round(d['policy_s'],3), round(d['update_s'],3), round(d['fma_peak_gflops']))"
}
run() { RAYON_NUM_THREADS=1 "$1" --threads 1 --steps "$2" --json 2>/dev/null | js; }
for r in $(seq 1 "$ROUNDS"); do
  for b in A B; do
    bin=$A; [ "$b" = B ] && bin=$B
    (run "$bin" 16384 > "$TMP/1") &
    (run "$bin" 16384 > "$TMP/2") &
    wait
    echo "round $r $b pair: $(cat "$TMP/1") | $(cat "$TMP/2")"
  done
done
for r in $(seq 1 "$ROUNDS"); do
  for b in A B; do
    bin=$A; [ "$b" = B ] && bin=$B
    echo "round $r $b single: $(run "$bin" 8192)"
  done
done
rm -rf "$TMP"
