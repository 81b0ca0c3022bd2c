"""Where the project's shared data folder is, for the tests that read real data (the
golden HumanML3D clip, the Bandai Namco mocap). The tests that need it skip when it is
absent.

The folder is the repository's sibling ``../shared``. A clone made elsewhere on the same
machine (CI clones into a temporary directory) has no such sibling, so the machine's
``/work/shared`` is tried next; ``PMG_SHARED_DIR`` overrides both."""

from __future__ import annotations

import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def _find() -> Path:
    env = os.environ.get("PMG_SHARED_DIR")
    if env:
        return Path(env)
    for p in (REPO.parent / "shared", Path("/work/shared")):
        if p.is_dir():
            return p
    return REPO.parent / "shared"  # absent: the tests that need it skip and name this path


SHARED = _find()
