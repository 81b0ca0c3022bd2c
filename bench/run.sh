#!/usr/bin/env bash
# One command for the pmg benchmark (bench/bench.py; docs/performance.md explains it):
# throughput and latency at concurrency 1, 4, 16, 32 with batching on and off, and for
# the old default engine (--workers 1 --threads 1) against the new one (no flags), the
# service's single-request latency against the Python reference sampler, and the share
# of a request spent in ONNX Runtime. Writes bench/results/<date>.json and .md.
#
#   bench/run.sh                                   # tiny bundle, ~9 min on 2 cores
#   bench/run.sh --bundle models/bundles/default   # the real model, ~10 min
#   bench/run.sh --bundle models/bundles/default --skip-batching --skip-python --skip-int8
#                                                  # the engine-workers comparison alone
#   bench/run.sh --smoke --out /tmp/bench          # CI: ~30 s, fails on any non-200
#   bench/run.sh --help                            # every option
#   bench/run.sh --paper                           # the paper-size model, timed (bench/paper.py), ~17 min
#   bench/run.sh --paper --help                    # its options
#
# The binary is target/release/pmg (built when missing) unless --bin or PMG_BIN says
# otherwise; ONNX Runtime is ORT_DYLIB_PATH, else the models/.venv onnxruntime wheel's
# library (the one the Python reference uses). Needs models/.venv (scripts/python-env.sh).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
py="$root/models/.venv/bin/python"
[ -x "$py" ] || { echo "bench/run.sh: models/.venv missing: run scripts/python-env.sh first" >&2; exit 2; }
want_bin=1
for a in "$@"; do case "$a" in --bin|--bin=*|-h|--help) want_bin=0 ;; esac; done
if [ "$want_bin" = 1 ] && [ -z "${PMG_BIN:-}" ] && [ ! -x target/release/pmg ]; then
  echo "bench/run.sh: building target/release/pmg" >&2
  bash scripts/web-deps.sh >&2
  cargo build --release --locked -p pmg-server >&2
fi
if [ "${1:-}" = "--paper" ]; then
  shift
  exec "$py" bench/paper.py "$@"
fi
exec "$py" bench/bench.py "$@"
