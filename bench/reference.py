#!/usr/bin/env python3
"""The Python baseline of bench/bench.py: pmg.sampler.generate_bundle (ONNX Runtime sessions
+ diffusers UniPC, the research-code-like loop) on one request, timed call by call.

Reads the request (the HTTP JSON body: text, frames, keyframes, stages, steps, guidance,
seed) from a file or stdin, runs `warmup` unmeasured and `reps` measured calls on one
OrtRunner (sessions made once, as the service does at start-up), and prints JSON:
latencies, and the time spent inside InferenceSession.run per call (all three graphs).
Runs in the models/ environment (models/.venv/bin/python).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--bundle", required=True)
    ap.add_argument("--request", required=True, help="request JSON file, or - for stdin")
    ap.add_argument("--threads", type=int, required=True, help="ORT intra-op threads (inter-op 1)")
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    args = ap.parse_args(argv)

    import onnxruntime
    import torch

    from pmg.sampler import OrtRunner, generate_bundle

    # torch runs the scheduler arithmetic; give it the same threads as ORT.
    torch.set_num_threads(args.threads)
    req = json.load(sys.stdin if args.request == "-" else open(args.request))
    runner = OrtRunner(args.bundle, threads=args.threads)
    for k, v in runner.bundle.manifest["defaults"].items():  # what the service would use
        req.setdefault(k, v)

    ort_s = defaultdict(float)
    calls = defaultdict(int)
    run = runner._run

    def timed(graph, feeds):
        t0 = time.perf_counter()
        out = run(graph, feeds)
        ort_s[graph] += time.perf_counter() - t0
        calls[graph] += 1
        return out

    runner._run = timed

    def one(i: int) -> float:
        gen = torch.Generator().manual_seed(int(req.get("seed", 0)) + i)
        t0 = time.perf_counter()
        res = generate_bundle(runner, req["text"], int(req["frames"]), req.get("keyframes") or [],
                              stages=int(req["stages"]), steps=int(req["steps"]),
                              guidance=float(req["guidance"]), generator=gen)
        ms = (time.perf_counter() - t0) * 1e3
        assert res.joints.shape == (int(req["frames"]), 22, 3) and np.isfinite(res.joints).all()
        return ms

    for i in range(args.warmup):
        one(i)
    ort_s.clear()
    calls.clear()
    lat = [one(args.warmup + i) for i in range(args.reps)]
    total_ort = sum(ort_s.values())
    out = {
        "reps": args.reps,
        "onnxruntime": onnxruntime.__version__,
        "torch_threads": torch.get_num_threads(),
        "latencies_ms": lat,
        "latency_ms": {"p50": float(np.percentile(lat, 50)), "mean": float(np.mean(lat)),
                       "min": float(np.min(lat)), "p95": float(np.percentile(lat, 95))},
        "ort_ms_per_request": total_ort * 1e3 / args.reps,
        "ort_ms_per_graph": {g: s * 1e3 / args.reps for g, s in ort_s.items()},
        "ort_calls_per_request": {g: n / args.reps for g, n in calls.items()},
        "ort_share": total_ort * 1e3 / sum(lat),
    }
    json.dump(out, sys.stdout)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
