"""End to end across the language boundary: a bundle exported by `models/` (from a
short real training run) is served by the Rust `pmg` binary and called over HTTP.

Run by scripts/test.sh after the Rust build (PMG_BIN may name the binary).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from pmg import data as D
from pmg import motion as M
from pmg.bundle import load_bundle
from pmg.config import load_config
from pmg.export import export_bundle
from pmg.output import output
from pmg.train import train

sys.path.insert(0, str(Path(__file__).resolve().parent))  # serving, next to this file
from serving import serve  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def _call(url: str, body: dict | None = None) -> tuple[int, dict]:
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=120) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> Path:
    """A tiny model trained for a few steps on synthetic data, exported as a bundle."""
    tmp = tmp_path_factory.mktemp("e2e")
    data = tmp / "data"
    D.write_synthetic_dataset(data, n_clips=12, seed=3)
    cfg = load_config(ROOT / "models" / "configs" / "tiny.toml")
    ckpt = train(cfg, data, tmp / "run", steps=12, device="cpu", quiet=True)
    out = tmp / "bundle"
    export_bundle(ckpt, out)
    load_bundle(out)  # the export's own check, once more from disk
    return out


@pytest.fixture(scope="module")
def server(exported):
    with serve(exported, ready_s=60) as base:
        yield base


def _world_pose(kind: str, seed: int) -> np.ndarray:
    """A synthetic clip's pose, turned and moved in the world so canonicalization matters."""
    joints, _ = D.synth_clip(kind, 40, np.random.default_rng(seed))
    pose = joints[20].astype(np.float64)
    c, s = np.cos(1.1), np.sin(1.1)
    rot = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return (pose @ rot.T + np.array([3.0, 0.0, -2.0])).astype(np.float32)


def test_model_endpoint_describes_the_exported_bundle(server, exported):
    status, body = _call(server + "/v1/model")
    assert status == 200
    manifest = json.loads((exported / "manifest.json").read_text())
    assert body["model_id"] == manifest["model_id"]
    # an exported bundle has the stage graphs, and the service runs them by default
    assert {"prepare", "step"} <= set(manifest["graphs"]) and body["limits"]["stage_graphs"] is True


def _keyframed_request(**extra) -> tuple[dict, np.ndarray, np.ndarray]:
    kinds = sorted(D.SYNTH_MOTIONS)
    p0, p1 = _world_pose(kinds[0], 1), _world_pose(kinds[-1], 2)
    keyframes = [{"frame": 4, "joints": p0.tolist()}, {"frame": 30, "joints": p1.tolist()}]
    req = {"text": "a person walks forward", "frames": 40, "keyframes": keyframes, "stages": 3, "steps": 5,
           "seed": 11, "formats": ["joints", "features"], **extra}
    return req, p0, p1


def test_generated_motion_decodes_the_same_in_python(server, exported):
    """The service's features, run through pmg.output (decoding anchored to the
    keyframes, rigid skeleton, foot lock, placement by the keyframes' canonical
    transform), give the service's world joints; keyframes come back where they were
    given."""
    b = load_bundle(exported)
    req, p0, p1 = _keyframed_request()
    status, body = _call(server + "/v1/generate", req)
    assert status == 200, body
    sample = body["samples"][0]
    joints = np.asarray(sample["joints"], dtype=np.float64)
    feats = np.asarray(sample["features"], dtype=np.float64)
    assert joints.shape == (40, 22, 3) and feats.shape == (40, 267)
    assert "rotations" not in sample
    transform = M.canonical_transform([p0, p1])
    given = np.isin(np.arange(40), [4, 30])
    decoded = output(feats.astype(np.float32), given, transform).joints
    np.testing.assert_allclose(decoded, joints, atol=1e-4)
    np.testing.assert_allclose(joints[4], p0, atol=1e-4)
    np.testing.assert_allclose(joints[30], p1, atol=1e-4)
    frames = sorted(f for st in sample["stages"] for f in st["frames"])
    assert frames == [f for f in range(40) if f not in (4, 30)]
    assert all(k["max_joint_error"] < 1e-4 for k in sample["keyframes"])
    # The service's partition is the Python one.
    from pmg.partition import stage_of_frames
    stage = stage_of_frames(40, [4, 30], 3)
    for st in sample["stages"]:
        assert all(stage[f] == st["stage"] for f in st["frames"])
    # The given frames' features are the Python keyframe encoding.
    _, _, enc = M.encode_keyframes([(4, p0), (30, p1)], b.mean, b.std, b.manifest["keyframe"]["contact_height"])
    norm = (feats[[4, 30]] - b.mean) / b.std
    np.testing.assert_allclose(norm[:, M.GIVEN_DIMS], enc[:, M.GIVEN_DIMS], atol=1e-3)


def test_same_seed_same_motion_and_bad_input_is_named(server):
    req = {"text": "a person waves the right hand", "frames": 40, "steps": 3, "seed": 5}
    s1, b1 = _call(server + "/v1/generate", req)
    s2, b2 = _call(server + "/v1/generate", req)
    assert s1 == s2 == 200
    assert b1["samples"][0]["joints"] == b2["samples"][0]["joints"]
    s3, b3 = _call(server + "/v1/generate", {**req, "seed": 6})
    assert s3 == 200 and b3["samples"][0]["joints"] != b1["samples"][0]["joints"]
    status, err = _call(server + "/v1/generate", {**req, "frames": 100000})
    assert status == 400 and err["field"] == "frames"


def test_rotations_and_foot_lock_off_match_python(server):
    """`formats: ["rotations"]` returns pmg.output's rotations and `foot_lock: false`
    its unlocked joints; keyframes are met either way."""
    req, p0, p1 = _keyframed_request(formats=["joints", "features", "rotations"], foot_lock=False)
    status, body = _call(server + "/v1/generate", req)
    assert status == 200, body
    sample = body["samples"][0]
    rot = np.asarray(sample["rotations"], dtype=np.float64)
    assert rot.shape == (40, 22, 4)
    np.testing.assert_allclose(np.linalg.norm(rot, axis=-1), 1.0, atol=1e-5)
    feats = np.asarray(sample["features"], dtype=np.float32)
    given = np.isin(np.arange(40), [4, 30])
    ref = output(feats, given, M.canonical_transform([p0, p1]), foot_lock=False)
    np.testing.assert_allclose(np.asarray(sample["joints"]), ref.joints, atol=1e-4)
    np.testing.assert_allclose(rot, ref.rotations, atol=1e-4)
    assert all(k["max_joint_error"] < 1e-4 for k in sample["keyframes"])
    only = {**req, "formats": ["rotations"]}
    status, body = _call(server + "/v1/generate", only)
    assert status == 200, body
    assert "joints" not in body["samples"][0]
    np.testing.assert_allclose(np.asarray(body["samples"][0]["rotations"]), rot, atol=1e-6)


def test_a_foot_lock_that_is_not_a_boolean_is_named(server):
    """A wrong type is a schema error (422, as for every field), naming `foot_lock`."""
    req, _, _ = _keyframed_request()
    status, err = _call(server + "/v1/generate", {**req, "foot_lock": "yes"})
    assert status == 422, err
    assert err["type"] == "schema_mismatch" and err["field"] == "foot_lock"
    assert "boolean" in err["error"]


# -- BVH and glb files (formats "bvh", "glb", "glb_bones") ---------------------------------

FILE_FORMATS = ("bvh", "glb", "glb_bones")


def _turned(pose: np.ndarray, yaw: float, shift: tuple[float, float]) -> list:
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    root = pose[0] * [1, 0, 1]
    return ((pose - root) @ rot.T + root + np.array([shift[0], 0.0, shift[1]])).tolist()


def _file_requests() -> dict[str, dict]:
    """Text only; a turn through 180 degrees; walking backwards (facing +Z, going -Z)."""
    pose = _world_pose("walk", 3).astype(np.float64)
    base = {"text": "a person walks forward", "frames": 40, "steps": 3, "stages": 3, "seed": 7,
            "formats": ["joints", *FILE_FORMATS]}
    face = -M.facing_yaw(pose[None])[0]  # turns the pose to face +Z
    return {
        "text_only": base,
        "turn_180": {**base, "text": "a person turns around", "keyframes": [
            {"frame": 0, "joints": _turned(pose, face, (0, 0))},
            {"frame": 39, "joints": _turned(pose, face + np.pi, (0, 0))}]},
        "backwards": {**base, "text": "a person walks backwards", "keyframes": [
            {"frame": 0, "joints": _turned(pose, face, (0, 0))},
            {"frame": 39, "joints": _turned(pose, face, (0, -2.0))}]},
    }


@pytest.fixture(scope="module")
def file_responses(server, tmp_path_factory):
    """name -> (the sample's joints, {format: file path}) of each of `_file_requests`."""
    import base64

    d = tmp_path_factory.mktemp("files")
    out = {}
    for name, req in _file_requests().items():
        status, body = _call(server + "/v1/generate", req)
        assert status == 200, body
        sample = body["samples"][0]
        paths = {}
        for fmt in FILE_FORMATS:
            path = d / (f"{name}.bvh" if fmt == "bvh" else f"{name}-{fmt}.glb")
            if fmt == "bvh":
                path.write_text(sample["bvh"])
            else:
                path.write_bytes(base64.b64decode(sample[fmt]))
            paths[fmt] = path
        out[name] = (np.asarray(sample["joints"], np.float64), paths)
    return out


def test_files_read_back_to_the_joints(file_responses):
    """pmg's own readers (pmg.bvh for BVH; the glb node hierarchy) give the JSON joints back."""
    from pmg import bvh_writer, gltf_writer

    for name, (joints, paths) in file_responses.items():
        np.testing.assert_allclose(bvh_writer.bvh_joints(paths["bvh"].read_text()), joints, atol=1e-4,
                                   err_msg=name)
        for fmt in ("glb", "glb_bones"):
            np.testing.assert_allclose(gltf_writer.glb_joints(paths[fmt].read_bytes()), joints, atol=1e-4,
                                       err_msg=f"{name} {fmt}")


def test_the_turn_and_the_walk_backwards_do_turn_and_go_backwards(file_responses):
    """The requests test what they say: the keyframes' facings differ by 180 degrees, and
    the backwards walk ends 2 m behind where it starts, facing forward."""
    j_turn = file_responses["turn_180"][0]
    yaw = M.facing_yaw(j_turn[[0, -1]].astype(np.float32))
    assert abs(abs(np.angle(np.exp(1j * (yaw[1] - yaw[0])))) - np.pi) < 1e-3
    j_back = file_responses["backwards"][0]
    assert j_back[-1, 0, 2] - j_back[0, 0, 2] < -1.9


def test_blender_imports_the_files_with_the_same_joints(file_responses):
    from blender_check import blender_evaluate_many, have_blender, to_pmg_order

    if not have_blender():
        if os.environ.get("PMG_REQUIRE_BLENDER") == "1":
            pytest.fail("Blender not found; PMG_REQUIRE_BLENDER=1 requires it (scripts/test.sh installs it)")
        pytest.skip("Blender not found")
    keys = [(name, fmt) for name in file_responses for fmt in FILE_FORMATS]
    results = blender_evaluate_many([file_responses[n][1][f] for n, f in keys])
    for (name, fmt), r in zip(keys, results):
        joints = file_responses[name][0]
        err = np.abs(to_pmg_order(r) - joints).max()
        print(f"Blender vs the JSON joints, {name} {fmt}: max {err * 1e3:.4f} mm")  # pytest -s shows it
        assert r["frames"] == len(joints) and err <= 1e-3, f"{name} {fmt}: {err * 1e3:.3f} mm"


def test_gltf_validator_reports_no_errors(file_responses):
    validate = ROOT / "tests" / "gltf_validate.mjs"
    node_modules = ROOT / "server" / "web" / "node_modules" / "gltf-validator"
    if not node_modules.is_dir():
        if os.environ.get("PMG_REQUIRE_GLTF_VALIDATOR") == "1":
            pytest.fail(f"{node_modules} missing: `npm ci --prefix server/web` (scripts/test.sh runs it)")
        pytest.skip("gltf-validator not installed")
    files = [str(p[f]) for _, p in file_responses.values() for f in ("glb", "glb_bones")]
    r = subprocess.run(["node", str(validate), *files], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    report = json.loads(r.stdout)
    for f in files:
        assert report[f]["errors"] == 0 and report[f]["warnings"] == 0, (f, report[f])


def test_a_file_format_returns_the_file_itself(server):
    """`?format=bvh` or `Accept: application/x-bvh` (glb: model/gltf-binary) answer with the
    file, as downloaded, the same as the JSON's."""
    import base64

    req = {**_file_requests()["turn_180"], "formats": ["joints", "bvh", "glb"]}
    status, body = _call(server + "/v1/generate", req)
    assert status == 200, body
    for how, fmt, ctype in (("query", "bvh", "application/x-bvh"), ("accept", "bvh", "application/x-bvh"),
                            ("query", "glb", "model/gltf-binary"), ("accept", "glb", "model/gltf-binary")):
        url = server + "/v1/generate" + (f"?format={fmt}" if how == "query" else "")
        headers = {"Content-Type": "application/json", **({"Accept": ctype} if how == "accept" else {})}
        r = urllib.request.Request(url, data=json.dumps(req).encode(), headers=headers)
        with urllib.request.urlopen(r, timeout=120) as resp:
            assert resp.status == 200 and resp.headers["Content-Type"].startswith(ctype), (how, fmt)
            assert "attachment" in resp.headers["Content-Disposition"]
            data = resp.read()
        want = body["samples"][0]["bvh"].encode() if fmt == "bvh" else base64.b64decode(body["samples"][0]["glb"])
        assert data == want, (how, fmt)


def test_bad_format_names_are_refused_with_the_allowed_values(server):
    req = {"text": "a person walks", "frames": 40, "steps": 3, "formats": ["joints", "fbx"]}
    status, err = _call(server + "/v1/generate", req)
    assert status == 400 and err["field"] == "formats[1]"
    for name in ("joints", "features", "rotations", "bvh", "glb", "glb_bones"):
        assert f'"{name}"' in err["error"]
    status, err = _call(server + "/v1/generate?format=fbx", {**req, "formats": None})
    assert status == 400 and err["field"] == "format", err
    assert '"bvh"' in err["error"] and '"glb"' in err["error"]
    status, err = _call(server + "/v1/generate?format=bvh", {**req, "formats": None, "samples": 2})
    assert status == 400 and err["field"] == "samples", err
