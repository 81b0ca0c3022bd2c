#!/usr/bin/env bash
# Installs the ONNX Runtime shared library (from the PyPI wheel `onnxruntime`) into
# .ort/ at the repository root when absent, and prints the library's path.
# Only the service needs this; it is much lighter than the models/ environment.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$root/.ort"
if ! ls "$venv"/lib/python3*/site-packages/onnxruntime/capi/libonnxruntime.so.* >/dev/null 2>&1; then
  python3 -m venv "$venv" >&2
  "$venv/bin/python" -m pip install -q onnxruntime==1.32.0 >&2
fi
ls "$venv"/lib/python3*/site-packages/onnxruntime/capi/libonnxruntime.so.* | head -n 1
