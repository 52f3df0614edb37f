#!/usr/bin/env bash
# Training throughput of the whole machine (issue 14): two `train` runs side by side on one
# thread each, for ROUNDS rounds, then `bench_train` alone on 1 and on 2 threads. A running
# grid pool is paused (SIGSTOP) for the measurement and resumed on exit.
#   cargo build --release --example train --example bench_train
#   bash scripts/bench_train_pair.sh [ROUNDS]
set -euo pipefail
cd "$(dirname "$0")/.."
ROUNDS=${1:-2}
OUT=runs/bench-train-pair
PIDS="$(pgrep -d' ' -f "examples/grid|bin/grid" || true)"
if [ -n "$PIDS" ]; then
  kill -STOP $PIDS
  trap "kill -CONT $PIDS" EXIT
fi
sleep 1
med() {
  python3 - "$1" <<'PY'
import csv, statistics, sys
rows = list(csv.DictReader(open(sys.argv[1])))[1:]
m = lambda k: statistics.median(float(r[k]) for r in rows if r.get(k))
print(sys.argv[1], "median SPS %.0f update %.3f s rollout %.3f s" % (m("charts/SPS"), m("charts/update_s"), m("charts/rollout_s")))
PY
}
for r in $(seq 1 "$ROUNDS"); do
  rm -rf "$OUT/s1" "$OUT/s2"
  echo "round $r: two runs side by side, one thread each"
  for s in 1 2; do
    RAYON_NUM_THREADS=1 ./target/release/examples/train --out "$OUT/s$s" --steps 16384 \
      --eval-every 0 --eval-episodes 4 --seed "$s" >/dev/null 2>&1 &
  done
  wait
  med "$OUT/s1/metrics.csv"
  med "$OUT/s2/metrics.csv"
done
echo "one run alone, one thread:"; ./target/release/examples/bench_train --threads 1 --json | tail -1
echo "one run alone, two threads:"; ./target/release/examples/bench_train --threads 2 --json | tail -1
