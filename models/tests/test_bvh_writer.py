"""pmg.bvh_writer: the BVH files of the service's motions, read back by pmg.bvh (an
independent reader) to the same joints, for every facing."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from pmg import bvh, bvh_writer, skeleton
from pmg.data import synth_clip, turning


def _walk(n: int = 60, seed: int = 3) -> np.ndarray:
    joints, _ = synth_clip("walk", n - 1, np.random.default_rng(seed))
    return joints.astype(np.float64)




@pytest.mark.parametrize("motion", ["walk", "turn_180", "spin_400", "backwards", "backwards_turning"])
def test_round_trip_gives_back_the_joints(motion):
    p = _walk()
    p = {
        "walk": p,
        "turn_180": turning(p, 180.0),
        "spin_400": turning(p, 400.0),
        "backwards": turning(p[::-1], 0.0),  # the walk played backwards: facing +Z, going -Z
        "backwards_turning": turning(p[::-1], -200.0),
    }[motion]
    joints, q, off = skeleton.rebuild_on_first_frame(p)
    text = bvh_writer.write_bvh(joints, q, off)
    np.testing.assert_allclose(bvh_writer.bvh_joints(text), joints, atol=1e-5)
    b = bvh.parse_bvh(text)
    assert b.num_frames == len(p) and abs(b.frame_time - 0.05) < 1e-9
    assert b.joint_names == [bvh_writer.BVH_NAMES[j] for j in bvh_writer.BVH_ORDER]
    assert len(b.joints[0].channels) == 6 and all(len(j.channels) == 3 for j in b.joints[1:] if not j.is_end_site)


def test_angles_are_continuous_through_a_full_turn():
    joints, q, off = skeleton.rebuild_on_first_frame(turning(_walk(), 400.0))
    b = bvh.parse_bvh(bvh_writer.write_bvh(joints, q, off))
    yaw = b.channel("Hips", "Yrotation")
    assert yaw.max() - yaw.min() > 360.0  # not wrapped back into (-180, 180]
    assert np.abs(np.diff(b.motion[:, 3:], axis=0)).max() < 45.0  # no 360-degree jumps


def test_a_skeleton_that_changes_gets_position_channels_and_still_round_trips():
    p = _walk(40)
    a = skeleton.skeleton_offsets(p[0])
    off = np.stack([a * (1.0 + 0.2 * t / 39) for t in range(40)])  # the character grows 20 %
    q = skeleton.inverse_kinematics(p)
    joints = skeleton.forward_kinematics(q, p[:, 0], off)
    text = bvh_writer.write_bvh(joints, q, off)
    b = bvh.parse_bvh(text)
    assert all(len(j.channels) == 6 for j in b.joints if not j.is_end_site)
    np.testing.assert_allclose(bvh_writer.bvh_joints(text), joints, atol=1e-5)


@pytest.mark.parametrize("order", ["".join(o) for o in itertools.permutations("XYZ")])
def test_euler_decomposition_inverts_pmg_bvh_composition(order):
    rng = np.random.default_rng(0)
    ang = rng.uniform(-179, 179, (500, 3))
    ang[:, 1] = rng.uniform(-89, 89, 500)
    m = bvh.euler_to_matrix(ang, order)
    np.testing.assert_allclose(np.degrees(bvh_writer.matrix_to_euler(m, order)), ang, atol=1e-9)
    lock = bvh.euler_to_matrix([[30.0, 90.0, 0.0]], order)  # gimbal lock: still the same rotation
    back = bvh.euler_to_matrix(np.degrees(bvh_writer.matrix_to_euler(lock, order)), order)
    np.testing.assert_allclose(back, lock, atol=1e-9)


def test_bad_shapes_are_refused():
    with pytest.raises(ValueError, match="write_bvh"):
        bvh_writer.write_bvh(np.zeros((3, 22, 3)), np.zeros((2, 22, 4)), np.zeros((3, 22, 3)))


# -- glb (pmg.gltf_writer) ---------------------------------------------------------------


@pytest.mark.parametrize("mesh", [True, False])
@pytest.mark.parametrize("motion", ["turn_180", "backwards"])
def test_glb_round_trip_gives_back_the_joints(motion, mesh):
    from pmg import gltf_writer

    p = _walk()
    p = turning(p, 180.0) if motion == "turn_180" else p[::-1]
    joints, q, off = skeleton.rebuild_on_first_frame(p)
    data = gltf_writer.write_glb(joints, q, off, mesh=mesh)
    np.testing.assert_allclose(gltf_writer.glb_joints(data), joints, atol=1e-5)
    gltf, binary = gltf_writer.read_glb(data)
    assert len(data) % 4 == 0 and gltf["asset"]["version"] == "2.0"
    assert ("skins" in gltf) == mesh and ("meshes" in gltf) == mesh


def test_glb_with_a_changing_skeleton_animates_the_offsets():
    from pmg import gltf_writer

    p = _walk(30)
    a = skeleton.skeleton_offsets(p[0])
    off = np.stack([a * (1.0 + 0.2 * t / 29) for t in range(30)])
    q = skeleton.inverse_kinematics(p)
    joints = skeleton.forward_kinematics(q, p[:, 0], off)
    np.testing.assert_allclose(gltf_writer.glb_joints(gltf_writer.write_glb(joints, q, off)), joints, atol=1e-5)
