"""The output stages (pmg.decode, pmg.skeleton, pmg.footlock, pmg.output) on hand-made
features and poses whose answers are known."""

from __future__ import annotations

import numpy as np
import pytest

from pmg import decode, footlock, skeleton
from pmg.data import synth_clip
from pmg.motion import PMG_DIM, REFERENCE_BONE_LENGTHS, bone_lengths, keyframe_raw267
from pmg.output import canonical_joints


def _pose(seed: int = 4, frame: int = 10) -> np.ndarray:
    joints, _ = synth_clip("walk", 40, np.random.default_rng(seed))
    return joints[frame].astype(np.float64)


def _raw_still(n: int, pose: np.ndarray) -> np.ndarray:
    """Features of a motion that holds ``pose`` (at the origin, its own facing)."""
    raw = np.repeat(keyframe_raw267(pose[None].astype(np.float32)).astype(np.float64), n, axis=0)
    raw[:, 7] = pose[0, 1]  # the HumanML3D root height channel
    return raw


def test_constant_velocity_text_only_is_a_straight_line_from_the_origin():
    n = 30
    raw = _raw_still(n, _pose())
    raw[:, 4] = 0.0
    raw[:, 5:7] = [0.0, 0.05]  # 5 cm per frame forward in the facing frame
    phi, root, _ = decode.decode_root(raw, np.zeros(n, bool))
    np.testing.assert_allclose(phi, 0.0)
    np.testing.assert_allclose(root[:, 0], 0.0, atol=1e-12)
    np.testing.assert_allclose(root[:, 2], 0.05 * np.arange(n), atol=1e-12)


def test_constant_turn_rate_integrates_the_yaw():
    n = 20
    raw = _raw_still(n, _pose())
    raw[:, 4] = 0.01  # half the yaw change per frame (HumanML3D)
    raw[:, 5:7] = 0.0
    phi, root, _ = decode.decode_root(raw, np.zeros(n, bool))
    np.testing.assert_allclose(phi, 0.02 * np.arange(n), atol=1e-12)
    np.testing.assert_allclose(root[:, [0, 2]], 0.0, atol=1e-12)


def test_anchoring_meets_both_given_frames_and_spreads_the_mismatch_linearly():
    n = 21
    raw = _raw_still(n, _pose())
    raw[:, 4] = 0.0
    raw[:, 5:7] = [0.0, 0.1]  # the model says 10 cm per frame: 2 m over 20 frames
    given = np.zeros(n, bool)
    given[[0, 20]] = True
    raw[0, 0:4] = [0.0, 0.0, 0.9, 0.0]
    raw[20, 0:4] = [0.3, 1.0, 0.8, 1.0]  # but frame 20 is given at (1, 1), turned 0.3 rad
    phi, root, shift = decode.decode_root(raw, given)
    assert phi[20] == pytest.approx(0.3, abs=1e-12)
    np.testing.assert_allclose(root[20, [0, 2]], [1.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(phi, 0.3 * np.arange(n) / 20, atol=1e-12)
    # heights: the model's 0.9-ish channel shifted to each given frame's height, linear between
    assert root[0, 1] == pytest.approx(0.9) and root[20, 1] == pytest.approx(0.8)
    np.testing.assert_allclose(np.diff(root[:, 1]), -0.1 / 20, atol=1e-12)
    # the path is smooth: the correction is linear, so second differences stay small
    acc = np.linalg.norm(np.diff(root[:, [0, 2]], 2, axis=0), axis=-1)
    assert acc.max() < 0.01


def test_wrap_takes_the_short_way_round():
    n = 11
    raw = _raw_still(n, _pose())
    raw[:, 4:7] = 0.0
    given = np.zeros(n, bool)
    given[[0, 10]] = True
    raw[0, 0], raw[10, 0] = 3.0, -3.0  # 0.28 rad apart across +-pi, not 6 rad
    phi, _, _ = decode.decode_root(raw, given)
    assert abs(phi[10] - phi[0]) < 0.3


def test_known_runs_are_decoded_from_their_own_given_frame():
    n = 20
    raw = _raw_still(n, _pose())
    raw[:, 4] = 0.0
    raw[:, 5:7] = [0.0, 0.1]
    given = np.zeros(n, bool)
    given[[2, 15]] = True
    raw[15, 0:4] = [0.0, 5.0, 0.9, 5.0]
    known = np.zeros(n, bool)
    known[0:5] = known[13:18] = True
    phi, root, _ = decode.decode_root(raw, given, known)
    assert np.all(root[~known] == 0)
    np.testing.assert_allclose(root[16, [0, 2]], [5.0, 5.1], atol=1e-12)  # forward from 15
    np.testing.assert_allclose(root[13, [0, 2]], [5.0, 4.8], atol=1e-12)  # backwards from 15
    with pytest.raises(ValueError, match="given frame must be known"):
        decode.decode_root(raw, given, np.zeros(n, bool))


def test_fk_of_ik_gives_back_a_rigid_pose():
    joints, _ = synth_clip("walk", 40, np.random.default_rng(1))
    p = joints.astype(np.float64)
    lens = bone_lengths(p)
    q = skeleton.inverse_kinematics(p)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(skeleton.forward_kinematics(q, p[:, 0], lens), p, atol=1e-9)
    # the root rotation is a yaw, and joint 0's quaternion turns +Z to the body's forward
    assert np.allclose(q[:, 0, [1, 3]], 0.0)


def test_rebuild_fixes_the_bone_lengths_and_keeps_the_directions():
    rng = np.random.default_rng(0)
    p = np.repeat(_pose()[None], 8, axis=0) + rng.normal(0, 0.02, (8, 22, 3))  # stretchy bones
    lens = np.broadcast_to(REFERENCE_BONE_LENGTHS, (8, 22))
    out, _ = skeleton.rebuild(p, lens)
    np.testing.assert_allclose(bone_lengths(out)[:, 1:], lens[:, 1:], atol=1e-9)
    from pmg.motion import PARENTS

    for j in range(1, 22):
        a = out[:, j] - out[:, PARENTS[j]]
        b = p[:, j] - p[:, PARENTS[j]]
        cos = np.sum(a * b, -1) / np.linalg.norm(a, axis=-1) / np.linalg.norm(b, axis=-1)
        assert cos.min() > 1 - 1e-9


def test_bone_lengths_follow_the_keyframes():
    a, b = _pose(), _pose() * 1.1
    lens = skeleton.frame_bone_lengths(11, [(2, a), (8, b)])
    np.testing.assert_allclose(lens[0], bone_lengths(a))
    np.testing.assert_allclose(lens[5], 0.5 * (bone_lengths(a) + bone_lengths(b)))
    np.testing.assert_allclose(lens[10], bone_lengths(b))
    np.testing.assert_allclose(skeleton.frame_bone_lengths(3, [])[1], REFERENCE_BONE_LENGTHS)


def test_two_bone_ik_keeps_the_lengths_and_reaches_the_target():
    hip, knee = np.array([0.1, 0.9, 0.0]), np.array([0.1, 0.5, 0.05])
    target = np.array([0.2, 0.15, 0.1])
    k, a = footlock.two_bone_ik(hip, knee, target, 0.4, 0.42)
    assert np.linalg.norm(k - hip) == pytest.approx(0.4)
    assert np.linalg.norm(a - k) == pytest.approx(0.42)
    np.testing.assert_allclose(a, target, atol=1e-12)
    far = np.array([0.1, -1.0, 0.0])  # out of reach: the leg straightens towards it
    k, a = footlock.two_bone_ik(hip, knee, far, 0.4, 0.42)
    assert np.linalg.norm(a - hip) == pytest.approx(0.82, rel=1e-5)


def test_foot_lock_pins_a_sliding_foot_and_never_moves_a_given_frame():
    n = 20
    pose = _pose()
    lens = np.broadcast_to(bone_lengths(pose), (n, 22)).copy()
    joints = np.repeat(pose[None], n, axis=0)
    joints[:, :, 0] += 0.01 * np.arange(n)[:, None]  # the whole body slides 1 cm per frame
    contact = np.zeros((n, 4))
    contact[4:14, 1] = 1.0  # left foot (ball) in contact for frames 4..13
    given = np.zeros(n, bool)
    given[9] = True
    out = footlock.lock_feet(joints, contact, given, lens)
    np.testing.assert_array_equal(out[9], joints[9])  # the given frame
    # inside the span the left foot stays at the given frame's position (it holds one);
    # 4 frames away the straight synthetic leg runs out of reach by a fraction of a mm
    inside = [t for t in range(4, 14) if t != 9]
    pinned = np.repeat(joints[9, 10][None, [0, 2]], len(inside), 0)
    np.testing.assert_allclose(out[inside, 10][:, [0, 2]], pinned, atol=1e-3)
    near = [t for t in range(7, 12) if t != 9]
    np.testing.assert_allclose(out[near, 10][:, [0, 2]], pinned[: len(near)], atol=1e-9)
    before = joints[inside, 10][:, [0, 2]]
    assert np.abs(before - pinned).max() > 0.04  # it did slide before
    np.testing.assert_allclose(bone_lengths(out)[:, 1:], lens[:, 1:], atol=1e-9)  # still rigid
    np.testing.assert_array_equal(out[:, 11], joints[:, 11])  # the right foot had no contact
    np.testing.assert_array_equal(out[0], joints[0])  # beyond the blend: untouched


def test_output_meets_keyframes_and_is_rigid():
    joints, _ = synth_clip("walk", 40, np.random.default_rng(4))
    n = 40
    joints = joints[:n]
    rng = np.random.default_rng(1)
    raw = rng.normal(0, 0.05, (n, PMG_DIM))
    raw[:, 8:71] = keyframe_raw267(joints.astype(np.float32))[:, 8:71] + rng.normal(0, 0.02, (n, 63))
    raw[:, 7] = 0.9
    raw[:, 263:267] = rng.random((n, 4))
    given = np.zeros(n, bool)
    for f in (3, 30):
        raw[f] = keyframe_raw267(joints[f:f + 1].astype(np.float32))[0]
        given[f] = True
    out = canonical_joints(raw, given)
    for f in (3, 30):
        np.testing.assert_allclose(out[f], joints[f], atol=1e-5)
    lens = bone_lengths(out)[:, 1:]
    np.testing.assert_allclose(lens, np.repeat(bone_lengths(joints[3])[None, 1:], n, 0), atol=1e-5)
