"""Schemathesis against the running service's own /openapi.json: generated requests (valid
and invalid, every operation) never get a 5xx (its `not_a_server_error` check).

Schemathesis lives in its own environment, tests/reliability/.venv (PyPI package
`schemathesis`, pinned below), made on first use, so that it does not touch models/.venv.
The number of examples is bounded so that the run stays well under two minutes on the
tiny bundle; PMG_SCHEMATHESIS_EXAMPLES changes it (1000 gave 1,311 cases in 165 s).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import REPORT, Service

HERE = Path(__file__).resolve().parent
VENV = HERE / ".venv"
SCHEMATHESIS_VERSION = "4.32.5"
EXAMPLES = int(os.environ.get("PMG_SCHEMATHESIS_EXAMPLES", "50"))
TIME_LIMIT = max(150, 3 * EXAMPLES)  # seconds; the run scales with the examples


def schemathesis() -> Path:
    exe = VENV / "bin" / "schemathesis"
    if exe.exists():
        return exe
    py = "python3"
    try:
        subprocess.run([py, "-m", "venv", str(VENV)], check=True, capture_output=True, timeout=120)
        subprocess.run([str(VENV / "bin" / "pip"), "install", "-q", f"schemathesis=={SCHEMATHESIS_VERSION}"],
                       check=True, capture_output=True, timeout=600)
    except (OSError, subprocess.SubprocessError) as e:
        out = getattr(e, "stderr", b"") or b""
        pytest.fail(f"cannot install schemathesis {SCHEMATHESIS_VERSION} into {VENV}: {e}\n{out.decode()[-2000:]}")
    return exe


def test_generated_requests_never_get_a_server_error(tmp_path):
    exe = schemathesis()
    # Requests of up to 400 frames (2 to 3 windows): the long path is exercised, while a
    # generated request at the default limit (2,400 frames x 8 samples) would take most
    # of the time budget by itself.
    with Service("--max-request-frames", "400", log_name="pmg-schemathesis") as svc:
        cmd = [str(exe), "run", f"{svc.base}/openapi.json", "--checks", "not_a_server_error",
               "--max-examples", str(EXAMPLES), "--seed", "1", "--workers", "1", "--request-timeout", "120",
               "--phases", "examples,coverage,fuzzing", "--suppress-health-check", "all",
               "--report", "junit", "--report-dir", str(tmp_path)]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=TIME_LIMIT,
                                  env={**os.environ, "NO_COLOR": "1", "SCHEMATHESIS_HOOKS": ""})
        except subprocess.TimeoutExpired as e:
            pytest.fail(f"schemathesis ran past {TIME_LIMIT} s:\n{(e.stdout or b'')[-3000:]}")
        log_tail = svc.log_tail()
    out = proc.stdout + proc.stderr
    summary = [ln for ln in out.splitlines() if any(w in ln for w in ("passed", "failed", "cases", "operations"))]
    REPORT["schemathesis"] = {"examples_per_operation": EXAMPLES, "exit_code": proc.returncode,
                              "summary": summary[-4:]}
    sys.stdout.write(out[-4000:])
    assert proc.returncode == 0, f"schemathesis found problems (exit {proc.returncode}):\n{out[-6000:]}\n" \
                                 f"server log:\n{log_tail}"
