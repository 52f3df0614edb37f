#!/usr/bin/env bash
# Two builds of `bench_train` compared on this machine, paired (issue 14): each round runs
# build A and build B at the same time, one thread each, pinned to different cores (swapped
# every round), so both see the same machine. On the shared 2-core VM the speed of the same
# kernel swings by up to 2x within seconds (docs/BENCHMARKS.md, "Measuring on this machine"):
# runs one after the other compare the machine's moods, not the builds. Prints each round's
# env steps/s and update seconds, the ratio B/A per round, and the median ratio. A running
# grid pool is paused (SIGSTOP) for the measurement and resumed on exit.
#   cp target/release/examples/bench_train /tmp/bench_train_a   # before the change
#   cargo build --release --example bench_train                 # after it
#   bash scripts/bench_train_ab.sh /tmp/bench_train_a target/release/examples/bench_train [ROUNDS] [STEPS]
set -euo pipefail
cd "$(dirname "$0")/.."
A=${1:?usage: bench_train_ab.sh BIN_A BIN_B [ROUNDS] [STEPS]}
B=${2:?usage: bench_train_ab.sh BIN_A BIN_B [ROUNDS] [STEPS]}
ROUNDS=${3:-4}
STEPS=${4:-8192}
OUT=$(mktemp -d)
PIDS="$(pgrep -d' ' -f "examples/grid|bin/grid" || true)"
if [ -n "$PIDS" ]; then
  kill -STOP $PIDS
  trap "kill -CONT $PIDS; rm -rf $OUT" EXIT
else
  trap "rm -rf $OUT" EXIT
fi
sleep 1
for r in $(seq 1 "$ROUNDS"); do
  ca=$(( r % 2 )); cb=$(( 1 - ca ))
  RAYON_NUM_THREADS=1 taskset -c "$ca" "$A" --threads 1 --steps "$STEPS" --json 2>/dev/null | tail -n 1 >"$OUT/a$r" &
  RAYON_NUM_THREADS=1 taskset -c "$cb" "$B" --threads 1 --steps "$STEPS" --json 2>/dev/null | tail -n 1 >"$OUT/b$r" &
  wait
done
python3 - "$OUT" "$ROUNDS" "$STEPS" <<'PY'
import json, statistics, sys
out, rounds, steps = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
ratios = []
for r in range(1, rounds + 1):
    a = json.load(open(f"{out}/a{r}"))
    b = json.load(open(f"{out}/b{r}"))
    ratio = b["env_steps_per_s"] / a["env_steps_per_s"]
    ratios.append(ratio)
    print(f"round {r}: A {a['env_steps_per_s']:.0f} env steps/s (update {a['update_s']:.2f} s), "
          f"B {b['env_steps_per_s']:.0f} (update {b['update_s']:.2f} s), B/A {ratio:.3f}")
print(json.dumps({"rounds": rounds, "steps": steps, "median_ratio_b_over_a": statistics.median(ratios),
                  "min_ratio": min(ratios), "max_ratio": max(ratios)}))
PY
