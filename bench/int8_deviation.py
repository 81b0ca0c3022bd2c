"""How far int8 moves the motion: mean and max joint distance (cm) between the fp32
graphs' motions and those of int8 variants of the FSD and denoiser, same seeds, on a set
of requests (text only, one keyframe, two keyframes), through the Python reference
sampler on ONNX Runtime (pmg.sampler.generate_bundle; the service computes the same).

Variants (dynamic quantization, onnxruntime.quantization.quantize_dynamic, QInt8 weights):
- shipped: the bundle's own *.int8.onnx (per-tensor FSD and denoiser);
- per-channel: FSD and denoiser with per-channel weight scales;
- per-channel, FSD only: the denoiser stays fp32;
- per-channel, the first and last K MatMul/Gemm of the denoiser fp32 (K = 3, 8);
- block-wise: every weight MatMul of the FSD and denoiser as ONNX Runtime's MatMulNBits,
  8-bit symmetric weights in blocks of 32, accuracy level 4 (int8 compute with the
  activations quantized per block of 32 along the inner axis, not per tensor).
And the sampler's own sensitivity: the fp32 denoiser's output multiplied by
(1 + eps N(0, 1)) at every call, eps = 1e-4, 1e-3, 1e-2: how much a relative error of
that size at the denoiser's output moves the motion after 3 stages x 10 steps.

    models/.venv/bin/python bench/int8_deviation.py --bundle models/bundles/default
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import tempfile
from pathlib import Path

import numpy as np
import onnx
import torch
from onnxruntime.quantization import QuantType, quantize_dynamic

from pmg.bundle import load_bundle
from pmg.sampler import OrtRunner, generate_bundle

ROOT = Path(__file__).resolve().parents[1]
SEEDS = 3


def requests() -> list[tuple[str, int, list]]:
    poses = {p["name"]: np.array(p["joints"], np.float32)
             for p in json.loads((ROOT / "server" / "web" / "poses.json").read_text())}
    far = poses["stand"] + np.array([0.0, 0.0, 3.0], np.float32)
    return [("a person walks forward", 120, []), ("a person waves the right hand", 120, []),
            ("a person runs", 120, [(0, poses["stand"])]),
            ("a person walks forward", 120, [(0, poses["walk, left foot forward"]), (119, far)])]


def motions(runner, reqs) -> list[np.ndarray]:
    return [generate_bundle(runner, text, n, kf, stages=3, steps=10, guidance=3.0,
                            generator=torch.Generator().manual_seed(seed)).joints
            for text, n, kf in reqs for seed in range(SEEDS)]


def deviation(a: list, b: list) -> tuple[float, float]:
    d = [np.linalg.norm(x.astype(np.float64) - y, axis=-1) for x, y in zip(a, b)]
    return 100 * float(np.mean([x.mean() for x in d])), 100 * float(max(x.max() for x in d))


def matmuls(path: Path) -> list[str]:
    return [n.name for n in onnx.load(str(path)).graph.node if n.op_type in ("MatMul", "Gemm")]


def variant(src: Path, per_channel: bool, fp32: dict) -> Path:
    """A copy of the bundle whose fsd/denoiser .int8.onnx are re-quantized; ``fp32[g]``:
    None keeps graph g in fp32, a list names the nodes kept in fp32."""
    d = Path(tempfile.mkdtemp(prefix="pmg-int8-")) / "b"
    shutil.copytree(src, d)
    for g in ("fsd", "denoiser"):
        if g in fp32 and fp32[g] is None:
            shutil.copyfile(d / f"{g}.onnx", d / f"{g}.int8.onnx")
            continue
        quantize_dynamic(str(d / f"{g}.onnx"), str(d / f"{g}.int8.onnx"), weight_type=QuantType.QInt8,
                         per_channel=per_channel, nodes_to_exclude=fp32.get(g) or [])
    return d


def blockwise(src: Path) -> Path:
    """A copy of the bundle whose fsd/denoiser .int8.onnx are MatMulNBits (8 bits, block 32)."""
    from onnxruntime.quantization.matmul_nbits_quantizer import MatMulNBitsQuantizer

    d = Path(tempfile.mkdtemp(prefix="pmg-int8-")) / "b"
    shutil.copytree(src, d)
    for g in ("fsd", "denoiser"):
        q = MatMulNBitsQuantizer(onnx.load(str(d / f"{g}.onnx")), bits=8, block_size=32, is_symmetric=True,
                                 accuracy_level=4)
        q.process()
        onnx.save(q.model.model, str(d / f"{g}.int8.onnx"))
    return d


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bundle", required=True, type=Path)
    args = ap.parse_args()
    logging.getLogger().setLevel(logging.ERROR)
    reqs = requests()
    runner = lambda bdir, int8: OrtRunner(load_bundle(bdir, verify_hashes=False),  # noqa: E731
                                          int8=["fsd", "denoiser"] if int8 else False, threads=1)
    base = motions(runner(args.bundle, False), reqs)
    den = matmuls(args.bundle / "denoiser.onnx")
    rows = [("shipped (per-tensor FSD and denoiser)", runner(args.bundle, True))]
    for name, pc, fp32 in [("per-channel FSD and denoiser", True, {}),
                           ("per-channel FSD only (denoiser fp32)", True, {"denoiser": None}),
                           ("per-channel, denoiser's first and last 3 matmuls fp32", True, {"denoiser": den[:3] + den[-3:]}),
                           ("per-channel, denoiser's first and last 8 matmuls fp32", True, {"denoiser": den[:8] + den[-8:]})]:
        rows.append((name, runner(variant(args.bundle, pc, fp32), True)))
    rows.append(("block-wise (MatMulNBits 8-bit, block 32, accuracy level 4)", runner(blockwise(args.bundle), True)))
    print(f"{args.bundle}: {len(reqs)} requests x {SEEDS} seeds, 120 frames, K=3, 10 steps; "
          f"the denoiser has {len(den)} MatMul/Gemm nodes")
    print("| variant | mean joint deviation (cm) | max (cm) |\n|---|---|---|")
    for name, r in rows:
        print("| %s | %.2f | %.2f |" % ((name,) + deviation(motions(r, reqs), base)))
    for eps in (1e-4, 1e-3, 1e-2):
        r = runner(args.bundle, False)
        plain, rng = r.denoiser, np.random.default_rng(0)
        r.denoiser = lambda *a, _f=plain, _e=eps, **k: (lambda y: (y * (1 + _e * rng.standard_normal(y.shape)))
                                                         .astype(y.dtype))(_f(*a, **k))
        print("| fp32, denoiser output x (1 + %.0e N(0,1)) | %.2f | %.2f |" % ((eps,) + deviation(motions(r, reqs), base)))


if __name__ == "__main__":
    main()
