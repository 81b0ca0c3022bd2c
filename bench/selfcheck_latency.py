"""Latency of the self-check against the same requests without it, in one run, against a
running service (`PMG_PORT=18080 bash scripts/serve.sh`, the default bundle):

    python3 bench/selfcheck_latency.py [--url http://localhost:18080] [--repeats 8]

120-frame requests with loadtest/request.json's two poses as 2 and 4 keyframes (frames 0
and 119; 0, 40, 80 and 119), `self_check` false and true, seeds 0..repeats-1 one after
another; prints the median wall time of each and the ratio checked / unchecked, and the
trusts. Standard library only.
"""

import argparse
import json
import statistics
import time
import urllib.request
from pathlib import Path

POSES = json.loads((Path(__file__).resolve().parents[1] / "loadtest" / "request.json").read_text())


def body(n_keyframes: int, check: bool, seed: int) -> dict:
    frames = [0, 40, 80, 119] if n_keyframes == 4 else [0, 119]
    poses = [k["joints"] for k in POSES["keyframes"]]
    return {"text": POSES["text"], "frames": 120, "seed": seed, "self_check": check,
            "keyframes": [{"frame": f, "joints": poses[i % len(poses)]} for i, f in enumerate(frames)]}


def call(url: str, b: dict) -> tuple[float, float]:
    t0 = time.perf_counter()
    req = urllib.request.Request(f"{url}/v1/generate", json.dumps(b).encode(), {"content-type": "application/json"})
    with urllib.request.urlopen(req) as r:
        out = json.loads(r.read())
    return time.perf_counter() - t0, out["samples"][0]["trust"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", default="http://localhost:18080")
    ap.add_argument("--repeats", type=int, default=8)
    a = ap.parse_args()
    for n in (2, 4):
        med = {}
        for check in (False, True):
            runs = [call(a.url, body(n, check, s)) for s in range(a.repeats)]
            med[check] = statistics.median(t for t, _ in runs)
            print(f"{n} keyframes, self_check {str(check).lower()}: median {1000 * med[check]:.0f} ms, "
                  f"trusts {[round(w, 2) for _, w in runs]}")
        print(f"{n} keyframes: checked / unchecked {med[True] / med[False]:.2f}")


if __name__ == "__main__":
    main()
