#!/usr/bin/env bash
# The long fuzz run of request decoding and validation (server/tests/fuzz.rs; the test
# command runs the same properties with 32,768 cases each in the debug build).
#
#   bash scripts/fuzz.sh            # 1,000,000 cases per property, release build
#   bash scripts/fuzz.sh 200000     # another count
#
# A failing case is shrunk, printed, and added to server/tests/fuzz.proptest-regressions,
# which the test command replays first: commit that file with the fix.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
cases="${1:-1000000}"
export PMG_FUZZ_CASES="$cases"
start=$(date +%s)
cargo test --release --locked -p pmg-server --test fuzz -- --test-threads "$(nproc)"
echo "fuzz.sh: $cases cases per property, $(( $(date +%s) - start )) s (build included)"
