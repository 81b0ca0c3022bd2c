"""Export a trained checkpoint as a model bundle (docs/contract.md sections 4-5, docs/bundle.md).

    pmg-export --checkpoint RUN/checkpoint.pt --out DIR [--clip-checkpoint PATH] [--int8]

Writes into DIR: text_encoder.onnx, fsd.onnx, denoiser.onnx (torch.onnx dynamo exporter,
opset 18, every batch and length axis dynamic), prepare.onnx and step.onnx (the denoiser
split at the stage boundary; not for residual-over-interpolation models), tokenizer.json (truncation and padding
off), golden/ (six reference cases of the Python sampler) and manifest.json (sha256 of
every file, training provenance). Optionally *.int8.onnx (dynamic int8 quantization),
each measured against fp32.

Export checks, all fatal (ExportCheckError): every graph's ONNX Runtime output matches
PyTorch within 1e-4 max abs on padded batches (B >= 3, rows of different lengths), each
row of a padded batch matches that row run alone, step(prepare(...)) matches the unsplit
denoiser within 1e-5, the ONNX Runtime sampler reproduces
every golden case of the PyTorch sampler, and the written bundle loads.

The bundle is built in a temporary directory next to DIR and moved into place only when
every check passed. Given the same checkpoint the export is deterministic.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import logging
import math
import shutil
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from pmg.bundle import GRAPHS, STAGE_GRAPHS, load_bundle, sha256_file, write_manifest
from pmg.model import PMGModel, load_checkpoint
from pmg.partition import stage_of_frames
from pmg.motion import DEFAULT_CONTACT_HEIGHT, FPS, NUM_JOINTS, PMG_DIM
from pmg.text import TextEncoder, load_text_encoder

__all__ = ["ExportCheckError", "export_bundle", "export_graph", "export_graphs", "check_parity", "write_golden", "main",
           "PARITY_TOL", "GOLDEN_CASES"]

OPSET = 18
PARITY_TOL = 1e-4  # ONNX Runtime vs PyTorch, max abs, per graph
GOLDEN_TOL = 1e-4  # ONNX Runtime sampler vs PyTorch sampler on the golden cases
STAGE_TOL = 1e-5  # step(prepare(...)) vs the unsplit denoiser, both ONNX Runtime, max abs
PAPER_GUIDANCE = 3.0  # the paper's guidance scale: the golden fixtures' and a bundle's default unless told

INPUTS = {
    "text_encoder": ["input_ids", "attention_mask"],
    "fsd": ["text", "text_valid", "cond", "cond_pos", "cond_kind"],
    "denoiser": ["x", "x_pos", "x_valid", "t", "cond", "cond_pos", "cond_kind", "semantics", "text_valid"],
    "prepare": ["cond", "cond_pos", "cond_kind", "semantics"],
    "step": ["x", "x_pos", "x_valid", "t", "cond_kind", "frame_kv", "text_kv", "text_valid"],
}
OUTPUTS = {"text_encoder": ["token_features"], "fsd": ["semantics"], "denoiser": ["x0"],
           "prepare": ["frame_kv", "text_kv"], "step": ["x0"]}
# dynamic axes of every input (contract section 4)
AXES = {
    "input_ids": ("B", "L"), "attention_mask": ("B", "L"),
    "text": ("B", "L"), "text_valid": ("B", "L"),
    "cond": ("B", "C"), "cond_pos": ("B", "C"), "cond_kind": ("B", "C"),
    "x": ("B", "G"), "x_pos": ("B", "G"), "x_valid": ("B", "G"), "t": ("B",),
    "semantics": ("B", "L"),
    "frame_kv": ("B", "C"), "text_kv": ("B", "L"),
}

# Six golden cases (contract section 5): 0, 1 and 3 given frames, each with K = 1 and 3.
GOLDEN_CASES = [
    {"name": "kf0_k1", "text": "a person walks forward", "frames": 24, "keyframes": [], "stages": 1},
    {"name": "kf0_k3", "text": "someone jumps up and down twice", "frames": 24, "keyframes": [], "stages": 3},
    {"name": "kf1_k1", "text": "a man turns around and waves his right hand", "frames": 32,
     "keyframes": [20], "stages": 1},
    {"name": "kf1_k3", "text": "a person walks forward", "frames": 32, "keyframes": [20], "stages": 3},
    # the travel ratio scales the steps between frames 26 and 32 and after 32, where the
    # span's pace lowers it (pmg.decode.travel_ratio, beyond_ratio)
    {"name": "kf3_k1", "text": "a woman runs in a circle then stops", "frames": 48,
     "keyframes": [4, 26, 32], "stages": 1},
    # two consecutive keyframes: their velocity carries into the generated frames
    # (pmg.decode.carry_velocity, anchor_poses)
    {"name": "kf3_k3", "text": "the person kicks with the left leg, then sits down", "frames": 48,
     "keyframes": [0, 21, 22], "stages": 3},
]
# The world transform applied to the dataset clip the golden keyframes come from, so the
# canonicalization (yaw + XZ shift) is exercised: p_world = p @ R_y(yaw) + shift.
GOLDEN_WORLD_YAW = 0.7
GOLDEN_WORLD_SHIFT = (1.5, 0.0, -2.0)


class ExportCheckError(RuntimeError):
    """An export check failed: the bundle was not written."""


# --------------------------------------------------------------------------------------------
# graphs
# --------------------------------------------------------------------------------------------


class TextEncoderGraph(nn.Module):
    def __init__(self, enc: TextEncoder):
        super().__init__()
        self.enc = enc

    def forward(self, input_ids, attention_mask):
        return self.enc(input_ids, attention_mask)


class FsdGraph(nn.Module):
    def __init__(self, model: PMGModel):
        super().__init__()
        self.model = model

    def forward(self, text, text_valid, cond, cond_pos, cond_kind):
        return self.model.semantics(text, text_valid, cond, cond_pos, cond_kind)


class DenoiserGraph(nn.Module):
    def __init__(self, model: PMGModel):
        super().__init__()
        self.model = model

    def forward(self, x, x_pos, x_valid, t, cond, cond_pos, cond_kind, semantics, text_valid):
        return self.model.denoise(x, x_pos, x_valid, t, cond, cond_pos, cond_kind, semantics, text_valid)


class PrepareGraph(nn.Module):
    def __init__(self, model: PMGModel):
        super().__init__()
        self.model = model

    def forward(self, cond, cond_pos, cond_kind, semantics):
        return self.model.prepare(cond, cond_pos, cond_kind, semantics)


class StepGraph(nn.Module):
    def __init__(self, model: PMGModel):
        super().__init__()
        self.model = model

    def forward(self, x, x_pos, x_valid, t, cond_kind, frame_kv, text_kv, text_valid):
        return self.model.step(x, x_pos, x_valid, t, cond_kind, frame_kv, text_kv, text_valid)


def has_stage_graphs(model: PMGModel) -> bool:
    """The split needs every denoiser input but x_pos to stay fixed within a stage; the
    residual-over-interpolation base reads cond at x_pos, so those models export unsplit."""
    return not model.config.residual_lerp


def _rows(lengths, width):
    return np.arange(width)[None, :] < np.asarray(lengths)[:, None]


def example_inputs(model: PMGModel, enc: TextEncoder, seed: int = 0, batch: str = "export") -> dict:
    """Deterministic padded inputs for every graph (numpy, contract dtypes).

    Rows have different lengths (B = 4): text of 1..all tokens, cond rows with the kind-3
    slot, given (1) and earlier (2) frames and padding (0), target rows of 1..G slots."""
    rng = np.random.default_rng(seed)
    c = model.config
    max_pos = c.max_position
    texts = ["a person walks forward and then turns left", "jumps", "", "someone runs in a circle"]
    if batch == "export":  # distinct example sizes so no axis is specialized or tied
        texts = texts[:3]
    ids, mask = (a.numpy() for a in enc.tokenize(texts))
    B, L = ids.shape
    with torch.no_grad():
        feats = enc(torch.from_numpy(ids), torch.from_numpy(mask)).numpy()
    text_valid = mask != 0

    c_len = [1, 5, 3, 2][:B]
    C = max(c_len) + 1  # one extra padding slot everywhere
    cond = rng.standard_normal((B, C, PMG_DIM)).astype(np.float32)
    cond_pos = np.sort(rng.integers(0, max_pos, size=(B, C)), axis=1).astype(np.int64)
    cond_kind = rng.integers(1, 3, size=(B, C)).astype(np.int64)
    cv = _rows(c_len, C)
    cond_kind[0, 0] = 3
    cond[0, 0] = 0.0
    cond_pos[0, 0] = 0
    cond = np.where(cv[..., None], cond, 0.0).astype(np.float32)
    cond_pos = np.where(cv, cond_pos, 0)
    cond_kind = np.where(cv, cond_kind, 0)

    g_len = [6, 1, 4, 9][:B]
    G = max(g_len) + 1
    x = rng.standard_normal((B, G, PMG_DIM)).astype(np.float32)
    x_pos = np.sort(rng.integers(0, max_pos, size=(B, G)), axis=1).astype(np.int64)
    x_valid = _rows(g_len, G)
    x = np.where(x_valid[..., None], x, 0.0).astype(np.float32)
    x_pos = np.where(x_valid, x_pos, 0)
    t = np.array([999, 500, 1, 250][:B], dtype=np.int64)

    with torch.no_grad():
        sem = model.semantics(*(torch.from_numpy(a) for a in (feats, text_valid, cond, cond_pos, cond_kind))).numpy()
        frame_kv, text_kv = (a.numpy() for a in model.prepare(
            *(torch.from_numpy(a) for a in (cond, cond_pos, cond_kind, sem))))
    return {
        "text_encoder": {"input_ids": ids, "attention_mask": mask},
        "fsd": {"text": feats, "text_valid": text_valid, "cond": cond, "cond_pos": cond_pos, "cond_kind": cond_kind},
        "denoiser": {"x": x, "x_pos": x_pos, "x_valid": x_valid, "t": t, "cond": cond, "cond_pos": cond_pos,
                     "cond_kind": cond_kind, "semantics": sem, "text_valid": text_valid},
        "prepare": {"cond": cond, "cond_pos": cond_pos, "cond_kind": cond_kind, "semantics": sem},
        "step": {"x": x, "x_pos": x_pos, "x_valid": x_valid, "t": t, "cond_kind": cond_kind,
                 "frame_kv": frame_kv, "text_kv": text_kv, "text_valid": text_valid},
        "lengths": {"L": mask.sum(1), "C": np.asarray(c_len), "G": np.asarray(g_len)},
    }


def _graph_modules(model: PMGModel, enc: TextEncoder) -> dict:
    mods = {"text_encoder": TextEncoderGraph(enc).eval(), "fsd": FsdGraph(model).eval(),
            "denoiser": DenoiserGraph(model).eval()}
    if has_stage_graphs(model):
        mods.update(prepare=PrepareGraph(model).eval(), step=StepGraph(model).eval())
    return mods


def _torch_run(module: nn.Module, feeds: dict, names: list[str]) -> list[np.ndarray]:
    """Every output of the module, in contract order."""
    with torch.no_grad():
        out = module(*(torch.from_numpy(np.ascontiguousarray(feeds[n])) for n in names))
    return [o.float().numpy() for o in (out if isinstance(out, tuple) else (out,))]


def _dims(max_tokens: int) -> dict:
    return {
        "B": torch.export.Dim("B", min=1, max=4096),
        "L": torch.export.Dim("L", min=1, max=max(2, int(max_tokens))),
        "C": torch.export.Dim("C", min=1, max=4096),
        "G": torch.export.Dim("G", min=1, max=4096),
    }


def export_graph(graph: str, module: nn.Module, example, path: Path, max_tokens: int) -> Path:
    """Export one graph (inputs in contract order: a tuple, or a dict by name) to path, with
    every batch/length axis dynamic; strips debug metadata and checks the signature."""
    names = INPUTS[graph]
    if isinstance(example, dict):
        example = [example[n] for n in names]
    args = tuple(a if isinstance(a, torch.Tensor) else torch.from_numpy(np.ascontiguousarray(a)) for a in example)
    dims = _dims(max_tokens)
    shapes = tuple({i: dims[a] for i, a in enumerate(AXES[n])} for n in names)
    path = Path(path)
    noisy = logging.getLogger("torch.onnx")
    level = noisy.level
    noisy.setLevel(logging.ERROR)  # "torchvision is not installed" notices
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            torch.onnx.export(
                module.eval(), args, str(path), dynamo=True, input_names=names, output_names=OUTPUTS[graph],
                dynamic_shapes=shapes, opset_version=OPSET, external_data=False, verbose=False,
                report=False, optimize=True,
            )
    finally:
        noisy.setLevel(level)
    strip_debug_metadata(path)
    _check_signature(path, graph)
    return path


def export_graphs(model: PMGModel, enc: TextEncoder, out: Path) -> dict:
    """Export the three graphs (and the stage graphs where the model has them) into out/;
    returns {graph: Path}."""
    mods = _graph_modules(model, enc)
    ex = example_inputs(model, enc, batch="export")
    return {g: export_graph(g, m, ex[g], Path(out) / f"{g}.onnx", enc.max_tokens) for g, m in mods.items()}


def strip_debug_metadata(path: Path) -> None:
    """Drop the exporter's per-node debug metadata (Python stack traces with absolute
    paths and line numbers, FX node text) and doc strings, so the bytes of a graph depend
    only on the weights and the computation, not on where the source tree lives."""
    import onnx

    m = onnx.load(str(path), load_external_data=False)

    def clean_graph(g):
        for coll in (g.node, g.input, g.output, g.value_info, g.initializer):
            for item in coll:
                if hasattr(item, "metadata_props"):
                    del item.metadata_props[:]
                if hasattr(item, "doc_string"):
                    item.doc_string = ""
        for n in g.node:
            for a in n.attribute:
                if a.HasField("g"):
                    clean_graph(a.g)
                for sub in a.graphs:
                    clean_graph(sub)
        if hasattr(g, "metadata_props"):
            del g.metadata_props[:]
        g.doc_string = ""

    clean_graph(m.graph)
    for f in m.functions:
        for n in f.node:
            if hasattr(n, "metadata_props"):
                del n.metadata_props[:]
            n.doc_string = ""
        if hasattr(f, "metadata_props"):
            del f.metadata_props[:]
    m.doc_string = ""
    onnx.save(m, str(path))


_ONNX_TYPES = {1: "f32", 7: "i64", 9: "bool"}
_WANT_TYPES = {
    "input_ids": "i64", "attention_mask": "i64", "token_features": "f32", "text": "f32", "text_valid": "bool",
    "cond": "f32", "cond_pos": "i64", "cond_kind": "i64", "semantics": "f32", "x": "f32", "x_pos": "i64",
    "x_valid": "bool", "t": "i64", "x0": "f32", "frame_kv": "f32", "text_kv": "f32",
}
_OUT_AXES = {"token_features": ("B", "L"), "semantics": ("B", "L"), "x0": ("B", "G"),
             "frame_kv": ("B", "C"), "text_kv": ("B", "L")}


def _check_signature(path: Path, graph: str) -> None:
    """Names, dtypes and symbolic axes exactly as contract section 4."""
    import onnx

    m = onnx.load(str(path), load_external_data=False)
    ins = [i.name for i in m.graph.input]
    outs = [o.name for o in m.graph.output]
    if ins != INPUTS[graph] or outs != OUTPUTS[graph]:
        raise ExportCheckError(f"{path.name}: inputs {ins} / outputs {outs}, expected {INPUTS[graph]} / {OUTPUTS[graph]}")
    for v in list(m.graph.input) + list(m.graph.output):
        tt = v.type.tensor_type
        if _ONNX_TYPES.get(tt.elem_type) != _WANT_TYPES[v.name]:
            raise ExportCheckError(f"{path.name}: {v.name} has ONNX elem type {tt.elem_type}, expected {_WANT_TYPES[v.name]}")
        axes = AXES.get(v.name) or _OUT_AXES[v.name]
        got = [d.dim_param or d.dim_value for d in tt.shape.dim]
        for i, a in enumerate(axes):
            if got[i] != a:
                raise ExportCheckError(f"{path.name}: {v.name} axis {i} is {got[i]!r}, expected dynamic {a!r}")


# --------------------------------------------------------------------------------------------
# checks
# --------------------------------------------------------------------------------------------


def _session(path: Path):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.log_severity_level = 3
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def _valid_region(output: str, ex: dict, b: int) -> tuple:
    """Index of row b's real positions in a graph output (by the output's name)."""
    axis = _OUT_AXES[output][1]
    return (b, slice(0, int(ex["lengths"][axis][b])))


def _row_feeds(graph: str, ex: dict, b: int) -> dict:
    """Row b of the padded batch alone, trimmed to its own lengths."""
    lens = ex["lengths"]
    L, C, G = int(lens["L"][b]), int(lens["C"][b]), int(lens["G"][b])
    cut = {"L": L, "C": C, "G": G}
    out = {}
    for n, v in ex[graph].items():
        axes = AXES[n]
        idx = [slice(b, b + 1)] + [slice(0, cut[a]) for a in axes[1:]]
        out[n] = np.ascontiguousarray(v[tuple(idx)])
    return out


def check_parity(model: PMGModel, enc: TextEncoder, paths: dict, tol: float = PARITY_TOL) -> dict:
    """ORT vs PyTorch on padded batches (B = 4) and per row alone, for every graph in
    `paths`; with the stage graphs, also step(prepare(...)) vs the unsplit denoiser (both
    ORT, within STAGE_TOL). Raises on failure. Returns {graph: {"max_abs": ...,
    "row_max_abs": ..., "batch": B}} (the stage graphs' also "vs_denoiser")."""
    mods = _graph_modules(model, enc)
    ex = example_inputs(model, enc, seed=1, batch="check")
    report, got_all = {}, {}
    for g in paths:
        sess = _session(paths[g])
        feeds = ex[g]
        refs = _torch_run(mods[g], feeds, INPUTS[g])
        gots = got_all[g] = sess.run(None, feeds)
        err = row_err = 0.0
        for name, ref, got in zip(OUTPUTS[g], refs, gots):
            if got.shape != ref.shape or not np.isfinite(got).all():
                raise ExportCheckError(f"{g}.onnx: {name} shape {got.shape} (torch {ref.shape}) or non-finite values")
            err = max(err, float(np.abs(got - ref).max()))
        for b in range(refs[0].shape[0]):
            solos = sess.run(None, _row_feeds(g, ex, b))
            for name, solo, got in zip(OUTPUTS[g], solos, gots):
                reg = _valid_region(name, ex, b)
                row_err = max(row_err, float(np.abs(solo[0] - got[reg]).max()))
        report[g] = {"max_abs": err, "row_max_abs": row_err, "batch": int(refs[0].shape[0])}
        if not err <= tol:
            raise ExportCheckError(f"{g}.onnx: ONNX Runtime differs from PyTorch by {err:.3g} max abs (> {tol})")
        if not row_err <= tol:
            raise ExportCheckError(f"{g}.onnx: a row of a padded batch differs from that row alone by {row_err:.3g}")
    if all(g in paths for g in STAGE_GRAPHS):
        frame_kv, text_kv = got_all["prepare"]
        feeds = dict(ex["step"], frame_kv=frame_kv, text_kv=text_kv)
        split = _session(paths["step"]).run(None, feeds)[0]
        whole = got_all["denoiser"][0]
        valid = ex["denoiser"]["x_valid"]
        gap = float(np.abs(split - whole)[valid].max())
        report["step"]["vs_denoiser"] = gap
        if not gap <= STAGE_TOL:
            raise ExportCheckError(f"step(prepare(...)) differs from denoiser.onnx by {gap:.3g} max abs (> {STAGE_TOL})")
    return report


# Per-channel weight scales for the text encoder: on MiniLM per-tensor int8 gave cosine
# 0.956 vs fp32, per-channel 0.990. The FSD and denoiser were as good per-tensor (0.9998,
# 0.9999 on a paper-size model) and the denoiser a little faster.
INT8_PER_CHANNEL = {"text_encoder": True, "fsd": False, "denoiser": False}


def quantize_int8(paths: dict, out: Path, model: PMGModel, enc: TextEncoder) -> dict:
    """Dynamic int8 variants; returns {graph: {"file", "max_abs", "cosine"}} vs fp32 ORT."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    ex = example_inputs(model, enc, seed=2, batch="check")
    res = {}
    for g in GRAPHS:
        dst = out / f"{g}.int8.onnx"
        root = logging.getLogger()
        level = root.level
        root.setLevel(logging.ERROR)  # quantize_dynamic's advice to pre-process
        try:
            quantize_dynamic(str(paths[g]), str(dst), weight_type=QuantType.QInt8, per_channel=INT8_PER_CHANNEL[g])
        finally:
            root.setLevel(level)
        a = _session(paths[g]).run(None, ex[g])[0]
        b = _session(dst).run(None, ex[g])[0]
        sel = np.ones(a.shape[:2], bool)
        for r in range(a.shape[0]):
            reg = _valid_region(OUTPUTS[g][0], ex, r)
            sel[r] = False
            sel[reg] = True
        va, vb = a[sel].reshape(-1).astype(np.float64), b[sel].reshape(-1).astype(np.float64)
        cos = float(va @ vb / max(np.linalg.norm(va) * np.linalg.norm(vb), 1e-30))
        res[g] = {"file": dst.name, "max_abs": float(np.abs(va - vb).max()), "cosine": cos,
                  "per_channel": INT8_PER_CHANNEL[g]}
    return res


# --------------------------------------------------------------------------------------------
# golden fixtures
# --------------------------------------------------------------------------------------------


def _rot_y(phi: float) -> np.ndarray:
    c, s = np.cos(phi), np.sin(phi)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def golden_clip(n_frames: int, seed: int = 7) -> np.ndarray:
    """World-space joints [T >= n_frames, 22, 3] (float32): a synthetic dataset clip
    (pmg.data.write_synthetic_dataset) moved by a fixed yaw and XZ shift."""
    from pmg import data as pdata

    with tempfile.TemporaryDirectory() as tmp:
        m = max(48, int(n_frames))
        pdata.write_synthetic_dataset(tmp, n_clips=3, seed=seed, min_frames=m, max_frames=min(m + 16, 199))
        joints = None
        for f in sorted(Path(tmp).glob("**/new_joints/*.npy")):  # HumanML3D layout
            clip = np.load(f)
            if clip.shape[0] >= n_frames:
                joints = clip[:n_frames]
                break
    if joints is None:
        raise ExportCheckError(f"no synthetic clip with >= {n_frames} frames for the golden keyframes")
    j = np.asarray(joints, np.float64) @ _rot_y(GOLDEN_WORLD_YAW) + np.asarray(GOLDEN_WORLD_SHIFT)
    return j.astype(np.float32)


def _save(path: Path, arr: np.ndarray, dtype) -> str:
    a = np.ascontiguousarray(np.asarray(arr, dtype=np.dtype(dtype).newbyteorder("<")))
    with open(path, "wb") as f:
        np.lib.format.write_array(f, a, version=(1, 0), allow_pickle=False)
    return path.name


def golden_cases(min_frames: int, max_frames: int) -> list[dict]:
    out = []
    for c in GOLDEN_CASES:
        c = dict(c)
        n = min(max(c["frames"], min_frames), max_frames)
        c["keyframes"] = [round(f * (n - 1) / (c["frames"] - 1)) if c["frames"] != n else f for f in c["keyframes"]]
        c["frames"] = n
        out.append(c)
    return out


def write_golden(model: PMGModel, enc: TextEncoder, mean, std, contact_height, out: Path,
                 min_frames: int, max_frames: int, steps: int = 10, guidance: float = PAPER_GUIDANCE) -> list[dict]:
    """golden/cases.json + .npy arrays (contract section 5) from the PyTorch sampler."""
    from pmg.sampler import generate

    gdir = out / "golden"
    gdir.mkdir(parents=True, exist_ok=True)
    cases = golden_cases(min_frames, max_frames)
    clip = golden_clip(max(c["frames"] for c in cases))
    entries = []
    for i, c in enumerate(cases):
        name, n = c["name"], c["frames"]
        kfs = [(f, clip[f]) for f in c["keyframes"]]
        frames_sorted = sorted(c["keyframes"])
        stage = stage_of_frames(n, frames_sorted, c["stages"])
        rng = np.random.default_rng(20250317 + i)
        noise = [rng.standard_normal((int((stage == k).sum()), PMG_DIM)).astype(np.float32)
                 for k in range(1, int(stage.max()) + 1)]
        r = generate(model, enc, c["text"], n, kfs, mean, std, contact_height, stages=c["stages"],
                     steps=steps, guidance=guidance, noise=noise)
        unlocked = generate(model, enc, c["text"], n, kfs, mean, std, contact_height, stages=c["stages"],
                            steps=steps, guidance=guidance, noise=noise, foot_lock=False)
        s = r.sample
        files = {
            "input_ids": _save(gdir / f"{name}.input_ids.npy", s.input_ids, np.int64),
            "attention_mask": _save(gdir / f"{name}.attention_mask.npy", s.attention_mask, np.int64),
            "token_features": _save(gdir / f"{name}.token_features.npy", s.token_features, np.float32),
            "given": _save(gdir / f"{name}.given.npy", s.given, np.float32),
            "stage_of_frame": _save(gdir / f"{name}.stage_of_frame.npy", s.stage_of_frame, np.int64),
            "noise": [_save(gdir / f"{name}.noise.{k}.npy", z, np.float32) for k, z in enumerate(s.noise, 1)],
            "stage_x0": [_save(gdir / f"{name}.stage.{k}.npy", z, np.float32) for k, z in enumerate(s.stage_x0, 1)],
            "features": _save(gdir / f"{name}.features.npy", s.features, np.float32),
            "joints": _save(gdir / f"{name}.joints.npy", r.joints, np.float32),
            "rotations": _save(gdir / f"{name}.rotations.npy", r.rotations, np.float32),
            "joints_unlocked": _save(gdir / f"{name}.joints_unlocked.npy", unlocked.joints, np.float32),
            "stage_joints": [_save(gdir / f"{name}.stage_joints.{k}.npy", z, np.float32)
                             for k, z in enumerate(r.stage_joints, 1)],
        }
        entries.append({
            "name": name, "text": c["text"], "frames": n, "stages": c["stages"], "steps": steps,
            "guidance": guidance,
            "keyframes": [{"frame": int(f), "joints": np.asarray(j, np.float32).astype(np.float64).tolist()}
                          for f, j in kfs],
            "files": files,
        })
    doc = {
        "description": "Reference outputs of the Python sampler (pmg.sampler, PyTorch modules) with the "
                       "noise given; docs/contract.md section 5.",
        "cases": entries,
    }
    (gdir / "cases.json").write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    return entries


def check_golden(bundle_dir: Path, entries: list[dict], tol: float = GOLDEN_TOL) -> dict:
    """Replay every golden case with the ONNX Runtime sampler; compare with the fixtures."""
    from pmg.sampler import OrtRunner, generate_with

    runner = OrtRunner(bundle_dir)
    b = runner.bundle
    gdir = Path(bundle_dir) / "golden"
    worst = {"features": 0.0, "joints": 0.0, "token_features": 0.0}
    for c in entries:
        f = c["files"]
        noise = [np.load(gdir / n) for n in f["noise"]]
        kfs = [(k["frame"], np.asarray(k["joints"], np.float32)) for k in c["keyframes"]]
        r = generate_with(runner, c["text"], c["frames"], kfs, b.mean, b.std, b.contact_height,
                          stages=c["stages"], steps=c["steps"], guidance=c["guidance"], noise=noise)
        if not np.array_equal(r.sample.input_ids, np.load(gdir / f["input_ids"])):
            raise ExportCheckError(f"golden {c['name']}: tokenizer.json gives other input_ids")
        if not np.array_equal(r.sample.stage_of_frame, np.load(gdir / f["stage_of_frame"])):
            raise ExportCheckError(f"golden {c['name']}: stage_of_frame differs")
        for key, got in (("features", r.sample.features), ("joints", r.joints),
                         ("token_features", r.sample.token_features)):
            err = float(np.abs(got - np.load(gdir / f[key])).max())
            worst[key] = max(worst[key], err)
            if not err <= tol:
                raise ExportCheckError(f"golden {c['name']}: ONNX Runtime sampler {key} differ by {err:.3g} (> {tol})")
    return worst


# --------------------------------------------------------------------------------------------
# the bundle
# --------------------------------------------------------------------------------------------


def _text_encoder_for(config: dict, clip_checkpoint: str | None) -> TextEncoder:
    from pmg.config import TextConfig

    tc = TextConfig(**config.get("text", {}))
    kw = tc.encoder_kwargs()
    if tc.kind == "clip-vit-b32":
        ck = clip_checkpoint or tc.checkpoint
        if not ck:
            raise SystemExit("this checkpoint uses the CLIP text encoder: pass --clip-checkpoint PATH")
        kw["checkpoint"] = ck
    return load_text_encoder(tc.kind, **kw)


def _default_data_info(ckpt: dict) -> dict:
    """data.name/license/attribution: the checkpoint's "data_info", else what the dataset
    root of the training run says about itself, else "unknown"."""
    info = ckpt.get("data_info")
    if isinstance(info, dict) and {"name", "license"} <= set(info):
        return {"name": str(info["name"]), "license": str(info["license"]),
                "attribution": str(info.get("attribution", ""))}
    prov = ckpt.get("provenance", {}) or {}
    root = Path(prov["data"]) if prov.get("data") else None
    if root is not None:
        for fn in ("dataset.json", "synthetic.json", "import_summary.json"):
            p = root / fn
            try:
                d = json.loads(p.read_text(encoding="utf-8")) if p.is_file() else None
            except (OSError, UnicodeDecodeError, json.JSONDecodeError):
                d = None
            if isinstance(d, dict) and "license" in d:
                name = d.get("name") or ("synthetic (pmg.data.write_synthetic_dataset)"
                                         if fn == "synthetic.json" else root.name)
                return {"name": str(name), "license": str(d["license"]),
                        "attribution": str(d.get("attribution", ""))}
    return {"name": root.name if root is not None else "unknown", "license": "unknown", "attribution": ""}


def _jsonable(o):
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, (str, int, float, bool)) or o is None:
        return o
    return str(o)


def export_bundle(
    checkpoint: str | Path,
    out: str | Path,
    *,
    clip_checkpoint: str | None = None,
    int8: bool = False,
    model_id: str | None = None,
    description: str | None = None,
    min_frames: int = 40,
    max_frames: int = 196,
    data_info: dict | None = None,
    evaluation: dict | None = None,
    golden: bool = True,
    quiet: bool = False,
    guidance: float = PAPER_GUIDANCE,
) -> dict:
    """Export a checkpoint as a bundle in `out`; returns the manifest. ``guidance``: the
    bundle's default guidance scale (3.0, the paper's; the golden fixtures use 3.0 either
    way)."""
    if not (math.isfinite(float(guidance)) and 0.0 <= float(guidance) <= 10.0):
        raise SystemExit(f"guidance must be a number in [0, 10] (the service's range), got {guidance}")
    torch.manual_seed(0)
    checkpoint, out = Path(checkpoint), Path(out)
    ckpt = torch.load(checkpoint, map_location="cpu", weights_only=False)
    config, model = load_checkpoint(checkpoint)
    model = model.float().eval()
    enc = _text_encoder_for(config, clip_checkpoint).float().eval()
    mc = model.config
    if mc.text_dim != enc.dim:
        raise ExportCheckError(f"model text_dim {mc.text_dim} != text encoder {enc.kind!r} dim {enc.dim}")
    max_frames = min(int(max_frames), mc.max_position)
    if not 1 <= int(min_frames) <= max_frames:
        raise SystemExit(f"min_frames {min_frames} must lie in [1, max_frames {max_frames}]")
    norm = ckpt.get("normalization")
    if not norm:
        raise ExportCheckError(f"{checkpoint}: no 'normalization' (mean/std) in the checkpoint")
    mean = np.asarray(norm["mean"], np.float32)
    std = np.asarray(norm["std"], np.float32)
    contact_height = list(ckpt.get("contact_height") or DEFAULT_CONTACT_HEIGHT)

    def log(msg):
        if not quiet:
            print(f"pmg-export: {msg}", file=sys.stderr)

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    tmp.chmod(0o755)  # mkdtemp makes it private; a bundle is read by other users (the server)
    try:
        log(f"exporting graphs of {checkpoint} ({enc.kind}, d={mc.d_model})")
        paths = export_graphs(model, enc, tmp)
        parity = check_parity(model, enc, paths)
        for g, r in parity.items():
            log(f"{g}: ORT vs torch max abs {r['max_abs']:.2e}, padded row vs alone {r['row_max_abs']:.2e}"
                + (f", vs the unsplit denoiser {r['vs_denoiser']:.2e}" if "vs_denoiser" in r else ""))
        enc.save_tokenizer(tmp / "tokenizer.json")
        graphs = {g: {"file": p.name} for g, p in paths.items()}
        if int8:
            q = quantize_int8({g: paths[g] for g in GRAPHS}, tmp, model, enc)
            for g, r in q.items():
                graphs[g]["int8"] = r["file"]
                graphs[g]["int8_check"] = {"max_abs": r["max_abs"], "cosine": r["cosine"],
                                           "per_channel": r["per_channel"]}
                log(f"{g}: int8 vs fp32 max abs {r['max_abs']:.3g}, cosine {r['cosine']:.6f}")
        for g in paths:
            graphs[g]["parity"] = parity[g]

        entries = []
        if golden:
            log("writing golden fixtures")
            entries = write_golden(model, enc, mean, std, contact_height, tmp, int(min_frames), max_frames)

        prov = _jsonable(ckpt.get("provenance", {}) or {})
        te_entry = enc.manifest_entry("tokenizer.json")
        name = config.get("name", "run")
        manifest = {
            "format": "pmg-bundle/1",
            "model_id": model_id or f"pmg-{name}",
            "description": description or f"PMG (arXiv 2503.13300) exported from run {name!r}",
            "motion": {"fps": FPS, "joints": NUM_JOINTS, "feature_dim": PMG_DIM,
                       "min_frames": int(min_frames), "max_frames": max_frames},
            "defaults": {"stages": 3, "steps": 10, "guidance": float(guidance)},
            "diffusion": {"num_train_timesteps": 1000, "beta_schedule": "linear", "beta_start": 0.0001,
                          "beta_end": 0.02, "prediction_type": "sample"},
            "sampler": {"name": "unipc", "solver_order": 2, "solver_type": "bh2", "predict_x0": True,
                        "lower_order_final": True, "timestep_spacing": "linspace",
                        "final_sigmas_type": "zero", "disable_corrector": []},
            "text_encoder": te_entry,
            "model": {"d_model": mc.d_model, "fsd_layers": mc.fsd_layers, "tgb_layers": mc.tgb_layers,
                      "heads": mc.heads, "ffn": mc.ffn, "max_position": mc.max_position,
                      "text_dim": mc.text_dim, "time_dim": mc.time_dim, "fusion_reduction": mc.fusion_reduction,
                      "parameters": int(sum(p.numel() for p in model.parameters()))},
            "normalization": {"mean": [float(v) for v in mean], "std": [float(v) for v in std]},
            "keyframe": {"contact_height": [float(v) for v in contact_height]},
            "graphs": graphs,
            "files": {},
            "data": data_info or _default_data_info(ckpt),
            "training": {
                "config": _jsonable(config),
                "steps": int(ckpt.get("step", prov.get("steps", 0)) or 0),
                "data": prov.get("data"),
                "command": prov.get("command"),
                "git_commit": prov.get("git_commit"),
                "checkpoint_format": ckpt.get("format"),
                "checkpoint_sha256": sha256_file(checkpoint),
                "weights": "ema",
                "provenance": prov,
            },
            "export": {"opset": OPSET, "exporter": "torch.onnx dynamo", "torch": torch.__version__.split("+")[0],
                       "parity_tolerance": PARITY_TOL},
        }
        if evaluation is not None:
            manifest["evaluation"] = _jsonable(evaluation)
        manifest = write_manifest(tmp, manifest)
        load_bundle(tmp)
        if golden:
            worst = check_golden(tmp, entries)
            log("golden: ORT sampler vs torch sampler max abs " + ", ".join(f"{k} {v:.2e}" for k, v in worst.items()))
        if out.exists():
            shutil.rmtree(out)
        tmp.rename(out)
        tmp = None
        log(f"wrote {out}")
        return manifest
    finally:
        if tmp is not None and tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="pmg-export", description="Export a PMG checkpoint as a model bundle.")
    p.add_argument("--checkpoint", required=True, help="RUN_DIR/checkpoint.pt")
    p.add_argument("--out", required=True, help="bundle directory (replaced when the export succeeds)")
    p.add_argument("--clip-checkpoint", help="local CLIP ViT-B/32 Hugging Face directory (CLIP text encoder)")
    p.add_argument("--int8", action="store_true", help="also write dynamically quantized *.int8.onnx variants")
    p.add_argument("--model-id")
    p.add_argument("--description")
    p.add_argument("--min-frames", type=int, default=40)
    p.add_argument("--max-frames", type=int, default=196)
    p.add_argument("--data-name")
    p.add_argument("--data-license")
    p.add_argument("--data-attribution", default="")
    p.add_argument("--evaluation", help="JSON file of evaluation results to record in the manifest")
    p.add_argument("--guidance", type=float, default=PAPER_GUIDANCE, help="the bundle's default guidance scale (default 3.0, "
                                                               "the paper's)")
    p.add_argument("--no-golden", action="store_true", help="skip golden/ (not a valid bundle for the Rust tests)")
    p.add_argument("--quiet", action="store_true")
    a = p.parse_args(argv)
    data_info = None
    if a.data_name or a.data_license:
        data_info = {"name": a.data_name or "unknown", "license": a.data_license or "unknown",
                     "attribution": a.data_attribution}
    evaluation = json.loads(Path(a.evaluation).read_text()) if a.evaluation else None
    try:
        export_bundle(a.checkpoint, a.out, clip_checkpoint=a.clip_checkpoint, int8=a.int8, model_id=a.model_id,
                      description=a.description, min_frames=a.min_frames, max_frames=a.max_frames,
                      data_info=data_info, evaluation=evaluation, golden=not a.no_golden, quiet=a.quiet,
                      guidance=a.guidance)
    except ExportCheckError as e:
        raise SystemExit(f"pmg-export: export check failed: {e}") from None


if __name__ == "__main__":
    main()
