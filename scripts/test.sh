#!/usr/bin/env bash
# Runs every test of the project: Python (models/), Rust (server/), end to end and
# reliability (tests/), the benchmark's smoke run, deploy/ checks and a short load test.
# Installs what it needs first (Python packages from PyPI, Rust crates from crates.io).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

echo "== setup: Python environment of models/"
bash scripts/python-env.sh
export ORT_DYLIB_PATH="$(ls "$root"/models/.venv/lib/python3*/site-packages/onnxruntime/capi/libonnxruntime.so.* | head -n 1)"
echo "ORT_DYLIB_PATH=$ORT_DYLIB_PATH"

echo "== models/: pytest"
(cd models && .venv/bin/python -m pytest -q)

echo "== server/: format, lints, tests"
cargo fmt --all --check
cargo clippy --workspace --all-targets --locked -- -D warnings
cargo test --workspace --locked

# `cargo test` built target/debug/pmg (the integration tests run the binary).
export PMG_BIN="$root/target/debug/pmg"

echo "== tests/: end to end (bundle exported by models/, served by server/)"
models/.venv/bin/python -m pytest -q -p no:cacheprovider tests/test_e2e.py

echo "== tests/reliability/: overload, vanishing clients, SIGTERM under load, schemathesis"
PMG_RELIABILITY_REPORT="$root/target/reliability.json" \
  models/.venv/bin/python -m pytest -q -p no:cacheprovider tests/reliability

echo "== bench/: the benchmark's smoke run (every request must get 200)"
bash bench/run.sh --smoke --bin "$PMG_BIN" --out "$root/target/bench-smoke"

echo "== deploy/: promtool checks, alert rule tests, dashboard metrics, hadolint, kubernetes-validate, compose schema"
bash deploy/check.sh

echo "== loadtest/: a short k6 run (HTTP and gRPC streaming) against the tiny bundle"
bash loadtest/run.sh --ci --bin "$PMG_BIN"
