"""Joint positions of exported files as Blender evaluates them (for the tests).

``blender_joints(path)`` imports a ``.bvh`` / ``.glb`` / ``.gltf`` file in headless
Blender (tests/blender/joints_from_file.py) and returns its joints [N, 22, 3] in pmg's
order and axes (+Y up, metres), so that a test compares them with the service's joints.
``blender_joints_many`` does several files in one Blender process (its start-up is about
2 s). Blender is the Debian package ``blender`` (3.4.1); ``PMG_BLENDER`` names another
binary.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from pmg.bvh_writer import BVH_NAMES

SCRIPT = Path(__file__).resolve().parent / "blender" / "joints_from_file.py"
#: Seconds one Blender call may take (start-up about 2 s, a 60-frame BVH well under 1 s).
TIMEOUT_S = 300.0


def blender_binary() -> str | None:
    """The Blender executable: ``$PMG_BLENDER`` or ``blender`` on PATH (None if neither)."""
    b = os.environ.get("PMG_BLENDER")
    if b:
        return b if Path(b).is_file() and os.access(b, os.X_OK) else None
    return shutil.which("blender")


def have_blender() -> bool:
    return blender_binary() is not None


def _tail(text: str, n: int = 40) -> str:
    return "\n".join(text.splitlines()[-n:])


def run_blender(script: str | Path, args: list[str], timeout: float = TIMEOUT_S) -> subprocess.CompletedProcess:
    """``blender -b --factory-startup --python SCRIPT -- ARGS``; fails (RuntimeError, with the
    tails of Blender's stdout and stderr) on a timeout or a non-zero exit."""
    blender = blender_binary()
    if blender is None:
        raise RuntimeError("Blender not found: install the Debian package `blender` or set PMG_BLENDER")
    cmd = [blender, "-b", "--factory-startup", "--python-exit-code", "1", "--python", str(script), "--", *map(str, args)]
    # Blender ignores PYTHON* variables without --python-use-system-env; drop them anyway
    # so that a virtual environment's packages can never shadow Blender's own.
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    with tempfile.TemporaryDirectory(prefix="pmg-blender-cwd-") as cwd:
        try:
            r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env, cwd=cwd)
        except subprocess.TimeoutExpired as e:
            out = e.stdout.decode() if isinstance(e.stdout, bytes) else (e.stdout or "")
            err = e.stderr.decode() if isinstance(e.stderr, bytes) else (e.stderr or "")
            raise RuntimeError(f"Blender timed out after {timeout} s: {' '.join(cmd)}\n"
                               f"--- stdout tail\n{_tail(out)}\n--- stderr tail\n{_tail(err)}") from None
    if r.returncode != 0:
        raise RuntimeError(f"Blender failed (exit {r.returncode}): {' '.join(cmd)}\n"
                           f"--- stdout tail\n{_tail(r.stdout)}\n--- stderr tail\n{_tail(r.stderr)}")
    return r


def blender_evaluate_many(paths: list[str | Path], timeout: float = TIMEOUT_S) -> list[dict]:
    """The raw JSON of joints_from_file.py for each file (one Blender process)."""
    paths = [Path(p).resolve() for p in paths]
    with tempfile.TemporaryDirectory(prefix="pmg-blender-") as tmp:
        outs = [Path(tmp) / f"{i}.json" for i in range(len(paths))]
        args: list[str] = []
        for p, o in zip(paths, outs):
            args += [str(p), str(o)]
        r = run_blender(SCRIPT, args, timeout)
        missing = [str(o) for o in outs if not o.exists()]
        if missing:
            raise RuntimeError(f"Blender exited 0 but wrote no {missing}\n--- stdout tail\n{_tail(r.stdout)}"
                               f"\n--- stderr tail\n{_tail(r.stderr)}")
        return [json.loads(o.read_text()) for o in outs]


def to_pmg_order(result: dict) -> np.ndarray:
    """Positions [N, 22, 3] of one joints_from_file.py result, in pmg joint order."""
    names = result["names"]
    missing = [n for n in BVH_NAMES if n not in names]
    if missing:
        raise RuntimeError(f"{result.get('source')}: Blender has no bones {missing} (it has {names})")
    pos = np.asarray(result["positions"], np.float64).reshape(result["frames"], len(names), 3)
    return pos[:, [names.index(n) for n in BVH_NAMES]]


def blender_joints_many(paths: list[str | Path], timeout: float = TIMEOUT_S) -> list[np.ndarray]:
    """Joints [N, 22, 3] (pmg order, +Y up, metres) of each file, one Blender process."""
    return [to_pmg_order(r) for r in blender_evaluate_many(paths, timeout)]


def blender_joints(path: str | Path, timeout: float = TIMEOUT_S) -> np.ndarray:
    """Joints [N, 22, 3] (pmg order, +Y up, metres) of one file as Blender evaluates it."""
    return blender_joints_many([path], timeout)[0]


__all__ = ["blender_binary", "have_blender", "run_blender", "blender_evaluate_many", "blender_joints_many", "blender_joints",
           "to_pmg_order", "SCRIPT"]
