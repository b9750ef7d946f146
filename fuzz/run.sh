#!/usr/bin/env bash
# Fuzzes every target for SECONDS each (cargo fuzz, nightly, AddressSanitizer with leak
# detection), starting from the committed seeds (fuzz/seeds/<target>/); the corpus grows in
# target/fuzz-corpus/<target>/. Fails on any crash, leak report or timeout (a single input
# running over 20 s); the input that failed is under fuzz/artifacts/<target>/: add it to
# fuzz/regressions/<target>/ with the fix.
#
#   fuzz/run.sh SECONDS [TARGET...]      (default: every target)
set -euo pipefail
FUZZ=$(cd "$(dirname "$0")" && pwd)
ROOT=$(cd "$FUZZ/.." && pwd)
SECONDS_EACH=${1:?usage: fuzz/run.sh SECONDS [TARGET...]}
shift
TARGETS=("$@")
if [ ${#TARGETS[@]} -eq 0 ]; then
    TARGETS=(model_open model_mutate cloud_read checkpoint_import register c_abi)
fi
command -v cargo-fuzz >/dev/null || { echo "fuzz/run.sh: cargo install cargo-fuzz (nightly)" >&2; exit 1; }
cd "$FUZZ"
status=0
for t in "${TARGETS[@]}"; do
    corpus=$ROOT/target/fuzz-corpus/$t
    mkdir -p "$corpus"
    log=$ROOT/target/fuzz-$t.log
    echo "fuzzing $t for ${SECONDS_EACH} s" >&2
    # --debug-assertions: overflow checks on; a wrap is a finding.
    if cargo +nightly fuzz run --features fuzz --release --debug-assertions "$t" "$corpus" "$FUZZ/seeds/$t" -- \
        -max_total_time="$SECONDS_EACH" -timeout=20 -rss_limit_mb=4096 -max_len=65536 \
        -print_final_stats=1 >"$log" 2>&1; then
        execs=$(sed -n 's/^stat::number_of_executed_units: *//p' "$log" | tail -1)
        echo "$t: ok, ${execs:-?} executions"
    else
        echo "$t: FAILED (log $log)"
        tail -40 "$log" >&2
        status=1
    fi
done
exit $status
