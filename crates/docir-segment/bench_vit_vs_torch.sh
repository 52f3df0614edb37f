#!/usr/bin/env bash
# The ViT-S/14 backbone forward, candle (examples/bench_vit.rs) against PyTorch
# (scripts/bench_vit_torch.py), alternated for ROUNDS rounds on this machine: each round runs
# candle and PyTorch on 2 threads, then both on 1 thread, then PyTorch on 2 threads with
# OMP_WAIT_POLICY=PASSIVE. The candle runs also time candle's own ops (`--reference`: the
# implementation before the fused kernels) in the same process. Prints medians and per-round ratios (PyTorch ms / candle ms: above 1
# means candle is faster) and keeps every JSON line in OUT.
#
# Usage (from anywhere): bash crates/docir-segment/bench_vit_vs_torch.sh PYTHON [ROUNDS] [OUT]
#   PYTHON: an interpreter with torch and numpy, e.g. a venv outside the repository.
#   SECS / REPS in the environment: each run's timing (default 1.5 s × 3). On a shared VM whose
#   speed swings within seconds, many short rounds (e.g. ROUNDS=6 SECS=0.6 REPS=2) and the
#   fastest round of each side (the table's last column) compare the implementations better
#   than medians of few long ones.
#   BF16=1 in the environment: both sides also time bf16 (candle `--bf16`: AMX tiles or AVX-512 BF16;
#   PyTorch `--bf16`: autocast, oneDNN), and the table gets the bf16 columns.
set -euo pipefail
cd "$(dirname "$0")/../.."
PY=${1:?usage: bench_vit_vs_torch.sh PYTHON [ROUNDS] [OUT]}
ROUNDS=${2:-3}
OUT=${3:-/tmp/bench_vit_rounds.txt}
EXTRA=(--secs "${SECS:-1.5}" --reps "${REPS:-3}")
if [ "${BF16:-0}" = 1 ]; then EXTRA+=(--bf16); fi
cargo build --release -p docir-segment --example bench_vit
BIN=target/release/examples/bench_vit
: >"$OUT"
echo "start $(date -u +%FT%TZ) $(uptime)"
for r in $(seq 1 "$ROUNDS"); do
    for t in 2 1; do
        echo "round $r: candle, $t threads; $(uptime)"
        echo "$r candle $t $(RAYON_NUM_THREADS=$t "$BIN" --reference "${EXTRA[@]}" | tail -n 1)" >>"$OUT"
        echo "round $r: torch, $t threads; $(uptime)"
        echo "$r torch $t $("$PY" scripts/bench_vit_torch.py --threads "$t" "${EXTRA[@]}" | tail -n 1)" >>"$OUT"
    done
    echo "round $r: torch, 2 threads, OMP_WAIT_POLICY=PASSIVE; $(uptime)"
    echo "$r torch-passive 2 $(OMP_WAIT_POLICY=PASSIVE "$PY" scripts/bench_vit_torch.py --threads 2 "${EXTRA[@]}" | tail -n 1)" >>"$OUT"
done
echo "end $(date -u +%FT%TZ) $(uptime)"
python3 - "$OUT" <<'EOF'
import json, statistics, sys
rows = {}
for line in open(sys.argv[1]):
    r, impl, t, js = line.split(" ", 3)
    for res in json.loads(js)["results"]:
        key = (impl, int(t), res["size"], res["batch"])
        rows.setdefault(key, {})[int(r)] = res["ms_per_call"]
        if res.get("ms_per_call_candle_ops") is not None:
            rows.setdefault(("candle-ops",) + key[1:], {})[int(r)] = res["ms_per_call_candle_ops"]
        for field in ("ms_per_call_bf16_amx", "ms_per_call_bf16"):
            if res.get(field) is not None:
                rows.setdefault((impl + "-bf16",) + key[1:], {})[int(r)] = res[field]
shapes = sorted({k[2:] for k in rows}, key=lambda s: (-s[0], s[1]))
print("| input | batch | threads | candle ms | candle ops ms (before) | PyTorch ms | PyTorch passive ms | ratio per round (PyTorch/candle) | fastest rounds: PyTorch/candle |")
print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
summary = []
for t in (2, 1):
    for s, b in shapes:
        c = rows.get(("candle", t, s, b), {})
        p = rows.get(("torch", t, s, b), {})
        pp = rows.get(("torch-passive", t, s, b), {})
        co = rows.get(("candle-ops", t, s, b), {})
        med = lambda d: round(statistics.median(d.values()), 1) if d else None
        ratios = [round(p[r] / c[r], 2) for r in sorted(c) if r in p]
        fastest = round(min(p.values()) / min(c.values()), 2) if c and p else None
        print(f"| {s}² | {b} | {t} | {med(c)} | {med(co)} | {med(p)} | {med(pp) if pp else '-'} | {', '.join(map(str, ratios))} | {fastest} |")
        summary.append({"size": s, "batch": b, "threads": t, "candle_ms": med(c), "candle_ops_ms": med(co), "torch_ms": med(p),
                        "torch_passive_ms": med(pp), "ratios_torch_over_candle": ratios, "fastest_ratio": fastest})
bf16 = [k for k in rows if k[0] == "candle-bf16"]
if bf16:
    print()
    print("| input | batch | threads | candle bf16 ms | PyTorch bf16 (autocast) ms | ratio per round (PyTorch/candle) |")
    print("| --- | --- | --- | --- | --- | --- |")
    for t in (2, 1):
        for s, b in shapes:
            c = rows.get(("candle-bf16", t, s, b), {})
            p = rows.get(("torch-bf16", t, s, b), {})
            med = lambda d: round(statistics.median(d.values()), 1) if d else None
            ratios = [round(p[r] / c[r], 2) for r in sorted(c) if r in p]
            print(f"| {s}² | {b} | {t} | {med(c)} | {med(p)} | {', '.join(map(str, ratios))} |")
            summary.append({"size": s, "batch": b, "threads": t, "bf16": True, "candle_ms": med(c),
                            "torch_ms": med(p), "ratios_torch_over_candle": ratios})
print(json.dumps({"rounds": summary}))
EOF
