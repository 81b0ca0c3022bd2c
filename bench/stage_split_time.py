"""One denoiser call, unsplit against the stage graphs' step (prepare done beforehand), at
the shapes of a 196-frame, 1-keyframe, K = 3 request: ONNX Runtime, one intra-op thread,
random weights of the given size (docs/performance.md, "The stage graphs").

    models/.venv/bin/python bench/stage_split_time.py 512 4 2048 8   # d_model, layers, ffn, heads (paper size)
    models/.venv/bin/python bench/stage_split_time.py 128 2 512 4    # the default model's size
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch

from pmg.export import DenoiserGraph, StepGraph, export_graph
from pmg.model import ModelConfig, PMGModel

# (B, G, C, L): CFG rows, a stage's targets, its obtained frames in stages 1 / 2 / 3, tokens
SHAPES = [(2, 120, 1, 12), (2, 66, 1, 12), (2, 66, 66, 12), (2, 66, 131, 12)]


def feeds(model: PMGModel, rng, B, G, C, L) -> tuple[dict, dict]:
    """Inputs of the unsplit denoiser and of step (with prepare's outputs) for one call."""
    d = model.config.d_model
    den = {"x": rng.standard_normal((B, G, 267)).astype(np.float32), "x_pos": np.tile(np.arange(G), (B, 1)),
           "x_valid": np.ones((B, G), bool), "t": np.full(B, 500), "cond": rng.standard_normal((B, C, 267)).astype(np.float32),
           "cond_pos": np.tile(np.arange(C), (B, 1)), "cond_kind": np.ones((B, C), np.int64),
           "semantics": rng.standard_normal((B, L, d)).astype(np.float32), "text_valid": np.ones((B, L), bool)}
    with torch.no_grad():
        frame_kv, text_kv = model.prepare(*(torch.from_numpy(den[k]) for k in ("cond", "cond_pos", "cond_kind", "semantics")))
    step = {k: den[k] for k in ("x", "x_pos", "x_valid", "t", "cond_kind", "text_valid")}
    step.update(frame_kv=frame_kv.numpy(), text_kv=text_kv.numpy())
    return den, step


def best_ms(session, inputs, calls: int = 10, rounds: int = 3) -> float:
    session.run(None, inputs)
    best = float("inf")
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(calls):
            session.run(None, inputs)
        best = min(best, (time.perf_counter() - t0) / calls)
    return best * 1e3


def main() -> None:
    d, layers, ffn, heads = (int(a) for a in sys.argv[1:5])
    torch.manual_seed(0)
    model = PMGModel(ModelConfig(d_model=d, fsd_layers=layers, tgb_layers=layers, heads=heads, ffn=ffn)).eval()
    rng = np.random.default_rng(0)
    tmp = Path(tempfile.mkdtemp(prefix="pmg-split-"))
    den, step = feeds(model, rng, 2, 7, 5, 4)
    export_graph("denoiser", DenoiserGraph(model), den, tmp / "denoiser.onnx", 32)
    export_graph("step", StepGraph(model), step, tmp / "step.onnx", 32)
    opts = ort.SessionOptions()
    opts.intra_op_num_threads, opts.inter_op_num_threads = 1, 1
    whole = ort.InferenceSession(str(tmp / "denoiser.onnx"), opts)
    split = ort.InferenceSession(str(tmp / "step.onnx"), opts)
    for B, G, C, L in SHAPES:
        den, step = feeds(model, rng, B, G, C, L)
        a, b = best_ms(whole, den), best_ms(split, step)
        print(f"B {B} G {G} C {C} L {L}: denoiser {a:.2f} ms, step {b:.2f} ms, {a / b:.3f}x")


if __name__ == "__main__":
    main()
