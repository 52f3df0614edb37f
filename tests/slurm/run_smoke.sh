#!/usr/bin/env bash
# The smoke grid (grids/smoke.toml) through a real Slurm: `grid slurm --submit` submits its
# three stages as sbatch arrays chained with afterok; this waits for them, then checks that
# every task completed, that the dependencies held (bank started after pick ended, place
# after bank), `grid status` (all done), `grid collect` (every row against the runs'
# result.json) and every file (stage scripts, one Slurm log per array task, the bank, the
# run directories, the CSV and the markdown table).
#
# Needs the cluster up (bash scripts/slurm-cluster.sh start) and the grid binary built
# (cargo build --features ci-features --example grid). Environment:
#   GRID=path          the grid binary (default target/debug/examples/grid)
#   DEADLINE_S=900     how long the arrays may take, queueing included
#   KEEP=1             keep the temporary folder on success too
set -euo pipefail
cd "$(dirname "$0")/../.."
REPO="$PWD"
GRID="${GRID:-$REPO/target/debug/examples/grid}"
DEADLINE_S="${DEADLINE_S:-900}"

say() { echo "run_smoke: $*"; }
fail() {
  echo "run_smoke: FAIL: $*" >&2
  exit 1
}

[ -x "$GRID" ] || fail "$GRID is missing: cargo build --features ci-features --example grid"
command -v sbatch >/dev/null || fail "no sbatch: bash scripts/slurm-cluster.sh start"
sinfo -h >/dev/null 2>&1 || fail "no Slurm controller answers: bash scripts/slurm-cluster.sh start"
command -v python3 >/dev/null || fail "python3 is needed to check the JSON and CSV"

TMP="$(mktemp -d /tmp/docir-grid-slurm.XXXXXX)"
OUT="$TMP/runs"
SPEC="$TMP/smoke.toml"
JOBS=()
finish() {
  local rc=$?
  if [ "$rc" != 0 ]; then
    # Leave nothing queued behind a failure.
    [ "${#JOBS[@]}" = 0 ] || scancel "${JOBS[@]}" 2>/dev/null || true
    echo "--- squeue" >&2
    squeue >&2 || true
    for id in "${JOBS[@]}"; do
      echo "--- scontrol show job $id" >&2
      scontrol show job "$id" >&2 || true
    done
    for f in "$OUT"/slurm/*.out; do
      [ -f "$f" ] || continue
      echo "--- $f (last 40 lines)" >&2
      tail -40 "$f" >&2
    done
    echo "run_smoke: kept $TMP" >&2
  elif [ "${KEEP:-}" = 1 ]; then
    say "kept $TMP"
  else
    rm -rf "$TMP"
  fi
}
trap finish EXIT

# The smoke spec with its runs under $OUT (absolute: the array tasks run from any folder).
sed -e "s#^out = \"runs/grid/smoke\"\$#out = \"$OUT\"#" \
  -e "s#^results = \"runs/grid/smoke-results\"\$#results = \"$TMP/results\"#" grids/smoke.toml >"$SPEC"
grep -qxF "results = \"$TMP/results\"" "$SPEC" || fail "grids/smoke.toml has no line results = \"runs/grid/smoke-results\""
grep -qxF "out = \"$OUT\"" "$SPEC" || fail "grids/smoke.toml has no line out = \"runs/grid/smoke\""

T0=$SECONDS
cd "$TMP"
SUBMIT_LOG="$TMP/submit.log"
"$GRID" slurm --spec "$SPEC" --submit | tee "$SUBMIT_LOG"
declare -A ID
for stage in pick bank place; do
  id="$(sed -n "s/^submitted $stage as job \([0-9][0-9]*\)\$/\1/p" "$SUBMIT_LOG")"
  [ -n "$id" ] || fail "grid slurm did not submit the $stage stage"
  ID[$stage]="$id"
  JOBS+=("$id")
done
say "submitted pick ${ID[pick]}, bank ${ID[bank]}, place ${ID[place]}"

# The stage scripts: one array task each (the smoke grid has one job per stage), the stage's
# job, and the Slurm options the grid promises.
for stage in pick bank place; do
  s="$OUT/slurm/smoke-$stage.sbatch"
  [ -s "$s" ] || fail "$s missing"
  for line in "#SBATCH --array=0-0" "#SBATCH --cpus-per-task=1" "#SBATCH --time=00:10:00" \
    "#SBATCH --requeue" "#SBATCH --output=$OUT/slurm/%x-%a.out" \
    "job --spec $SPEC --stage $stage --index \"\$SLURM_ARRAY_TASK_ID\""; do
    grep -qF -- "$line" "$s" || fail "$s lacks: $line"
  done
done

# While place waits, the controller must hold it on bank (afterok), not just run it later.
rec="$(scontrol show job -o "${ID[place]}")"
case "$rec" in
  *JobState=PENDING*)
    echo "$rec" | grep -q "Dependency=afterok:${ID[bank]}_\*" \
      || fail "place is pending without afterok on bank ${ID[bank]}: $rec"
    say "place pending on $(echo "$rec" | grep -o 'Dependency=[^ ]*')"
    ;;
  *) say "place no longer pending at the first look (its dependency is checked by the times)" ;;
esac

# Wait for every array task to end. MinJobAge=600 in the test cluster's slurm.conf keeps
# finished records in scontrol for 10 min.
field() { grep -o "\b$1=[^ ]*" <<<"$2" | head -1 | cut -d= -f2-; }
deadline=$((SECONDS + DEADLINE_S))
while :; do
  all_done=1
  for stage in pick bank place; do
    rec="$(scontrol show job -o "${ID[$stage]}")" || fail "scontrol knows no job ${ID[$stage]} ($stage)"
    while read -r line; do
      [ -n "$line" ] || continue
      state="$(field JobState "$line")"
      reason="$(field Reason "$line")"
      case "$state" in
        COMPLETED) ;;
        PENDING)
          all_done=0
          [ "$reason" != DependencyNeverSatisfied ] || fail "$stage never runs: a stage before it failed"
          ;;
        RUNNING | CONFIGURING | COMPLETING | REQUEUED | RESIZING | SUSPENDED) all_done=0 ;;
        *) fail "$stage array task $(field ArrayTaskId "$line") ended $state (ExitCode $(field ExitCode "$line"))" ;;
      esac
    done <<<"$rec"
  done
  [ "$all_done" = 0 ] || break
  [ "$SECONDS" -lt "$deadline" ] || fail "the arrays did not finish in ${DEADLINE_S}s"
  sleep 2
done
say "all array tasks completed in $((SECONDS - T0))s"

# Every task: COMPLETED, exit 0, an array task 0 of its job; the stages one after another.
declare -A START END
for stage in pick bank place; do
  rec="$(scontrol show job -o "${ID[$stage]}")"
  [ "$(grep -c . <<<"$rec")" = 1 ] || fail "$stage: expected 1 array task, got: $rec"
  [ "$(field ExitCode "$rec")" = 0:0 ] || fail "$stage exit code $(field ExitCode "$rec")"
  [ "$(field ArrayJobId "$rec")" = "${ID[$stage]}" ] && [ "$(field ArrayTaskId "$rec")" = 0 ] \
    || fail "$stage is not array task 0 of ${ID[$stage]}: $rec"
  START[$stage]="$(date -d "$(field StartTime "$rec")" +%s)"
  END[$stage]="$(date -d "$(field EndTime "$rec")" +%s)"
  say "$stage ${ID[$stage]}_0: $(field StartTime "$rec") → $(field EndTime "$rec") ($(field RunTime "$rec"))"
done
[ "${START[bank]}" -ge "${END[pick]}" ] || fail "bank started before pick ended"
[ "${START[place]}" -ge "${END[bank]}" ] || fail "place started before bank ended"

# One Slurm log per array task, with the job's own output in it (it names its run or bank).
declare -A NAME=([pick]=pick-varying-2c1p/docir-s1 [bank]="bank place-varying-2c1p"
  [place]=place-varying-2c1p/docir-s1)
for stage in pick bank place; do
  log="$OUT/slurm/smoke-$stage-0.out"
  [ -s "$log" ] || fail "$log missing or empty"
  grep -qF "${NAME[$stage]}" "$log" || fail "$log does not mention ${NAME[$stage]}"
  ! grep -q "slurmstepd: error" "$log" || fail "$log: $(grep "slurmstepd: error" "$log")"
done
n_logs="$(find "$OUT/slurm" -name '*.out' | wc -l)"
[ "$n_logs" = 3 ] || fail "expected 3 Slurm logs, found $n_logs: $(ls "$OUT/slurm")"

# The runs and the bank.
for run in pick-varying-2c1p/docir-s1 place-varying-2c1p/docir-s1; do
  [ -s "$OUT/$run/result.json" ] || fail "$OUT/$run/result.json missing"
  [ -s "$OUT/$run/metrics.csv" ] || fail "$OUT/$run/metrics.csv missing"
done
banks=("$OUT"/banks/*.json)
[ "${banks[*]}" = "$OUT/banks/place-varying-2c1p.json" ] && [ -s "${banks[0]}" ] \
  || fail "expected the one bank $OUT/banks/place-varying-2c1p.json, found: ${banks[*]}"

# grid status: both runs done, the bank done.
STATUS="$("$GRID" status --spec "$SPEC")" || fail "grid status failed"
echo "$STATUS"
python3 - "$STATUS" <<'EOF' || fail "grid status does not say all done"
import json, sys
lines = sys.argv[1].strip().splitlines()
s = json.loads(lines[-1])
assert s == {"done": 2, "partial": 0, "pending": 0}, s
bank = [l for l in lines if l.startswith("bank")]
assert len(bank) == 1 and bank[0].split()[-1] == "done", lines
EOF

# grid collect: the CSV has the two runs, each row what its result.json says; the table too.
"$GRID" collect --spec "$SPEC" --out "$TMP/results" || fail "grid collect failed"
[ -s "$TMP/results/smoke.csv" ] || fail "smoke.csv missing"
[ -s "$TMP/results/smoke.md" ] || fail "smoke.md missing"
python3 - "$TMP/results" "$OUT" <<'EOF' || fail "the collected results are wrong"
import csv, json, os, sys
res, out = sys.argv[1], sys.argv[2]
rows = list(csv.DictReader(open(os.path.join(res, "smoke.csv"))))
assert [r["task"] for r in rows] == ["pick", "place"], rows
for r in rows:
    assert (r["target"], r["cubes"], r["plates"], r["method"], r["seed"]) == (
        "varying", "2", "1", "docir", "1"), r
    assert r["env_steps"] == "256", r
    assert r["test_episodes"] == "6", r
    n, k = int(r["test_episodes"]), int(r["test_successes"])
    assert 0 <= k <= n and abs(float(r["success"]) - k / n) < 1e-4, r
    assert 0 <= int(r["best_step"]) <= 256 and float(r["wall_clock_s"]) > 0, r
    j = json.load(open(os.path.join(out, f"{r['task']}-varying-2c1p", "docir-s1", "result.json")))
    for key in ("task", "target", "method"):
        assert r[key] == j[key], (key, r, j)
    for key in ("cubes", "plates", "seed", "env_steps", "best_step", "test_episodes", "test_successes"):
        assert int(r[key]) == j[key], (key, r, j)
    for key in ("success", "selection_success", "mean_length"):
        assert abs(float(r[key]) - j[key]) < 1e-2, (key, r, j)
md = open(os.path.join(res, "smoke.md")).read()
assert "pick (2, 1)" in md and "place (2, 1)" in md, md
print("run_smoke: smoke.csv:", len(rows), "rows, each its result.json; smoke.md has both columns")
EOF

say "OK: the smoke grid through Slurm in $((SECONDS - T0))s"
