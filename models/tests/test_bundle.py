"""Bundle loading: the committed tiny bundle loads; every kind of damage is a BundleError
that names the file (or manifest key) and the problem."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from pmg.bundle import FORMAT, GRAPHS, BundleError, bundle_files, load_bundle, sha256_file, write_manifest

TINY = Path(__file__).resolve().parents[1] / "bundles" / "tiny"


@pytest.fixture()
def copy(tmp_path):
    dst = tmp_path / "b"
    shutil.copytree(TINY, dst)
    return dst


def _edit(root: Path, fn):
    m = json.loads((root / "manifest.json").read_text())
    fn(m)
    (root / "manifest.json").write_text(json.dumps(m))


def test_committed_tiny_bundle_loads():
    b = load_bundle(TINY)
    assert b.manifest["format"] == FORMAT and b.model_id == "pmg-tiny-random"
    assert b.mean.shape == b.std.shape == (267,) and b.mean.dtype == np.float32 and (b.std > 0).all()
    assert b.contact_height.shape == (4,)
    for g in GRAPHS:
        assert b.graph_path(g).is_file() and b.graph_path(g, int8=True).is_file()
    assert b.has_stage_graphs and all(b.graph_path(g).is_file() for g in ("prepare", "step"))
    assert b.paths["tokenizer"].name == "tokenizer.json"
    assert set(b.manifest["files"]) == set(bundle_files(TINY))
    assert (TINY / "golden" / "cases.json").is_file()
    size = sum(f.stat().st_size for f in TINY.rglob("*") if f.is_file())
    assert size < 5_000_000


def test_missing_graph_file_names_it(copy):
    (copy / "fsd.onnx").unlink()
    with pytest.raises(BundleError, match="fsd.onnx") as e:
        load_bundle(copy)
    assert e.value.file == "fsd.onnx" and "missing" in e.value.problem


def test_wrong_hash_names_the_file(copy):
    p = copy / "golden" / "kf1_k3.features.npy"
    data = bytearray(p.read_bytes())
    data[-1] ^= 0xFF
    p.write_bytes(bytes(data))
    with pytest.raises(BundleError, match="sha256 mismatch") as e:
        load_bundle(copy)
    assert e.value.file == "golden/kf1_k3.features.npy"
    load_bundle(copy, verify_hashes=False)  # structure is still fine


def test_graph_not_listed_in_files(copy):
    _edit(copy, lambda m: m["files"].pop("denoiser.onnx"))
    with pytest.raises(BundleError, match="not listed") as e:
        load_bundle(copy)
    assert e.value.file == "denoiser.onnx"


def test_missing_manifest_and_bad_json(copy, tmp_path):
    with pytest.raises(BundleError, match="does not exist"):
        load_bundle(tmp_path / "nowhere")
    (copy / "manifest.json").write_text("{not json")
    with pytest.raises(BundleError, match="not valid JSON") as e:
        load_bundle(copy)
    assert e.value.file == "manifest.json"
    (copy / "manifest.json").unlink()
    with pytest.raises(BundleError, match="manifest.json"):
        load_bundle(copy)


@pytest.mark.parametrize(
    "edit, key, words",
    [
        (lambda m: m.__setitem__("format", "pmg-bundle/2"), "format", "pmg-bundle/1"),
        (lambda m: m.pop("training"), "training", "missing"),
        (lambda m: m["motion"].pop("fps"), "motion.fps", "missing"),
        (lambda m: m["motion"].__setitem__("feature_dim", 263), "motion.feature_dim", "267"),
        (lambda m: m["motion"].__setitem__("joints", 21), "motion.joints", "22"),
        (lambda m: m["motion"].__setitem__("max_frames", 1000), "motion.max_frames", "max_position"),
        (lambda m: m["normalization"].__setitem__("mean", [0.0] * 263), "normalization.mean", "267"),
        (lambda m: m["normalization"]["std"].__setitem__(5, 0.0), "normalization.std", "> 0"),
        (lambda m: m["text_encoder"].__setitem__("kind", "glove"), "text_encoder.kind", "one of"),
        (lambda m: m["sampler"].__setitem__("solver_order", 3), "sampler.solver_order", "only setting"),
        (lambda m: m["diffusion"].__setitem__("prediction_type", "epsilon"), "diffusion.prediction_type", "sample"),
        (lambda m: m["graphs"].pop("fsd"), "graphs.fsd", "missing"),
        (lambda m: m["graphs"].pop("step"), "graphs", "pair"),
        (lambda m: m["keyframe"].__setitem__("contact_height", [0.1]), "keyframe.contact_height", "4"),
    ],
)
def test_manifest_checks_name_the_key(copy, edit, key, words):
    _edit(copy, edit)
    with pytest.raises(BundleError) as e:
        load_bundle(copy)
    assert e.value.file == f"manifest.json:{key}"
    assert words in e.value.problem


def test_unsafe_paths_are_rejected(copy):
    _edit(copy, lambda m: m["graphs"]["fsd"].__setitem__("file", "../fsd.onnx"))
    with pytest.raises(BundleError, match="not a valid bundle-relative path") as e:
        load_bundle(copy)
    assert e.value.file == "../fsd.onnx"


def test_write_manifest_roundtrip(copy):
    m = json.loads((copy / "manifest.json").read_text())
    (copy / "extra.txt").write_text("notes\n")
    m2 = write_manifest(copy, m)
    assert m2["files"]["extra.txt"] == sha256_file(copy / "extra.txt")
    assert "manifest.json" not in m2["files"]
    b = load_bundle(copy)
    assert b.manifest["files"] == m2["files"]
