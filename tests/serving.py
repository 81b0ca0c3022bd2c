"""Starting the `pmg serve` binary for the end-to-end tests of this folder: which binary
(PMG_BIN, default target/debug/pmg) and ONNX Runtime (ORT_DYLIB_PATH; scripts/test.sh sets
both), a free port, and a server that is ready before the test talks to it."""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import time
import urllib.request
from pathlib import Path
from typing import Iterator

import pytest

ROOT = Path(__file__).resolve().parents[1]


def binary() -> Path:
    b = Path(os.environ.get("PMG_BIN", ROOT / "target" / "debug" / "pmg"))
    if not b.exists():
        pytest.fail(f"service binary {b} not found: build it with `cargo build -p pmg-server` or set PMG_BIN")
    return b


def ort() -> str:
    p = os.environ.get("ORT_DYLIB_PATH")
    if not p or not Path(p).exists():
        pytest.fail("ORT_DYLIB_PATH must name libonnxruntime.so (scripts/test.sh sets it)")
    return p


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def serve(bundle: Path, env: dict[str, str] | None = None, ready_s: float = 120.0) -> Iterator[str]:
    """`pmg serve --bundle BUNDLE` on free ports; yields its base URL once /readyz says
    ready, stops it (SIGTERM, then SIGKILL after 20 s) afterwards."""
    http, grpc = free_port(), free_port()
    proc = subprocess.Popen(
        [str(binary()), "serve", "--bundle", str(bundle), "--port", str(http), "--grpc-port", str(grpc),
         "--host", "127.0.0.1", "--ort-dylib", ort()],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env={**os.environ, **(env or {})},
    )
    base = f"http://127.0.0.1:{http}"
    deadline = time.time() + ready_s
    try:
        while True:
            if proc.poll() is not None:
                pytest.fail(f"pmg serve exited with {proc.returncode}:\n{proc.stdout.read()}")
            try:
                with urllib.request.urlopen(base + "/readyz", timeout=2) as r:
                    if r.status == 200:
                        break
            except OSError:
                pass
            if time.time() > deadline:
                pytest.fail(f"pmg serve did not become ready in {ready_s:.0f} s")
            time.sleep(0.2)
        yield base
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
