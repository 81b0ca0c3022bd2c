"""Export: graph signatures (names, dtypes, dynamic axes), ONNX Runtime vs PyTorch on
padded batches, int8 variants, golden fixtures as contract section 5, and the committed
tiny bundle regenerating byte for byte."""

import json
from pathlib import Path

import numpy as np
import onnx
import pytest

from pmg.bundle import GRAPHS, STAGE_GRAPHS, bundle_files, load_bundle
from pmg.export import INPUTS, OUTPUTS, STAGE_TOL, ExportCheckError, check_parity, export_graphs, main
from pmg.model import ModelConfig, PMGModel, load_checkpoint
from pmg.text import load_text_encoder
from pmg.tiny_bundle import build_checkpoint, build_tiny_bundle

TINY = Path(__file__).resolve().parents[1] / "bundles" / "tiny"


@pytest.fixture(scope="module")
def fresh(tmp_path_factory):
    out = tmp_path_factory.mktemp("export") / "tiny"
    build_tiny_bundle(out, quiet=True)
    return out


@pytest.fixture(scope="module")
def modules(tmp_path_factory):
    ck = build_checkpoint(tmp_path_factory.mktemp("ck") / "checkpoint.pt")
    config, model = load_checkpoint(ck)
    return ck, model, load_text_encoder(config["text"]["kind"], seed=config["text"]["seed"])


def _same_json(a, b, where=""):
    """Equal, with floats compared to 1e-6 relative (1e-5 absolute): the float content
    comes from CPU math that may round differently on another machine. `int8_check` is
    not compared: it measures ONNX Runtime's int8 kernels, which differ by CPU (AVX2
    without VNNI saturates u8 x s8 products; AVX-512 VNNI does not), while the int8
    graphs themselves are compared file by file."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), where
        for k in a:
            if k in ("files", "int8_check"):  # compared otherwise (see above)
                continue
            _same_json(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _same_json(x, y, f"{where}[{i}]")
    elif isinstance(a, float) and isinstance(b, float):
        assert abs(a - b) <= 1e-5 + 1e-6 * abs(b), where
    else:
        assert a == b, where


def _same_onnx(p, q):
    from onnx import numpy_helper

    a, b = onnx.load(str(p)), onnx.load(str(q))
    assert [n.op_type for n in a.graph.node] == [n.op_type for n in b.graph.node]
    wa = {i.name: numpy_helper.to_array(i) for i in a.graph.initializer}
    wb = {i.name: numpy_helper.to_array(i) for i in b.graph.initializer}
    assert set(wa) == set(wb)
    for k in wa:
        x, y = wa[k], wb[k]
        assert x.dtype == y.dtype and x.shape == y.shape, k
        if x.dtype.kind == "f":
            np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6, err_msg=k)
        else:
            assert np.abs(x.astype(np.int64) - y.astype(np.int64)).max(initial=0) <= 1, k


def test_committed_tiny_bundle_regenerates_identically(fresh):
    """On the machine that made it the regenerated bundle is byte-identical; elsewhere the
    float content must agree to rounding. A real difference means the committed bundle is
    stale: regenerate it with `pmg-tiny-bundle --out models/bundles/tiny` (docs/bundle.md)."""
    assert bundle_files(fresh) == bundle_files(TINY)
    differ = []
    for rel in bundle_files(fresh) + ["manifest.json"]:
        a, b = fresh / rel, TINY / rel
        if a.read_bytes() == b.read_bytes():
            continue
        differ.append(rel)
        if rel.endswith(".onnx"):
            _same_onnx(a, b)
        elif rel.endswith(".npy"):
            x, y = np.load(a), np.load(b)
            assert x.dtype == y.dtype and x.shape == y.shape, rel
            if x.dtype.kind == "f":
                np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-5, err_msg=rel)
            else:
                assert np.array_equal(x, y), rel
        elif rel.endswith(".json"):
            _same_json(json.loads(a.read_text()), json.loads(b.read_text()), rel)
        else:
            raise AssertionError(f"{rel} differs")
    if differ:
        print(f"not byte-identical here (float rounding): {differ}")


WANT = {
    "input_ids": (7, ["B", "L"]), "attention_mask": (7, ["B", "L"]), "token_features": (1, ["B", "L", 32]),
    "text": (1, ["B", "L", 32]), "text_valid": (9, ["B", "L"]), "cond": (1, ["B", "C", 267]),
    "cond_pos": (7, ["B", "C"]), "cond_kind": (7, ["B", "C"]), "semantics": (1, ["B", "L", 32]),
    "x": (1, ["B", "G", 267]), "x_pos": (7, ["B", "G"]), "x_valid": (9, ["B", "G"]), "t": (7, ["B"]),
    "x0": (1, ["B", "G", 267]),
    # tiny model: d 32, 1 TGB layer -> keys and values 2 * 1 * 32 wide
    "frame_kv": (1, ["B", "C", 64]), "text_kv": (1, ["B", "L", 64]),
}


@pytest.mark.parametrize("graph, int8", [(g, i) for g in GRAPHS for i in (False, True)]
                         + [(g, False) for g in STAGE_GRAPHS])
def test_graph_signatures(fresh, graph, int8):
    b = load_bundle(fresh)
    m = onnx.load(str(b.graph_path(graph, int8=int8)))
    assert [i.name for i in m.graph.input] == INPUTS[graph]
    assert [o.name for o in m.graph.output] == OUTPUTS[graph]
    assert max(o.version for o in m.opset_import if o.domain in ("", "ai.onnx")) >= 17
    for v in list(m.graph.input) + list(m.graph.output):
        tt = v.type.tensor_type
        dims = [d.dim_param or d.dim_value for d in tt.shape.dim]
        assert (tt.elem_type, dims) == WANT[v.name], v.name
    text = m.SerializeToString()
    assert b"stack_trace" not in text and b"/work/" not in text  # no machine-specific metadata


def test_manifest_parity_and_int8_figures(fresh):
    m = load_bundle(fresh).manifest
    for g in GRAPHS:
        e = m["graphs"][g]
        assert e["parity"]["max_abs"] <= 1e-4 and e["parity"]["row_max_abs"] <= 1e-4 and e["parity"]["batch"] >= 3
        assert e["int8"] == f"{g}.int8.onnx"
        # 0.9891 for the text encoder on an AMD EPYC with AVX2 only, above 0.99 with
        # AVX-512 VNNI (the kernels differ by CPU; docs/performance.md, int8)
        assert e["int8_check"]["cosine"] > 0.98 and e["int8_check"]["max_abs"] < 1.0
    t = m["training"]
    assert t["config"]["name"] == "tiny" and t["steps"] == 0 and len(t["checkpoint_sha256"]) == 64
    assert m["data"]["license"] and m["text_encoder"]["kind"] == "tiny-random"
    assert m["motion"]["min_frames"] == 16 and m["motion"]["max_frames"] == 196


def test_parity_on_padded_batches(fresh, modules):
    _, model, enc = modules
    b = load_bundle(fresh)
    rep = check_parity(model, enc, {g: b.graph_path(g) for g in GRAPHS})
    for g in GRAPHS:
        assert rep[g]["batch"] >= 3 and rep[g]["max_abs"] <= 1e-4 and rep[g]["row_max_abs"] <= 1e-4
    with pytest.raises(ExportCheckError, match="differs from PyTorch"):
        check_parity(model, enc, {g: b.graph_path(g) for g in GRAPHS}, tol=-1.0)


def test_stage_graphs_reproduce_the_denoiser(fresh, modules):
    """step(prepare(...)) against the unsplit denoiser, both in ONNX Runtime, on padded
    batches; and each against PyTorch."""
    _, model, enc = modules
    b = load_bundle(fresh)
    assert b.has_stage_graphs
    rep = check_parity(model, enc, {g: b.graph_path(g) for g in GRAPHS + STAGE_GRAPHS})
    assert rep["step"]["vs_denoiser"] <= STAGE_TOL
    for g in STAGE_GRAPHS:
        assert rep[g]["max_abs"] <= 1e-4 and rep[g]["row_max_abs"] <= 1e-4
        assert b.manifest["graphs"][g]["parity"]["max_abs"] <= 1e-4
    assert b.manifest["graphs"]["step"]["parity"]["vs_denoiser"] <= STAGE_TOL
    # the split is the unsplit graph's computation: the two disagree when the weights do
    other = {g: b.graph_path(g) for g in GRAPHS + STAGE_GRAPHS}
    other["step"] = TINY / "denoiser.onnx"  # wrong graph: its inputs differ
    with pytest.raises(Exception):
        check_parity(model, enc, other)


def test_residual_models_export_unsplit(tmp_path, modules):
    """The residual-over-interpolation base reads cond at the targets' positions, which
    the stage graphs do not carry: such a model exports the three graphs only."""
    _, _, enc = modules
    model = PMGModel(ModelConfig(d_model=32, fsd_layers=1, tgb_layers=1, heads=2, ffn=64, text_dim=enc.dim,
                                 residual_lerp=True)).eval()
    paths = export_graphs(model, enc, tmp_path)
    assert sorted(paths) == sorted(GRAPHS)


def _npy(path: Path):
    raw = path.read_bytes()
    assert raw[:6] == b"\x93NUMPY" and raw[6] == 1  # .npy version 1
    a = np.load(path, allow_pickle=False)
    assert a.dtype.byteorder in ("<", "|", "=") and a.flags["C_CONTIGUOUS"]
    return a


def test_golden_fixtures_follow_the_contract(fresh):
    g = fresh / "golden"
    doc = json.loads((g / "cases.json").read_text())
    cases = doc["cases"]
    assert sorted((len(c["keyframes"]), c["stages"]) for c in cases) == [(0, 1), (0, 3), (1, 1), (1, 3), (3, 1), (3, 3)]
    for c in cases:
        f, n = c["files"], c["frames"]
        assert c["steps"] == 10 and c["guidance"] == 3.0 and 16 <= n <= 48
        ids = _npy(g / f["input_ids"])
        assert ids.dtype == np.int64 and ids.shape[0] == 2
        tf = _npy(g / f["token_features"])
        assert tf.dtype == np.float32 and tf.shape == (2, ids.shape[1], 32)
        given = _npy(g / f["given"])
        assert given.dtype == np.float32 and given.shape == (n, 267)
        sof = _npy(g / f["stage_of_frame"])
        assert sof.dtype == np.int64 and sof.shape == (n,)
        kf = [k["frame"] for k in c["keyframes"]]
        assert sorted(np.nonzero(sof == 0)[0].tolist()) == sorted(kf)
        assert len(f["noise"]) == len(f["stage_x0"]) == int(sof.max())
        feats = _npy(g / f["features"])
        for k, (zn, xn) in enumerate(zip(f["noise"], f["stage_x0"]), start=1):
            z, x = _npy(g / zn), _npy(g / xn)
            assert z.dtype == x.dtype == np.float32 and z.shape == x.shape == (int((sof == k).sum()), 267)
            assert np.array_equal(feats[sof == k], x)
        joints = _npy(g / f["joints"])
        assert joints.dtype == np.float32 and joints.shape == (n, 22, 3)
        for k in c["keyframes"]:  # keyframes come back where they were given (world space)
            assert np.abs(joints[k["frame"]] - np.asarray(k["joints"], np.float32)).max() < 1e-4
    # the keyframes are in a world frame (rotated and shifted), not the canonical one
    k3 = next(c for c in cases if len(c["keyframes"]) == 3)
    root0 = np.asarray(k3["keyframes"][0]["joints"])[0]
    assert np.hypot(root0[0], root0[2]) > 0.5


def test_cli_without_golden(modules, fresh, tmp_path):
    ck, _, _ = modules
    out = tmp_path / "cli"
    main(["--checkpoint", str(ck), "--out", str(out), "--no-golden", "--min-frames", "16", "--guidance", "2.5",
          "--quiet"])
    b = load_bundle(out)
    assert not (out / "golden").exists() and all(b.graph_path(g).is_file() for g in GRAPHS)
    assert b.manifest["defaults"] == {"stages": 3, "steps": 10, "guidance": 2.5}
    assert load_bundle(fresh).manifest["defaults"]["guidance"] == 3.0  # the paper's, when not given
    with pytest.raises(SystemExit, match=r"guidance must be a number in \[0, 10\]"):
        main(["--checkpoint", str(ck), "--out", str(tmp_path / "bad"), "--no-golden", "--guidance", "11", "--quiet"])
    # the export is deterministic given the checkpoint: the same graph bytes as the bundle
    # exported from an identically built checkpoint on this machine
    for g in GRAPHS:
        assert b.graph_path(g).read_bytes() == (fresh / f"{g}.onnx").read_bytes()
