#!/usr/bin/env python
"""Record the self-check's reference figures (pmg.selfcheck) for the Rust parity test.

On each golden case of the tiny bundle (models/bundles/tiny/golden) that has keyframes:

- the output stages on the case's final features with a trust of 0.4
  (``pmg.output.output(..., trust_weight=0.4)``): the world joints;
- the trust (``pmg.selfcheck.trust_of``) of the case's keyframes when the model's pose at
  each hidden frame t is taken as the golden unlocked joints at t moved by a share
  (:data:`SHARES`) toward those at the mirrored frame n - 1 - t: poses the trust of
  which falls inside (0, 1) rather than at a clipped end (any poses will do: the test is
  of the arithmetic, which the Rust side replays).

Usage (from the repository root; deterministic):

    models/.venv/bin/python models/scripts/record_selfcheck_cases.py \\
        --out server/tests/fixtures/selfcheck_cases.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from pmg import selfcheck  # noqa: E402
from pmg.bundle import load_bundle  # noqa: E402
from pmg.motion import encode_keyframes  # noqa: E402
from pmg.output import output  # noqa: E402

TINY = Path(__file__).resolve().parents[1] / "bundles" / "tiny"
TRUST = 0.4
SHARES = (0.6, 0.85)


def record(bundle_dir: Path = TINY) -> dict:
    b = load_bundle(bundle_dir)
    gdir = bundle_dir / "golden"
    cases = []
    for c in json.loads((gdir / "cases.json").read_text())["cases"]:
        if not c["keyframes"]:
            continue
        f = c["files"]
        kfs = [(k["frame"], np.asarray(k["joints"], np.float32)) for k in c["keyframes"]]
        raw = np.load(gdir / f["features"]).astype(np.float32) * b.std + b.mean
        given = np.load(gdir / f["stage_of_frame"]) == 0
        transform = encode_keyframes(kfs, b.mean, b.std, b.contact_height)[0]
        joints = output(raw, given, transform, contact_height=b.contact_height, trust_weight=TRUST).joints
        n = len(raw)
        unlocked = np.load(gdir / f["joints_unlocked"])
        checks = []
        for share in SHARES:
            predicted = {fr: (unlocked[fr] + share * (unlocked[n - 1 - fr] - unlocked[fr])).astype(np.float32)
                         for fr, _ in selfcheck.hidden_requests(kfs)}
            checks.append({"predicted": [{"frame": int(fr), "joints": p.reshape(-1).astype(float).tolist()}
                                         for fr, p in predicted.items()],
                           "trust": selfcheck.trust_of(n, kfs, predicted)})
        cases.append({"name": c["name"], "joints": joints.reshape(-1).astype(float).tolist(), "checks": checks})
    return {"description": "pmg.selfcheck on the tiny bundle's golden cases (models/scripts/"
                           "record_selfcheck_cases.py): joints at trust_weight, and trust_of.",
            "trust_weight": TRUST, "cases": cases}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, type=Path)
    a = ap.parse_args(argv)
    doc = record()
    a.out.write_text(json.dumps(doc) + "\n", encoding="utf-8")
    trusts = [round(k["trust"], 4) for c in doc["cases"] for k in c["checks"]]
    print(f"{a.out}: {len(doc['cases'])} cases, trusts {trusts}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
