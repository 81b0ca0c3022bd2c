"""The service's BVH and glb files as Blender reads them: headless Blender (Debian
package ``blender``) imports each file written by ``pmg.bvh_writer.write_bvh`` and
``pmg.gltf_writer.write_glb`` (skinned, and bones only) and the bone heads (or node
positions) it evaluates, frame by frame, are the motion's joints to 1 mm (after undoing Blender's
Y-up -> Z-up turn). The motions are those of models/tests/test_bvh_writer.py: a walk, a
180-degree turn, walking backwards, backwards while turning -200 degrees, and a growing
skeleton (position channels on every joint).

All files go through one Blender process (its start-up is about 2 s). Without Blender the
tests skip, or fail where ``PMG_REQUIRE_BLENDER=1`` (scripts/test.sh sets it).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))  # blender_check, next to this file

from blender_check import blender_evaluate_many, have_blender, to_pmg_order  # noqa: E402
from pmg import bvh_writer, gltf_writer, skeleton  # noqa: E402
from pmg.data import synth_clip, turning  # noqa: E402
from pmg.motion import PARENTS  # noqa: E402

TOLERANCE_M = 1e-3


def _walk(n: int = 60, seed: int = 3) -> np.ndarray:
    joints, _ = synth_clip("walk", n - 1, np.random.default_rng(seed))
    return joints.astype(np.float64)




def _growing() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    p = _walk(40)
    a = skeleton.skeleton_offsets(p[0])
    off = np.stack([a * (1.0 + 0.2 * t / 39) for t in range(40)])  # the character grows 20 %
    q = skeleton.inverse_kinematics(p)
    return skeleton.forward_kinematics(q, p[:, 0], off), q, off


def _motions() -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    p = _walk()
    return {
        "walk": skeleton.rebuild_on_first_frame(p),
        "turn_180": skeleton.rebuild_on_first_frame(turning(p, 180.0)),
        "backwards": skeleton.rebuild_on_first_frame(turning(p[::-1], 0.0)),  # facing +Z, going -Z
        "backwards_turning": skeleton.rebuild_on_first_frame(turning(p[::-1], -200.0)),
        "growing_skeleton": _growing(),
    }


MOTIONS = ("walk", "turn_180", "backwards", "backwards_turning", "growing_skeleton")


def _need_blender() -> None:
    if not have_blender():
        msg = ("Blender not found (`blender` on PATH or PMG_BLENDER): install the Debian package "
               "`blender` (scripts/test.sh does)")
        if os.environ.get("PMG_REQUIRE_BLENDER") == "1":
            pytest.fail(msg + "; PMG_REQUIRE_BLENDER=1 requires it")
        pytest.skip(msg)


KINDS = ("bvh", "glb", "glb_bones")


def _write(kind: str, joints: np.ndarray, q: np.ndarray, off: np.ndarray, path: Path) -> None:
    if kind == "bvh":
        path.write_text(bvh_writer.write_bvh(joints, q, off))
    else:
        path.write_bytes(gltf_writer.write_glb(joints, q, off, mesh=kind == "glb"))


@pytest.fixture(scope="module")
def blender_results(tmp_path_factory):
    """(motion, kind) -> (motion (joints, rotations, offsets), Blender's result) for every
    motion in every file kind, all through one Blender process."""
    _need_blender()
    d = tmp_path_factory.mktemp("files")
    motions = _motions()
    assert tuple(motions) == MOTIONS
    keys, paths = [], []
    for name, (joints, q, off) in motions.items():
        for kind in KINDS:
            path = d / (f"{name}.bvh" if kind == "bvh" else f"{name}{'' if kind == 'glb' else '-bones'}.glb")
            _write(kind, joints, q, off, path)
            keys.append((name, kind))
            paths.append(path)
    results = blender_evaluate_many(paths)
    return {key: (motions[key[0]], r) for key, r in zip(keys, results)}


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("motion", MOTIONS)
def test_blender_evaluates_the_motions_joints(blender_results, motion, kind):
    (joints, _, off), result = blender_results[(motion, kind)]
    assert result["frames"] == len(joints)
    got = to_pmg_order(result)
    err = np.abs(got - joints).max(axis=(0, 2))  # per joint, over frames and axes
    worst = int(err.argmax())
    assert err.max() <= TOLERANCE_M, (
        f"{motion} ({kind}): Blender's joints differ by up to {err.max() * 1e3:.3f} mm "
        f"(worst {bvh_writer.BVH_NAMES[worst]}, frame {int(np.abs(got - joints)[:, worst].max(-1).argmax())})")


def test_blender_builds_the_skeleton_of_the_bvh_file(blender_results):
    """22 bones named and parented as the BVH joints (End Sites make no bones of their own);
    at rest each bone's head is its joint and each leaf bone's tail its End Site."""
    (joints, _, off), r = blender_results[("walk", "bvh")]
    names, parents = r["names"], r["parents"]
    assert sorted(names) == sorted(bvh_writer.BVH_NAMES)
    for j, n in enumerate(bvh_writer.BVH_NAMES):
        want = None if PARENTS[j] < 0 else bvh_writer.BVH_NAMES[PARENTS[j]]
        assert parents[names.index(n)] == want, n
    rest = skeleton.forward_kinematics(np.tile([1.0, 0, 0, 0], (1, 22, 1)), np.zeros((1, 3)), off[:1])[0]
    heads = np.asarray(r["rest_heads"])[[names.index(n) for n in bvh_writer.BVH_NAMES]]
    tails = np.asarray(r["rest_tails"])[[names.index(n) for n in bvh_writer.BVH_NAMES]]
    np.testing.assert_allclose(heads, rest, atol=1e-5)
    for j in range(22):
        if not any(PARENTS[c] == j for c in range(22)):  # a leaf: its End Site
            end = skeleton.REST_DIRECTIONS[j] * 0.5 * np.linalg.norm(off[0, j])
            np.testing.assert_allclose(tails[j], rest[j] + end, atol=1e-5, err_msg=bvh_writer.BVH_NAMES[j])


def test_a_bad_file_fails_with_blenders_message(tmp_path):
    _need_blender()
    bad = tmp_path / "bad.bvh"
    bad.write_text("not a BVH\n")
    with pytest.raises(RuntimeError, match="This is not a BVH file"):
        blender_evaluate_many([bad])
