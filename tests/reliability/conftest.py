"""Shared pieces of the reliability tests: find the binary, the ONNX Runtime library and the
bundle; start `pmg serve` on free ports; read /metrics and the process's RSS.

Environment:
- PMG_BIN: the pmg binary (default target/release/pmg, else target/debug/pmg);
- ORT_DYLIB_PATH: libonnxruntime.so (default: the models/.venv onnxruntime wheel's);
- PMG_BUNDLE: the model bundle (default models/bundles/tiny);
- PMG_RELIABILITY_REPORT: a JSON file to write the measured figures to (optional).
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
REQUEST = ROOT / "loadtest" / "request.json"

# Figures the tests measured, printed at the end of the run (and written to
# PMG_RELIABILITY_REPORT when set).
REPORT: dict[str, dict] = {}


def binary() -> Path:
    env = os.environ.get("PMG_BIN")
    if env:
        b = Path(env)
        if not b.is_file():
            pytest.fail(f"PMG_BIN={env}: no such file; build it with `cargo build --release -p pmg-server`")
        return b
    for b in (ROOT / "target" / "release" / "pmg", ROOT / "target" / "debug" / "pmg"):
        if b.is_file():
            return b
    pytest.fail("no pmg binary: build it with `cargo build --release -p pmg-server` (or `cargo build -p "
                "pmg-server`), or set PMG_BIN to its path")


def ort_dylib() -> str:
    env = os.environ.get("ORT_DYLIB_PATH")
    if env:
        if not Path(env).is_file():
            pytest.fail(f"ORT_DYLIB_PATH={env}: no such file")
        return env
    libs = sorted(ROOT.glob("models/.venv/lib/python3*/site-packages/onnxruntime/capi/libonnxruntime.so.*"))
    if not libs:
        pytest.fail("no ONNX Runtime library: set ORT_DYLIB_PATH (scripts/ort-env.sh prints one)")
    return str(libs[0])


def bundle_dir() -> Path:
    b = Path(os.environ.get("PMG_BUNDLE", ROOT / "models" / "bundles" / "tiny"))
    if not b.is_absolute():
        b = ROOT / b
    if not (b / "manifest.json").is_file():
        pytest.fail(f"no model bundle at {b} (manifest.json missing)")
    return b


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def series(name: str, **labels: str) -> str:
    """The key of one labelled series in parse_metrics' result (labels in sorted order)."""
    return name + "{" + ",".join(f'{k}="{v}"' for k, v in sorted(labels.items())) + "}"


def parse_metrics(text: str) -> dict[str, float]:
    """Prometheus text -> {series(name, **labels): value} for each labelled series, and
    {bare name: sum over its label sets}."""
    out: dict[str, float] = {}
    for line in text.splitlines():
        if not line or line.startswith("#"):
            continue
        m = re.match(r"^([a-zA-Z_:][a-zA-Z0-9_:]*)(\{[^}]*\})?\s+(\S+)", line)
        if not m:
            continue
        v = float(m.group(3))
        if m.group(2):
            labels = dict(re.findall(r'(\w+)="((?:[^"\\]|\\.)*)"', m.group(2)))
            out[series(m.group(1), **labels)] = v
        out[m.group(1)] = out.get(m.group(1), 0.0) + v
    return out


def request_body(**overrides) -> dict:
    body = json.loads(REQUEST.read_text())
    body.update(overrides)
    return body


class Service:
    """`pmg serve` on free local ports. Use as a context manager; `terminate()` sends
    SIGTERM and returns the exit status."""

    def __init__(self, *flags: str, drain: int = 20, log_name: str = "pmg"):
        self.http_port, self.grpc_port = free_port(), free_port()
        while self.grpc_port == self.http_port:
            self.grpc_port = free_port()
        self.drain = drain
        self.cmd = [str(binary()), "serve", "--bundle", str(bundle_dir()), "--host", "127.0.0.1",
                    "--port", str(self.http_port), "--grpc-port", str(self.grpc_port),
                    "--ort-dylib", ort_dylib(), "--drain-timeout", str(drain), *flags]
        self.base = f"http://127.0.0.1:{self.http_port}"
        self.log_path = Path(os.environ.get("TMPDIR", "/tmp")) / f"{log_name}-{self.http_port}.log"
        self.proc: subprocess.Popen | None = None

    def __enter__(self) -> "Service":
        self.log = open(self.log_path, "w")
        # Only the flags configure it: no PMG_* setting of the caller's (an API key, say) leaks in.
        env = {k: v for k, v in os.environ.items() if not k.startswith("PMG_")}
        self.proc = subprocess.Popen(self.cmd, stdout=self.log, stderr=subprocess.STDOUT, env=env)
        deadline = time.time() + 120
        while True:
            if self.proc.poll() is not None:
                pytest.fail(f"pmg serve exited with {self.proc.returncode} before it was ready:\n{self.log_tail()}")
            try:
                with urllib.request.urlopen(self.base + "/readyz", timeout=2) as r:
                    if r.status == 200:
                        return self
            except OSError:
                pass
            if time.time() > deadline:
                self.kill()
                pytest.fail(f"pmg serve not ready after 120 s:\n{self.log_tail()}")
            time.sleep(0.1)

    def __exit__(self, *exc) -> None:
        if self.proc and self.proc.poll() is None:
            self.terminate()
        self.log.close()

    def log_tail(self, n: int = 4000) -> str:
        self.log.flush()
        return self.log_path.read_text()[-n:]

    def terminate(self, timeout: float | None = None) -> int | None:
        self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout=timeout if timeout is not None else self.drain + 10)
        except subprocess.TimeoutExpired:
            self.kill()
            return None

    def kill(self) -> None:
        self.proc.kill()
        self.proc.wait()

    def get(self, path: str, timeout: float = 10) -> tuple[int, bytes]:
        try:
            with urllib.request.urlopen(self.base + path, timeout=timeout) as r:
                return r.status, r.read()
        except urllib.error.HTTPError as e:
            return e.code, e.read()

    def post(self, body: dict, timeout: float = 120) -> tuple[int, dict]:
        req = urllib.request.Request(self.base + "/v1/generate", data=json.dumps(body).encode(),
                                     headers={"Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(req, timeout=timeout) as r:
                return r.status, json.loads(r.read())
        except urllib.error.HTTPError as e:
            return e.code, json.loads(e.read() or b"{}")

    def metrics(self) -> dict[str, float]:
        status, text = self.get("/metrics")
        assert status == 200, f"/metrics: {status}"
        return parse_metrics(text.decode())

    def rss_kb(self) -> int:
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
        raise RuntimeError("no VmRSS")


def pytest_terminal_summary(terminalreporter):
    if not REPORT:
        return
    terminalreporter.section("reliability figures")
    for name, figures in REPORT.items():
        terminalreporter.write_line(f"{name}: {json.dumps(figures)}")
    path = os.environ.get("PMG_RELIABILITY_REPORT")
    if path:
        Path(path).write_text(json.dumps(REPORT, indent=1) + "\n")
