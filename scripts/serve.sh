#!/usr/bin/env bash
# Runs the service on the bundled default model: HTTP on $PMG_PORT (8080), gRPC on
# $PMG_GRPC_PORT (50051). Installs the ONNX Runtime library from PyPI on first use.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
export ORT_DYLIB_PATH="${ORT_DYLIB_PATH:-$(bash scripts/ort-env.sh)}"
bundle="${PMG_BUNDLE:-$root/models/bundles/default}"
# three.js for the web studio at / (npm ci; embedded into the binary)
bash scripts/web-deps.sh
cargo build --release --locked -p pmg-server
exec "$root/target/release/pmg" serve --bundle "$bundle" \
  --port "${PMG_PORT:-8080}" --grpc-port "${PMG_GRPC_PORT:-50051}" "$@"
