#!/usr/bin/env bash
# The fine-tuning step (the last 2 blocks' forward + backward, batch 8: `bench_vit --backward
# 2`) against PyTorch's (`scripts/bench_vit_torch.py --backward 2`), at 224² and 112², on 1
# and 2 threads, alternated for ROUNDS rounds; with BASE set (another build's bench_vit) that
# build is timed in each round too. A running grid pool is paused (SIGSTOP) meanwhile.
# candle runs the step as `segment finetune` does by default, a shard of the batch per thread
# (`--shards T`; SHARDS=1 in the environment for one shard on all threads); BF16=1 adds the
# mixed-precision step on both sides (`--bf16`: bf16 products, PyTorch's autocast).
# Prints PyTorch ms / candle ms per round (above 1: candle faster) and their medians.
#
# Usage: bash crates/docir-segment/bench_vit_backward_vs_torch.sh PYTHON [ROUNDS] [OUT]
#   SECS / REPS in the environment: each run's timing (default 0.6 s × 3).
set -euo pipefail
cd "$(dirname "$0")/../.."
PY=${1:?usage: bench_vit_backward_vs_torch.sh PYTHON [ROUNDS] [OUT]}
ROUNDS=${2:-6}
OUT=${3:-/tmp/bench_vit_backward_rounds.txt}
EXTRA=(--backward 2 --secs "${SECS:-0.6}" --reps "${REPS:-3}")
[ -n "${BF16:-}" ] && EXTRA+=(--bf16)
cargo build --release -p docir-segment --example bench_vit
BIN=target/release/examples/bench_vit
PIDS="$(pgrep -d' ' -f "examples/grid|bin/grid" || true)"
if [ -n "$PIDS" ]; then
  kill -STOP $PIDS
  trap "kill -CONT $PIDS" EXIT
fi
sleep 1
: >"$OUT"
echo "start $(date -u +%FT%TZ)"
for r in $(seq 1 "$ROUNDS"); do
  for t in 2 1; do
    echo "$r candle $t $(RAYON_NUM_THREADS=$t "$BIN" "${EXTRA[@]}" --shards "${SHARDS:-$t}" --sizes 224,112 | tail -n 1)" >>"$OUT"
    if [ -n "${BASE:-}" ]; then
      echo "$r base $t $(RAYON_NUM_THREADS=$t "$BASE" "${EXTRA[@]}" ${BASE_ARGS:-} --sizes 224,112 | tail -n 1)" >>"$OUT"
    fi
    echo "$r torch $t $("$PY" scripts/bench_vit_torch.py --threads "$t" "${EXTRA[@]}" --sizes 224 112 | tail -n 1)" >>"$OUT"
  done
done
echo "end $(date -u +%FT%TZ)"
python3 - "$OUT" <<'PY'
import json, statistics, sys
ms = {}
for line in open(sys.argv[1]):
    r, impl, t, js = line.split(" ", 3)
    for res in json.loads(js)["results"]:
        ms.setdefault((impl, int(t), res["size"]), {})[int(r)] = res["ms_per_step"]
        if res.get("ms_per_step_bf16") is not None:
            ms.setdefault((impl + "_bf16", int(t), res["size"]), {})[int(r)] = res["ms_per_step_bf16"]
print("| input | threads | impl | ms (median) | PyTorch / impl per round | median |")
print("| --- | --- | --- | --- | --- | --- |")
for (impl, t, size), v in sorted(ms.items(), key=lambda kv: (-kv[0][2], -kv[0][1], kv[0][0])):
    if impl.startswith("torch"):
        continue
    # bf16 against PyTorch's autocast, f32 against PyTorch's f32.
    torch = ms[("torch_bf16" if impl.endswith("_bf16") else "torch", t, size)]
    ratios = [torch[r] / v[r] for r in sorted(v) if r in torch]
    print(f"| {size}² | {t} | {impl} | {statistics.median(v.values()):.1f} | "
          + ", ".join(f"{x:.2f}" for x in ratios) + f" | **{statistics.median(ratios):.2f}** |")
for t in (2, 1):
    for size in (224, 112):
        for impl in ("torch", "torch_bf16"):
            if (impl, t, size) in ms:
                print(f"{impl} {size}² {t} threads: median {statistics.median(ms[(impl, t, size)].values()):.1f} ms")
PY
