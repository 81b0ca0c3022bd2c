#!/usr/bin/env python
"""Record diffusers UniPCMultistepScheduler traces for the Rust UniPC parity test.

The scheduler is configured exactly as docs/contract.md section 3 (the same
``pmg.sampler.make_scheduler`` the reference sampler uses). For each case (a number of
steps and a sample shape) the script draws a seeded standard-normal x_T, and at every
step a seeded random "model output" (an x0 estimate; the scheduler does not care where it
comes from), and records the timestep, the input sample, the model output and the
``prev_sample`` diffusers returns. The Rust side replays the model outputs through its
own UniPC and compares every ``prev_sample`` within 1e-5.

Usage (from the repository root):

    models/.venv/bin/python models/scripts/record_unipc_traces.py \
        --out server/tests/fixtures/unipc_traces.json

The output is deterministic (fixed seeds, CPU float32).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import diffusers
import torch

from pmg.sampler import SCHEDULER_CONFIG, make_scheduler

# (steps, shape): all the step counts on [4, 3]; two more shapes at 10 steps.
CASES = [
    (1, (4, 3)),
    (2, (4, 3)),
    (3, (4, 3)),
    (5, (4, 3)),
    (10, (4, 3)),
    (50, (4, 3)),
    (10, (2, 5)),
    (20, (1, 7)),
]


def _floats(t: torch.Tensor) -> list:
    """Exact float32 values as JSON numbers (float32 -> float64 is exact)."""
    return t.detach().to(torch.float64).tolist()


def record_case(steps: int, shape: tuple[int, ...], seed: int) -> dict:
    sched = make_scheduler(steps)
    g = torch.Generator().manual_seed(seed)
    sample = torch.randn(shape, generator=g, dtype=torch.float32)
    trace = []
    for t in sched.timesteps:
        x0 = torch.randn(shape, generator=g, dtype=torch.float32)
        prev = sched.step(x0, t, sample).prev_sample
        trace.append(
            {
                "timestep": int(t),
                "sample": _floats(sample),
                "model_output": _floats(x0),
                "prev_sample": _floats(prev),
            }
        )
        sample = prev
    ts = [int(t) for t in sched.timesteps]
    ac = sched.alphas_cumprod
    return {
        "name": f"steps{steps}_" + "x".join(map(str, shape)),
        "steps": steps,
        "shape": list(shape),
        "seed": seed,
        "timesteps": ts,
        "alphas_cumprod": [float(ac[t]) for t in ts],
        "sigmas": _floats(sched.sigmas),
        "trace": trace,
    }


def record(out: Path) -> dict:
    data = {
        "description": (
            "diffusers UniPCMultistepScheduler traces (docs/contract.md section 3). Per case: "
            "timesteps, alphas_cumprod (float32 values of diffusers' table) at those timesteps, "
            "sigmas (float32, final 0 included), and per step the input sample, the model output "
            "(x0, prediction_type 'sample') and the prev_sample step() returns."
        ),
        "generator": "models/scripts/record_unipc_traces.py",
        "diffusers_version": diffusers.__version__,
        "torch_version": torch.__version__.split("+")[0],
        "scheduler_config": dict(SCHEDULER_CONFIG),
        "tolerance": 1e-5,
        "cases": [record_case(s, shp, seed=1000 + i) for i, (s, shp) in enumerate(CASES)],
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(data, indent=1) + "\n", encoding="utf-8")
    return data


def main(argv=None) -> None:
    root = Path(__file__).resolve().parents[2]
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=root / "server/tests/fixtures/unipc_traces.json")
    args = ap.parse_args(argv)
    data = record(args.out)
    n = sum(len(c["trace"]) for c in data["cases"])
    print(f"wrote {args.out} ({len(data['cases'])} cases, {n} steps, {args.out.stat().st_size} bytes)")


if __name__ == "__main__":
    main()
