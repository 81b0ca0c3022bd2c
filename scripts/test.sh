#!/usr/bin/env bash
# Runs every test of the project: Python (models/), Rust (server/), end to end and
# reliability (tests/), the benchmark's smoke run, deploy/ checks and a short load test.
# Installs what it needs first (Python packages from PyPI, Rust crates from crates.io, three.js
# from npm, Chromium from Debian).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

echo "== setup: Python environment of models/"
bash scripts/python-env.sh
export ORT_DYLIB_PATH="$(ls "$root"/models/.venv/lib/python3*/site-packages/onnxruntime/capi/libonnxruntime.so.* | head -n 1)"
echo "ORT_DYLIB_PATH=$ORT_DYLIB_PATH"

echo "== setup: Blender (Debian package; tests/test_blender.py imports the BVH files in it)"
# Headless needs no recommended packages; python3-numpy is for Blender's glTF importer.
# (About 30 s and 650 MB the first time; nothing when already there.)
blender_pkgs=()
command -v blender >/dev/null || blender_pkgs+=(blender)
[ -d /usr/lib/python3/dist-packages/numpy ] || blender_pkgs+=(python3-numpy)
if [ ${#blender_pkgs[@]} -gt 0 ]; then
  sudo=""; [ "$(id -u)" -eq 0 ] || sudo="sudo"
  $sudo apt-get install -y --no-install-recommends "${blender_pkgs[@]}" \
    || { $sudo apt-get update && $sudo apt-get install -y --no-install-recommends "${blender_pkgs[@]}"; }
fi
export PMG_REQUIRE_BLENDER=1  # tests/test_blender.py fails, not skips, without Blender

echo "== setup: three.js for the web studio (npm; server/build.rs needs it before cargo), and the Khronos glTF validator"
bash scripts/web-deps.sh
export PMG_REQUIRE_GLTF_VALIDATOR=1  # tests/test_e2e.py fails, not skips, without gltf-validator

echo "== setup: Chromium for the studio's browser test (Debian's chromium and chromium-driver)"
# (With their recommended packages, the fonts among them: that is what the test ran with.)
if ! command -v chromium >/dev/null || ! command -v chromedriver >/dev/null; then
  sudo=""; [ "$(id -u)" -eq 0 ] || sudo="sudo"
  $sudo apt-get install -y chromium chromium-driver \
    || { $sudo apt-get update && $sudo apt-get install -y chromium chromium-driver; }
fi
export PMG_REQUIRE_BROWSER=1  # tests/test_studio.py fails, not skips, without Chromium

echo "== models/: pytest"
(cd models && .venv/bin/python -m pytest -q)

echo "== server/: format, lints, tests"
cargo fmt --all --check
cargo clippy --workspace --all-targets --locked -- -D warnings
cargo test --workspace --locked

# `cargo test` built target/debug/pmg (the integration tests run the binary).
export PMG_BIN="$root/target/debug/pmg"

echo "== tests/: end to end (bundle exported by models/, served by server/; its BVH and glb files in Blender and the glTF validator)"
models/.venv/bin/python -m pytest -q -p no:cacheprovider tests/test_e2e.py

echo "== tests/: the web studio in headless Chromium (screenshot in target/studio.png)"
models/.venv/bin/python -m pytest -q -p no:cacheprovider tests/test_studio.py

echo "== tests/: Blender imports the BVH and glb files (joints within 1 mm)"
models/.venv/bin/python -m pytest -q -p no:cacheprovider tests/test_blender.py

echo "== tests/reliability/: overload, vanishing clients, SIGTERM under load, schemathesis"
PMG_RELIABILITY_REPORT="$root/target/reliability.json" \
  models/.venv/bin/python -m pytest -q -p no:cacheprovider tests/reliability

echo "== bench/: the benchmark's smoke run (every request must get 200)"
bash bench/run.sh --smoke --bin "$PMG_BIN" --out "$root/target/bench-smoke"

echo "== deploy/: promtool checks, alert rule tests, dashboard metrics, hadolint, kubernetes-validate, compose schema"
bash deploy/check.sh

echo "== loadtest/: a short k6 run (HTTP and gRPC streaming) against the tiny bundle"
bash loadtest/run.sh --ci --bin "$PMG_BIN"
