#!/usr/bin/env bash
# Bounded libFuzzer run of the parser: run.sh BUILD_DIR SECONDS
# Seeds the corpus with the golden frames, fuzzes, prints the executions and writes
# BUILD_DIR/fuzz-report.json. Exits non-zero when the fuzzer found a crash (artifact in BUILD_DIR).
set -euo pipefail
build=$1
seconds=${2:-60}
corpus=$build/corpus
mkdir -p "$corpus"
"$build/test_proteus_fb" --write-seeds "$corpus"
start=$(date +%s)
set +e
"$build/pfb_fuzz" -max_total_time="$seconds" -print_final_stats=1 -artifact_prefix="$build/" \
  "$corpus" >"$build/fuzz.log" 2>&1
rc=$?
set -e
elapsed=$(( $(date +%s) - start ))
stat() { sed -n "s/^stat::$1: *//p" "$build/fuzz.log" | tail -1; }
execs=$(stat number_of_executed_units)
rss=$(stat peak_rss_mb)
new=$(stat new_units_added)
units=$(find "$corpus" -type f | wc -l)
crashes=$(find "$build" -maxdepth 1 -name 'crash-*' -o -maxdepth 1 -name 'leak-*' -o -maxdepth 1 -name 'timeout-*' | wc -l)
grep -E "^#[0-9]+[[:space:]]+(INITED|DONE)|^Done|ERROR|SUMMARY" "$build/fuzz.log" || true
cov=$(sed -n 's/^#[0-9]*[[:space:]]*DONE[[:space:]]*cov: *\([0-9]*\).*/\1/p' "$build/fuzz.log" | tail -1)
echo "fuzz: ${execs:-0} executions in ${elapsed} s ($(( ${execs:-0} / (elapsed > 0 ? elapsed : 1) ))/s), corpus ${units} inputs (+${new:-0}), coverage ${cov:-?} edges, peak RSS ${rss:-?} MB, exit ${rc}, crash artifacts ${crashes}"
cat >"$build/fuzz-report.json" <<JSON
{"executions": ${execs:-0}, "seconds": ${elapsed}, "corpus_inputs": ${units}, "new_units": ${new:-0}, "coverage_edges": ${cov:-null}, "peak_rss_mb": ${rss:-null}, "exit_code": ${rc}, "crash_artifacts": ${crashes}}
JSON
echo "fuzz: report in $build/fuzz-report.json"
exit $rc
