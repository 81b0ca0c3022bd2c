"""The model bundle: a directory with manifest.json, tokenizer.json, three ONNX graphs
(optionally their int8 variants, and the denoiser split in two: `prepare` and `step`)
and golden/ fixtures (docs/contract.md section 4, docs/bundle.md).

``write_manifest(dir, manifest)`` fills in the sha256 of every file and writes
manifest.json; ``load_bundle(dir)`` checks a bundle and returns a :class:`Bundle`. Every
problem is a :class:`BundleError` that names the file (or manifest key) and the problem.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import numpy as np

__all__ = [
    "FORMAT",
    "GRAPHS",
    "STAGE_GRAPHS",
    "BundleError",
    "Bundle",
    "sha256_file",
    "bundle_files",
    "write_manifest",
    "load_bundle",
    "check_manifest",
]

FORMAT = "pmg-bundle/1"
MANIFEST = "manifest.json"
GRAPHS = ("text_encoder", "fsd", "denoiser")
# Optional, both or neither: the denoiser split at the stage boundary (what its steps
# share is computed once per stage). An engine may run them instead of `denoiser`.
STAGE_GRAPHS = ("prepare", "step")
FEATURE_DIM = 267
JOINTS = 22
TEXT_KINDS = ("minilm-l6-v2", "clip-vit-b32", "tiny-random")

# Required keys of each section (contract section 4). "evaluation" is optional.
REQUIRED = {
    "format": None,
    "model_id": None,
    "description": None,
    "motion": ("fps", "joints", "feature_dim", "min_frames", "max_frames"),
    "defaults": ("stages", "steps", "guidance"),
    "diffusion": ("num_train_timesteps", "beta_schedule", "beta_start", "beta_end", "prediction_type"),
    "sampler": ("name", "solver_order", "solver_type", "predict_x0", "lower_order_final", "timestep_spacing"),
    "text_encoder": ("kind", "tokenizer", "max_tokens", "dim"),
    "model": ("d_model", "fsd_layers", "tgb_layers", "heads", "ffn", "max_position"),
    "normalization": ("mean", "std"),
    "keyframe": ("contact_height",),
    "graphs": GRAPHS,
    "files": None,
    "data": ("name", "license", "attribution"),
    "training": None,
}

# What the loop (Python reference sampler and Rust engine) implements; anything else is
# a bundle this code cannot run.
EXPECTED_DIFFUSION = {
    "num_train_timesteps": 1000,
    "beta_schedule": "linear",
    "beta_start": 0.0001,
    "beta_end": 0.02,
    "prediction_type": "sample",
}
EXPECTED_SAMPLER = {
    "name": "unipc",
    "solver_order": 2,
    "solver_type": "bh2",
    "predict_x0": True,
    "lower_order_final": True,
    "timestep_spacing": "linspace",
}


class BundleError(Exception):
    """A bundle problem: ``file`` (a bundle-relative path or ``manifest.json:<key>``) and
    ``problem``."""

    def __init__(self, file: str, problem: str):
        self.file, self.problem = str(file), str(problem)
        super().__init__(f"{self.file}: {self.problem}")


@dataclass
class Bundle:
    root: Path
    manifest: dict
    paths: dict  # "text_encoder" | "fsd" | "denoiser" | "tokenizer" (| "prepare" | "step") -> Path
    int8_paths: dict  # graph name -> Path, for the graphs that have an int8 variant
    mean: np.ndarray  # float32 [267]
    std: np.ndarray  # float32 [267]
    contact_height: np.ndarray = field(default_factory=lambda: np.zeros(4, np.float32))

    @property
    def model_id(self) -> str:
        return self.manifest["model_id"]

    @property
    def text_encoder(self) -> dict:
        return self.manifest["text_encoder"]

    @property
    def max_tokens(self) -> int:
        return int(self.manifest["text_encoder"]["max_tokens"])

    @property
    def golden_dir(self) -> Path:
        return self.root / "golden"

    @property
    def has_stage_graphs(self) -> bool:
        return all(g in self.paths for g in STAGE_GRAPHS)

    def graph_path(self, name: str, int8: bool = False) -> Path:
        if name not in GRAPHS + STAGE_GRAPHS:
            raise KeyError(f"unknown graph {name!r}; graphs: {', '.join(GRAPHS + STAGE_GRAPHS)}")
        if name not in self.paths:
            raise BundleError(MANIFEST + f":graphs.{name}", "is not in this bundle")
        if int8:
            if name not in self.int8_paths:
                raise BundleError(MANIFEST + f":graphs.{name}", "has no int8 variant")
            return self.int8_paths[name]
        return self.paths[name]


def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def bundle_files(root: str | os.PathLike) -> list[str]:
    """Every regular file under root except manifest.json, as sorted POSIX relative paths."""
    root = Path(root)
    out = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames.sort()
        for fn in filenames:
            p = Path(dirpath) / fn
            rel = p.relative_to(root).as_posix()
            if rel != MANIFEST and p.is_file():
                out.append(rel)
    return sorted(out)


def write_manifest(root: str | os.PathLike, manifest: dict) -> dict:
    """Set ``manifest["files"]`` to the sha256 of every file under root (manifest.json
    excepted), check the result, write root/manifest.json and return the manifest."""
    root = Path(root)
    m = dict(manifest)
    m["format"] = FORMAT
    m["files"] = {rel: sha256_file(root / rel) for rel in bundle_files(root)}
    check_manifest(m)
    text = json.dumps(m, indent=2, ensure_ascii=False, allow_nan=False) + "\n"
    (root / MANIFEST).write_text(text, encoding="utf-8")
    return m


# --------------------------------------------------------------------------------------------
# checks
# --------------------------------------------------------------------------------------------


def _err(key: str, problem: str) -> BundleError:
    return BundleError(f"{MANIFEST}:{key}", problem)


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _int(m: dict, sec: str, key: str, lo: int = 1) -> int:
    v = m[sec][key]
    if not isinstance(v, int) or isinstance(v, bool) or v < lo:
        raise _err(f"{sec}.{key}", f"must be an integer >= {lo}, got {v!r}")
    return v


def _safe_rel(rel, where: str) -> str:
    if not isinstance(rel, str) or not rel:
        raise _err(where, f"must be a non-empty relative path, got {rel!r}")
    p = PurePosixPath(rel)
    if p.is_absolute() or ".." in p.parts or "\\" in rel or rel == MANIFEST:
        raise BundleError(rel, f"not a valid bundle-relative path (in {MANIFEST}:{where})")
    return rel


def _vector(m: dict, sec: str, key: str, n: int) -> np.ndarray:
    v = m[sec][key]
    if not isinstance(v, list) or len(v) != n or not all(_is_num(x) for x in v):
        got = len(v) if isinstance(v, list) else type(v).__name__
        raise _err(f"{sec}.{key}", f"must be a list of {n} finite numbers, got {got}")
    return np.asarray(v, dtype=np.float32)


def check_manifest(m: dict) -> None:
    """Structure and value checks of a manifest dict (files on disk are not looked at)."""
    if not isinstance(m, dict):
        raise _err("", "must be a JSON object")
    if "format" not in m:
        raise _err("format", "missing")
    if m["format"] != FORMAT:
        raise _err("format", f"must be {FORMAT!r}, got {m['format']!r}")
    for sec, keys in REQUIRED.items():
        if sec not in m:
            raise _err(sec, "missing required key")
        if keys is None:
            continue
        if not isinstance(m[sec], dict):
            raise _err(sec, f"must be an object, got {type(m[sec]).__name__}")
        for k in keys:
            if k not in m[sec]:
                raise _err(f"{sec}.{k}", "missing required key")
    for k in ("model_id", "description"):
        if not isinstance(m[k], str) or (k == "model_id" and not m[k]):
            raise _err(k, "must be a non-empty string" if k == "model_id" else "must be a string")
    for k in ("files", "training"):
        if not isinstance(m[k], dict):
            raise _err(k, "must be an object")
    if "evaluation" in m and not isinstance(m["evaluation"], dict):
        raise _err("evaluation", "must be an object")

    mo = m["motion"]
    if mo["feature_dim"] != FEATURE_DIM:
        raise _err("motion.feature_dim", f"must be {FEATURE_DIM}, got {mo['feature_dim']!r}")
    if mo["joints"] != JOINTS:
        raise _err("motion.joints", f"must be {JOINTS}, got {mo['joints']!r}")
    if not _is_num(mo["fps"]) or mo["fps"] <= 0:
        raise _err("motion.fps", f"must be a positive number, got {mo['fps']!r}")
    lo, hi = _int(m, "motion", "min_frames"), _int(m, "motion", "max_frames")
    if lo > hi:
        raise _err("motion.min_frames", f"{lo} is more than max_frames {hi}")
    max_pos = _int(m, "model", "max_position")
    if hi > max_pos:
        raise _err("motion.max_frames", f"{hi} is more than model.max_position {max_pos}")
    for k in ("d_model", "fsd_layers", "tgb_layers", "heads", "ffn"):
        _int(m, "model", k)
    if m["model"]["d_model"] % m["model"]["heads"]:
        raise _err("model.heads", "must divide model.d_model")

    _int(m, "defaults", "stages")
    _int(m, "defaults", "steps")
    if not _is_num(m["defaults"]["guidance"]):
        raise _err("defaults.guidance", f"must be a finite number, got {m['defaults']['guidance']!r}")

    for sec, expected in (("diffusion", EXPECTED_DIFFUSION), ("sampler", EXPECTED_SAMPLER)):
        for k, want in expected.items():
            got = m[sec][k]
            same = (math.isclose(got, want, rel_tol=1e-12) if _is_num(want) and _is_num(got)
                    else got == want and type(got) is type(want))
            if not same:
                raise _err(f"{sec}.{k}", f"must be {want!r} (the only setting implemented), got {got!r}")

    te = m["text_encoder"]
    if te["kind"] not in TEXT_KINDS:
        raise _err("text_encoder.kind", f"must be one of {', '.join(TEXT_KINDS)}, got {te['kind']!r}")
    _int(m, "text_encoder", "max_tokens", lo=2)
    _int(m, "text_encoder", "dim")
    _safe_rel(te["tokenizer"], "text_encoder.tokenizer")

    _vector(m, "normalization", "mean", FEATURE_DIM)
    std = _vector(m, "normalization", "std", FEATURE_DIM)
    if not (std > 0).all():
        raise _err("normalization.std", f"must be > 0 everywhere (dim {int(np.argmin(std > 0))} is not)")
    _vector(m, "keyframe", "contact_height", 4)

    present = [g for g in STAGE_GRAPHS if g in m["graphs"]]
    if present and len(present) != len(STAGE_GRAPHS):
        raise _err("graphs", f"has {present[0]!r} without {[g for g in STAGE_GRAPHS if g not in present][0]!r}: "
                   "the stage graphs come as a pair")
    for g in GRAPHS + tuple(present):
        entry = m["graphs"][g]
        if not isinstance(entry, dict) or "file" not in entry:
            raise _err(f"graphs.{g}", "must be an object with a 'file'")
        _safe_rel(entry["file"], f"graphs.{g}.file")
        if "int8" in entry:
            _safe_rel(entry["int8"], f"graphs.{g}.int8")
    for rel, h in m["files"].items():
        _safe_rel(rel, "files")
        if not isinstance(h, str) or len(h) != 64 or any(c not in "0123456789abcdef" for c in h):
            raise BundleError(rel, f"sha256 in {MANIFEST}:files is not 64 lowercase hex digits")
    for k in ("name", "license", "attribution"):
        if not isinstance(m["data"][k], str):
            raise _err(f"data.{k}", "must be a string")


def load_bundle(root: str | os.PathLike, verify_hashes: bool = True) -> Bundle:
    """Check a bundle directory and return it. Raises BundleError on any problem."""
    root = Path(root)
    if not root.is_dir():
        raise BundleError(str(root), "bundle directory does not exist")
    mpath = root / MANIFEST
    if not mpath.is_file():
        raise BundleError(MANIFEST, f"missing in {root}")
    try:
        m = json.loads(mpath.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise BundleError(MANIFEST, f"not valid JSON: {e}") from None
    check_manifest(m)

    files = m["files"]
    needed = {m["text_encoder"]["tokenizer"]: "text_encoder.tokenizer"}
    graphs = [g for g in GRAPHS + STAGE_GRAPHS if g in m["graphs"]]
    for g in graphs:
        needed[m["graphs"][g]["file"]] = f"graphs.{g}.file"
        if "int8" in m["graphs"][g]:
            needed[m["graphs"][g]["int8"]] = f"graphs.{g}.int8"
    for rel, where in needed.items():
        if rel not in files:
            raise BundleError(rel, f"named by {MANIFEST}:{where} but not listed in {MANIFEST}:files")
    for rel, want in files.items():
        p = root / rel
        if not p.is_file():
            raise BundleError(rel, "listed in manifest.json:files but missing from the bundle")
        if verify_hashes:
            got = sha256_file(p)
            if got != want:
                raise BundleError(rel, f"sha256 mismatch: manifest says {want}, file has {got}")

    paths = {g: root / m["graphs"][g]["file"] for g in graphs}
    paths["tokenizer"] = root / m["text_encoder"]["tokenizer"]
    int8 = {g: root / m["graphs"][g]["int8"] for g in graphs if "int8" in m["graphs"][g]}
    return Bundle(
        root=root,
        manifest=m,
        paths=paths,
        int8_paths=int8,
        mean=np.asarray(m["normalization"]["mean"], dtype=np.float32),
        std=np.asarray(m["normalization"]["std"], dtype=np.float32),
        contact_height=np.asarray(m["keyframe"]["contact_height"], dtype=np.float32),
    )
