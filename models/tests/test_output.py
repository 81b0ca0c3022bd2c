"""The output stages (pmg.decode, pmg.smooth, pmg.skeleton, pmg.floor, pmg.footlock, pmg.output) on hand-made
features and poses whose answers are known."""

from __future__ import annotations

import numpy as np
import pytest

from pmg import decode, floor, footlock, skeleton, smooth
from pmg.data import synth_clip
from pmg.motion import PMG_DIM, REFERENCE_BONE_LENGTHS, bone_lengths, keyframe_raw267
from pmg.output import canonical_joints
from shared_folder import SHARED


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


def test_fk_of_ik_gives_back_any_pose_on_its_own_offsets():
    joints, _ = synth_clip("walk", 40, np.random.default_rng(1))
    rng = np.random.default_rng(2)
    p = joints.astype(np.float64) + rng.normal(0, 0.02, joints.shape)  # not rigid at all
    q = skeleton.inverse_kinematics(p)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-12)
    offsets = np.stack([skeleton.skeleton_offsets(f) for f in p])
    np.testing.assert_allclose(skeleton.forward_kinematics(q, p[:, 0], offsets), p, atol=1e-9)
    # joints without a child keep their parent's rotation
    for leaf in (10, 11, 15, 20, 21):
        np.testing.assert_allclose(np.abs(q[:, leaf, 0]), 1.0, atol=1e-12)


def test_rest_pose_is_a_t_pose_facing_plus_z_with_identity_rotations():
    ident = np.tile([1.0, 0.0, 0.0, 0.0], (1, 22, 1))
    rest = skeleton.forward_kinematics(ident, np.zeros((1, 3)), skeleton.REFERENCE_SKELETON)[0]
    assert rest[4, 1] < rest[1, 1] and rest[7, 1] < rest[4, 1]  # legs down
    assert rest[15, 1] > rest[12, 1] > rest[9, 1] > rest[0, 1]  # spine, neck, head up
    assert rest[20, 0] > rest[18, 0] > rest[16, 0] > 0 > rest[17, 0] > rest[19, 0] > rest[21, 0]  # arms out
    assert rest[10, 2] > rest[7, 2]  # feet forward
    np.testing.assert_allclose(skeleton.inverse_kinematics(rest[None]), ident, atol=1e-12)


def test_rebuild_makes_pelvis_and_chest_rigid_and_keeps_the_bone_directions():
    rng = np.random.default_rng(0)
    p = np.repeat(_pose()[None], 8, axis=0) + rng.normal(0, 0.02, (8, 22, 3))  # stretchy bones
    off = np.broadcast_to(skeleton.REFERENCE_SKELETON, (8, 22, 3))
    out, _ = skeleton.rebuild(p, off)
    ref_lengths = skeleton.bone_lengths(skeleton.REFERENCE_SKELETON)
    np.testing.assert_allclose(ref_lengths, REFERENCE_BONE_LENGTHS, atol=1e-4)
    np.testing.assert_allclose(bone_lengths(out), np.broadcast_to(ref_lengths, (8, 22)), atol=1e-9)
    for t in range(8):  # every frame has the reference skeleton's offsets, bodies included
        np.testing.assert_allclose(skeleton.skeleton_offsets(out[t]), skeleton.REFERENCE_SKELETON, atol=1e-9)
    from pmg.motion import PARENTS

    for j in range(1, 22):
        if j in skeleton.BODY_CHILDREN:
            continue
        a = out[:, j] - out[:, PARENTS[j]]
        b = p[:, j] - p[:, PARENTS[j]]
        cos = np.sum(a * b, -1) / np.linalg.norm(a, axis=-1) / np.linalg.norm(b, axis=-1)
        assert cos.min() > 1 - 1e-9


GOLDEN_JOINTS = SHARED / "data" / "humanml3d" / "HumanML3D" / "new_joints" / "012314.npy"


@pytest.mark.skipif(not GOLDEN_JOINTS.is_file(), reason=f"golden clip not found: {GOLDEN_JOINTS}")
def test_reference_skeleton_is_the_golden_clips():
    p = np.load(GOLDEN_JOINTS).astype(np.float64)
    for t in (0, 60, 169):  # HumanML3D's pelvis and chest are rigid bodies: one skeleton for all frames
        np.testing.assert_allclose(skeleton.skeleton_offsets(p[t]), skeleton.REFERENCE_SKELETON, atol=2e-5)


def test_offsets_follow_the_keyframes():
    a, b = _pose(), _pose() * 1.1
    off = skeleton.frame_offsets(11, [(2, a), (8, b)])
    oa, ob = skeleton.skeleton_offsets(a), skeleton.skeleton_offsets(b)
    np.testing.assert_allclose(off[0], oa)
    np.testing.assert_allclose(off[5], 0.5 * (oa + ob))
    np.testing.assert_allclose(off[10], ob)
    np.testing.assert_allclose(skeleton.bone_lengths(oa), bone_lengths(a), atol=1e-12)
    np.testing.assert_allclose(skeleton.frame_offsets(3, [])[1], skeleton.REFERENCE_SKELETON)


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


def _sliding(n: int, per_frame: float) -> tuple[np.ndarray, np.ndarray]:
    """(joints [n, 22, 3], bone lengths [n, 22]): the test pose, the whole body sliding
    ``per_frame`` metres along X each frame (its legs straight: they reach no farther)."""
    pose = _pose()
    joints = np.repeat(pose[None], n, axis=0)
    joints[:, :, 0] += per_frame * np.arange(n)[:, None]
    return joints, np.broadcast_to(bone_lengths(pose), (n, 22)).copy()


def test_foot_lock_pins_a_sliding_foot_and_never_moves_a_given_frame():
    n = 30
    joints, lens = _sliding(n, 0.01)  # the whole body slides 1 cm per frame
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
    # the lock fades out over BRIDGE frames after the span's last frame (13): untouched after
    np.testing.assert_array_equal(out[13 + footlock.BRIDGE + 1:], joints[13 + footlock.BRIDGE + 1:])
    assert footlock.BRIDGE + 14 < n


def test_a_heel_in_contact_beside_a_pinned_ball_follows_it_and_alone_is_pinned():
    n = 30
    joints, lens = _sliding(n, 0.005)  # the whole body slides 5 mm per frame
    given = np.zeros(n, bool)
    given[[4, 24]] = True
    contact = np.zeros((n, 4))
    contact[2:28, 1] = 1.0  # the left ball in contact throughout, keyframes at both ends:
    contact[8:20, 0] = 1.0  # its pin is the keyframes' line, the track itself; the heel too
    out = footlock.lock_feet(joints, contact, given, lens)
    # the heel follows the ball, which is on its pin already between the keyframes: nothing
    # moves there; pinned on its own (at its mean over 8..19) it was 3 cm off the foot the
    # ball allows, and the foot turned
    np.testing.assert_allclose(out[4:25], joints[4:25], atol=1e-9)
    # the heel alone on the floor (the ball's channel off) is pinned at its mean XZ (the
    # body sliding 1 mm per frame: the synthetic leg is straight, and reaches no farther)
    joints, _ = _sliding(n, 0.001)
    contact[:, 1] = 0.0
    out = footlock.lock_feet(joints, contact, given, lens)
    mean = joints[8:20, 7][:, [0, 2]].mean(axis=0)
    np.testing.assert_allclose(out[8:20, 7][:, [0, 2]], np.repeat(mean[None], 12, 0), atol=1e-6)
    np.testing.assert_allclose(bone_lengths(out)[:, 1:], lens[:, 1:], atol=1e-9)


def test_a_span_next_to_a_given_frame_is_pinned_where_the_keyframe_has_the_foot():
    n = 30
    joints, lens = _sliding(n, 0.001)  # sliding 1 mm per frame (a straight leg)
    given = np.zeros(n, bool)
    given[5] = True
    contact = np.zeros((n, 4))
    contact[6:12, 1] = 1.0  # the left ball from the frame after the keyframe on
    out = footlock.lock_feet(joints, contact, given, lens)
    # at the keyframe's ball position, not at the span's mean 3.5 mm on
    np.testing.assert_allclose(out[6:12, 10][:, [0, 2]], np.repeat(joints[5:6, 10][:, [0, 2]], 6, 0), atol=1e-9)
    np.testing.assert_array_equal(out[5], joints[5])
    # one frame before a span counts the same
    contact[:] = 0.0
    contact[6:12, 1] = 1.0
    given[:] = False
    given[12] = True
    out = footlock.lock_feet(joints, contact, given, lens)
    np.testing.assert_allclose(out[6:12, 10][:, [0, 2]], np.repeat(joints[12:13, 10][:, [0, 2]], 6, 0), atol=1e-9)


def test_steps_are_cut_between_two_keyframes_whose_feet_stand_apart():
    """steps: per leg, ceil(d / STEP_MAX) swings of STEP_FRAMES frames between two given
    frames of one ball span (or next to it) standing more than STEP_MIN apart, each in its
    equal part of the gap where the model's ball moves farthest; none for a pair closer
    than STEP_MIN, a span with one given frame, or two given frames in different spans."""
    assert (footlock.STEP_MIN, footlock.STEP_MAX, footlock.STEP_FRAMES) == (0.10, 1.5, 8)
    assert (footlock.STEP_CYCLE, footlock.STEP_LEN_MIN, footlock.GLIDE_MAX) == (20, 0.3, 0.005)
    # step_count: one per 1.5 m, about one a second (none under 0.3 m for it), none for a
    # glide of 0.1 m/s or less
    assert footlock.step_count(2.0, 50) == 2
    assert footlock.step_count(2.0, 120) == 6
    assert footlock.step_count(0.9, 120) == 3
    assert footlock.step_count(4.0, 30) == 3
    assert footlock.step_count(0.5, 120) == 0
    assert footlock.step_count(0.17, 169) == 0
    n = 60
    joints = np.repeat(_pose()[None], n, axis=0)
    ball = joints[:, 10].copy()
    # the model's left ball: still, then 2 m forward over frames 10..50, fastest at 17 and 41
    speed = np.exp(-0.5 * ((np.arange(n) - 17.2) / 2.0) ** 2) + np.exp(-0.5 * ((np.arange(n) - 41.3) / 2.0) ** 2)
    joints[:, 10, 0] = ball[:, 0] + 2.0 * np.cumsum(speed) / speed.sum()
    contact = np.zeros((n, 4))
    contact[:, 1] = 1.0  # the left ball in contact throughout (the model's channel)
    contact[:, 3] = 1.0  # the right ball too: it does not move
    given = np.zeros(n, bool)
    given[[5, 55]] = True
    left, right = footlock.steps(contact, joints, given)
    assert right == []
    # 2 m: two steps, in 6..29 and 31..54 (the parts 5..30 and 30..55 less their ends)
    assert left == [(13, 21), (37, 45)]
    # a given frame just next to the span counts; one closer than STEP_MIN does not
    contact[:5, 1] = 0.0
    contact[56:, 1] = 0.0
    assert footlock.steps(contact, joints, given)[0] == [(13, 21), (37, 45)]
    given[:] = False
    given[[5, 9]] = True  # the ball still between them
    assert footlock.steps(contact, joints, given) == [[], []]
    # two given frames in two spans: the swing between them is the model's own
    given[:] = False
    given[[5, 55]] = True
    contact[28:32, 1] = 0.0
    assert footlock.steps(contact, joints, given)[0] == []
    # carve: both joints of the foot out of contact in a step
    contact = np.ones((n, 4))
    carved = footlock.carve(contact, [[(13, 21)], [(2, 5)]])
    assert (carved[13:21, :2] == 0).all() and (carved[2:5, 2:] == 0).all()
    assert carved.sum() == contact.sum() - 2 * 8 - 2 * 3


def test_a_foot_planted_at_two_keyframes_apart_steps_instead_of_gliding():
    """A ball in contact from one keyframe to the next 30 cm away: held at the first
    keyframe's position, one lifted step, held at the second's; before, its pin moved
    on the line between them and the foot glided along the floor the whole way."""
    n = 41
    level = -0.05
    pose = _pose()
    pose[[4, 5], 2] += 0.2  # knees forward: a bent leg that reaches the held foot
    pose[:, 1] += level - pose[[10, 11], 1].min()  # the lower ball on the floor
    joints = np.repeat(pose[None], n, axis=0)
    joints[:, :, 0] += 0.01 * np.arange(n)[:, None]  # the whole body slides 1 cm per frame
    lens = np.broadcast_to(bone_lengths(pose), (n, 22)).copy()
    given = np.zeros(n, bool)
    given[[5, 35]] = True
    contact = np.zeros((n, 4))
    contact[:, 1] = 1.0  # the left ball in contact throughout
    channels = contact.copy()
    found = footlock.steps(contact, joints, given)
    assert len(found[0]) == 1 and found[1] == []
    lo, hi = found[0][0]
    assert hi - lo == footlock.STEP_FRAMES and 6 <= lo and hi <= 34
    locked = footlock.lock_feet(joints, footlock.carve(contact, found), given, lens)
    out = footlock.lift_swings(locked, channels, given, lens, level, found)
    xz = out[:, 10][:, [0, 2]]
    np.testing.assert_allclose(xz[6:lo], np.repeat(joints[5:6, 10][:, [0, 2]], lo - 6, 0), atol=1e-9)
    np.testing.assert_allclose(xz[hi:35], np.repeat(joints[35:36, 10][:, [0, 2]], 35 - hi, 0), atol=1e-9)
    assert (np.diff(xz[lo - 1:hi + 1, 0]) > 0).all()  # the step goes forward all the way
    u = (np.arange(lo, hi) - lo + 1) / (hi - lo + 1)
    assert (out[lo:hi, 10, 1] >= level + footlock.SWING_CLEARANCE * np.sin(np.pi * u) - 1e-6).all()
    np.testing.assert_array_equal(out[given], joints[given])
    np.testing.assert_allclose(bone_lengths(out[6:35])[:, 1:], lens[6:35, 1:], atol=1e-9)
    # the lock as it was, without the steps: the ball glides on the keyframes' line
    glide = footlock.lock_feet(joints, contact, given, lens)
    np.testing.assert_allclose(glide[20, 10, 0], 0.5 * (joints[5, 10, 0] + joints[35, 10, 0]), atol=1e-9)
    assert np.abs(out[6:35, 10, 0] - glide[6:35, 10, 0]).max() > 0.1


def test_a_foot_near_the_floor_is_in_contact_whatever_its_channel():
    h = (0.12, 0.05, 0.12, 0.05)
    level = -0.1
    pose = _pose()
    # left ankle 11 cm, left ball 4 cm, right ankle 13 cm, right ball 6 cm above the floor
    for j, y in ((7, 0.11), (10, 0.04), (8, 0.13), (11, 0.06)):
        pose[j, 1] = level + y
    channels = np.array([[0.2, 0.3, 0.4, 0.7]])
    np.testing.assert_array_equal(footlock.contacts(channels, pose[None], level, h), [[1.0, 1.0, 0.4, 0.7]])
    high = pose.copy()
    high[:, 1] += 1.0  # 1 m up: only the channels count
    np.testing.assert_array_equal(footlock.contacts(channels, high[None], level, h), channels)
    # a foot that skims the floor with its channel off is pinned like a planted one
    n = 12
    joints = np.repeat(pose[None], n, axis=0)
    joints[:, :, 0] += 0.005 * np.arange(n)[:, None]  # the body slides 5 mm per frame
    lens = np.broadcast_to(bone_lengths(pose), (n, 22)).copy()
    contact = footlock.contacts(np.zeros((n, 4)), joints, level, h)
    out = footlock.lock_feet(joints, contact, np.zeros(n, bool), lens)
    assert np.ptp(out[:, 10, 0]) < 1e-3 < 0.05 < np.ptp(joints[:, 10, 0])  # held to the leg's reach
    np.testing.assert_array_equal(out[:, 11], joints[:, 11])  # 6 cm up, channel 0.7: free


def test_a_swing_the_channel_shows_is_not_contact_however_low_the_foot():
    """The height rule does not bridge a swing of the channel (at least SWING_MIN frames
    off, between two frames on): the model's feet swing low, and bridged, two steps and
    the swing between them became one long contact run that the reach rule cut."""
    assert footlock.SWING_MIN == 3
    h = (0.12, 0.05, 0.12, 0.05)
    n = 20
    joints = np.repeat(_pose()[None], n, axis=0)
    joints[:, [7, 8, 10, 11], 1] = 0.02  # every foot joint 2 cm above the floor throughout
    ch = np.zeros((n, 4))
    ch[:, 1] = 1.0
    ch[6:10, 1] = 0.1  # a swing of 4 frames
    ch[13:15, 1] = 0.2  # 2 frames off: too short for a swing
    ch[:3, 3] = 0.0  # the right ball: off at the start (no contact before it), then on
    ch[3:, 3] = 1.0
    assert footlock.swings(ch[:, 1]) == [(6, 10)] and footlock.swings(ch[:, 3]) == []
    c = footlock.contacts(ch, joints, 0.0, h)
    np.testing.assert_array_equal(c[6:10, 1], 0.1)
    np.testing.assert_array_equal(c[13:15, 1], 1.0)
    np.testing.assert_array_equal(c[:, 3], 1.0)
    np.testing.assert_array_equal(c[:, [0, 2]], 1.0)  # the ankles' channels are 0 throughout: no swing


def test_a_foot_in_its_swing_clears_the_floor_and_nothing_else_moves():
    """lift_swings: in a swing of the ball's channel the ball stands at least SWING_CLEARANCE
    sin(pi u) above the floor, raised with its ankle by leg IK (bones rigid); frames outside
    the swing, the other foot, a foot already that high and a swing holding a given frame
    do not move."""
    n = 24
    level = -0.05
    pose = _pose()
    pose[:, 1] += level - pose[[10, 11], 1].min() + 0.01  # the lower ball 1 cm above the floor
    joints = np.repeat(pose[None], n, axis=0)
    lens = np.broadcast_to(bone_lengths(pose), (n, 22)).copy()
    ch = np.ones((n, 4))
    ch[4:12, 1] = 0.0  # the left ball swings over frames 4..11
    ch[15:19, 3] = 0.0  # the right ball over 15..18, which holds a given frame
    given = np.zeros(n, bool)
    given[16] = True
    out = footlock.lift_swings(joints, ch, given, lens, level)
    u = (np.arange(4, 12) - 4 + 1) / 9
    want = level + footlock.SWING_CLEARANCE * np.sin(np.pi * u)
    lifted = joints[4:12, 10, 1] < want
    assert lifted.all()
    np.testing.assert_allclose(out[4:12, 10, 1], want, atol=1e-6)
    assert (out[4:12, 7, 1] > joints[4:12, 7, 1] + 0.01).all()  # the ankle went up with it
    np.testing.assert_allclose(bone_lengths(out)[:, 1:], lens[:, 1:], atol=1e-9)
    outside = np.r_[0:4, 12:n]
    np.testing.assert_array_equal(out[outside], joints[outside])
    np.testing.assert_array_equal(out[:, [2, 5, 8, 11]], joints[:, [2, 5, 8, 11]])  # the right leg
    high = joints.copy()
    high[:, :, 1] += 1.0  # every foot far above the floor: nothing to lift
    np.testing.assert_array_equal(footlock.lift_swings(high, ch, given, lens, level), high)


def test_a_span_with_several_given_frames_runs_from_one_to_the_next():
    n = 12
    p = np.zeros((n, 3))
    p[:, 0] = 0.1 * np.arange(n)
    p[:, 1] = 0.05
    contact = np.zeros(n)
    contact[2:10] = 1.0
    given = np.zeros(n, bool)
    given[[3, 8]] = True
    w, d = footlock.lock_targets(p, contact, given, np.tile([0.5, 0.9, 0.0], (n, 1)), np.ones(n))
    assert w[2] == w[4] == w[9] == 1.0 and w[3] == w[8] == 0.0
    # held at frame 3's x (0.3) before it, linear to frame 8's (0.8), held after it
    for t, pin in ((2, 0.3), (4, 0.4), (6, 0.6), (7, 0.7), (9, 0.8)):
        assert p[t, 0] + d[t, 0] == pytest.approx(pin, abs=1e-12), t
    # after the span the last frame's displacement fades out along a smoothstep
    for t in (10, 11):
        u = (t - 9) / (footlock.BRIDGE + 1)
        k = 1 - u * u * (3 - 2 * u)
        assert w[t] == pytest.approx(k) and d[t, 0] == pytest.approx(k * (0.8 - 0.9)), t


def test_the_lock_bridges_a_swing_and_fades_out_beyond_the_last_step():
    """Two planted spans with a swing of 5 frames between them: the displacement goes from
    the first span's last value to the second's first along a smoothstep (no snap back to
    the model's track and out again); a gap longer than 2 BRIDGE fades out and in."""
    n = 60
    p = np.zeros((n, 3))
    p[:, 0] = 0.02 * np.arange(n)  # the model's foot slides 2 cm per frame throughout
    contact = np.zeros(n)
    contact[5:15] = 1.0
    contact[20:30] = 1.0
    contact[50:55] = 1.0
    given = np.zeros(n, bool)
    w, d = footlock.lock_targets(p, contact, given, np.tile([0.5, 0.9, 0.0], (n, 1)), np.full(n, 10.0))
    first, second = d[14, 0], d[20, 0]
    assert first < 0 < second  # pinned at each span's mean: behind, then ahead
    for t in range(15, 20):
        u = (t - 14) / 6
        s = u * u * (3 - 2 * u)
        assert d[t, 0] == pytest.approx((1 - s) * first + s * second), t
        assert w[t] == pytest.approx(1.0), t
    # 30..49: 21 frames between anchors 29 and 50, more than 2 BRIDGE: faded, 0 in between
    assert 30 + footlock.BRIDGE < 50 - footlock.BRIDGE
    assert np.all(w[30 + footlock.BRIDGE:50 - footlock.BRIDGE] == 0.0)
    assert np.all(d[30 + footlock.BRIDGE:50 - footlock.BRIDGE] == 0.0)
    assert 0 < w[30] < 1 and 0 < w[49] < 1 and np.all(np.diff(w[29:39]) <= 0)
    # before the first span: faded in; a given frame inside a bridged gap holds it at 0
    assert 0 < w[0] < w[4] < 1
    given[17] = True
    w, d = footlock.lock_targets(p, contact, given, np.tile([0.5, 0.9, 0.0], (n, 1)), np.full(n, 10.0))
    assert w[17] == 0.0 and d[17, 0] == 0.0
    assert abs(d[16, 0]) < abs(first) and abs(d[18, 0]) < abs(second)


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


def _ease(u: float) -> float:
    """The smoothstep u^2 (3 - 2u) the pose anchoring's weights follow."""
    return u * u * (3 - 2 * u)


def test_pose_anchoring_runs_into_the_keyframes_and_fades():
    rng = np.random.default_rng(5)
    n = 70
    ric = rng.normal(0, 0.3, (n, 21, 3))
    given = np.zeros(n, bool)
    given[[5, 12, 35]] = True
    out = decode.anchor_poses(ric, given)
    np.testing.assert_array_equal(out[given], ric[given])  # given frames untouched
    # each mismatch: the keyframe's pose minus the mean of its two generated neighbours'
    e5, e12, e35 = (ric[a] - 0.5 * (ric[a - 1] + ric[a + 1]) for a in (5, 12, 35))
    # between two given frames the weights ease over the whole span and sum to 1
    np.testing.assert_allclose(out[9] - ric[9], (1 - _ease(4 / 7)) * e5 + _ease(4 / 7) * e12, atol=1e-12)
    np.testing.assert_allclose(out[20] - ric[20], (1 - _ease(8 / 23)) * e12 + _ease(8 / 23) * e35, atol=1e-12)
    # beyond the first and the last given frame the mismatch fades over POSE_FADE_OUT frames
    fade = decode.POSE_FADE_OUT
    np.testing.assert_allclose(out[36] - ric[36], (1 - _ease(1 / fade)) * e35, atol=1e-12)
    np.testing.assert_allclose(out[0] - ric[0], (1 - _ease(5 / fade)) * e5, atol=1e-12)
    far = np.arange(35 + fade, n)
    assert len(far) and np.array_equal(out[far], ric[far])
    # a pose that does not move eases from one keyframe to the next
    still = np.repeat(ric[:1], n, axis=0)
    still[5], still[12] = ric[5], ric[12]
    g2 = np.isin(np.arange(n), [5, 12])
    eased = still.copy()
    for t in range(6, 12):
        s = _ease((t - 5) / 7)
        eased[t] = (1 - s) * ric[5] + s * ric[12]
    np.testing.assert_allclose(decode.anchor_poses(still, g2)[6:12], eased[6:12], atol=1e-12)
    # a motion at 1 cm per frame through a keyframe 5 cm off it goes into and out of the
    # keyframe near that pace, eased by S(1/10) of the 5 cm (the frame after a keyframe
    # used to stand on its pose: 2.4 and -0.4 cm per frame)
    moving = ric[:1] + 0.01 * np.arange(n)[:, None, None]
    g3 = np.isin(np.arange(n), [10, 20, 30])
    moving[20] += 0.05
    out = decode.anchor_poses(moving, g3)
    np.testing.assert_allclose(out[20] - out[19], 0.01 + _ease(0.1) * 0.05, atol=1e-12)
    np.testing.assert_allclose(out[21] - out[20], 0.01 - _ease(0.1) * 0.05, atol=1e-12)


def test_the_root_changes_pace_through_a_keyframe_over_half_a_second():
    n = 50
    t = np.arange(n, dtype=np.float64)
    # 5 cm per frame along X up to the keyframe at 20, then 3 cm per frame, and sideways
    x = np.where(t <= 20, 0.05 * t, 1.0 + 0.03 * (t - 20))
    xz = np.stack([x, 0.01 * t], -1)
    given = np.isin(np.arange(n), [5, 20, 45])
    out = decode.ease_kinks(xz, given)
    np.testing.assert_array_equal(out[given], xz[given])  # every keyframe met
    # through the keyframe at the mean pace: no change of pace there any more
    np.testing.assert_allclose(out[21] - out[20], [0.04, 0.01], atol=1e-12)
    np.testing.assert_allclose(out[20] - out[19], [0.04, 0.01], atol=1e-12)
    # spread over KINK_REACH frames each side (the keyframe at 5 is farther than that);
    # the keyframe at 5 has the same pace on both sides and moves nothing
    reach = decode.KINK_REACH
    moved = np.nonzero(np.abs(out - xz).max(axis=1) > 1e-12)[0]
    assert moved.min() == 20 - reach and moved.max() == 20 + reach
    acc = np.abs(np.diff(out[:, 0], 2))
    assert acc.max() < 0.3 * 0.02  # the 2 cm change of pace, spread: no frame takes a third of it
    # a keyframe nearer than KINK_REACH frames bounds the reach on both sides
    near = np.isin(np.arange(n), [16, 20, 45])
    moved = np.nonzero(np.abs(decode.ease_kinks(xz, near) - xz).max(axis=1) > 1e-12)[0]
    assert moved.min() == 17 and moved.max() == 23


def test_a_span_leaving_a_consecutive_pair_keeps_its_velocity():
    u = np.linspace(0, 1, 11)
    for paired in [(False, False), (True, False), (False, True), (True, True)]:
        f = np.array([decode.ease(x, paired) for x in u])
        assert f[0] == 0 and f[-1] == pytest.approx(1) and np.all(np.diff(f) >= 0)
    np.testing.assert_allclose([decode.ease(x, (False, False)) for x in u], u)
    # zero slope where a pair is, slope 1 (linear) elsewhere
    h = 1e-6
    assert decode.ease(h, (True, False)) / h < 1e-5 and decode.ease(h, (False, True)) / h == pytest.approx(2, abs=1e-5)
    assert (1 - decode.ease(1 - h, (False, True))) / h < 1e-5
    # a context of 3 frames walking +X at 4 cm/frame, then a given frame 2 m further at
    # frame 30 and a model that stands: the first steps keep the context's pace
    n = 31
    raw = _raw_still(n, _pose())
    raw[:, 4:7] = 0.0
    given = np.zeros(n, bool)
    given[[0, 1, 2, 30]] = True
    raw[:3, 1] = 0.04 * np.arange(3)
    raw[:3, 3] = 0.0
    raw[30, 0:4] = [0.0, 2.0, 0.9, 0.0]
    _, root, _ = decode.decode_root(raw, given)
    steps = np.diff(root[:, 0])
    assert steps[2] == pytest.approx(0.04, abs=0.01)  # linear would jump to 0.04 + 1.92 / 28
    assert root[30, 0] == pytest.approx(2.0)
    acc = np.abs(np.diff(steps[1:]))
    assert acc.max() < 0.01


def test_travel_ratio_keeps_the_model_to_the_travel_the_given_frames_show():
    ratio = decode.travel_ratio
    assert ratio(np.array([0.0, 0.5]), np.array([0.0, 2.0])) == pytest.approx(0.25)  # their way, shorter
    assert ratio(np.array([0.3, 0.4]), np.array([0.0, 2.0])) == pytest.approx(0.2)  # k . m / |m|^2
    assert ratio(np.array([0.5, 0.0]), np.array([0.0, 2.0])) == 0.0  # across them
    assert ratio(np.array([0.0, -0.5]), np.array([0.0, 2.0])) == 0.0  # against them
    assert ratio(np.array([3.0, 4.0]), np.array([0.0, 2.0])) == 1.0  # never more
    assert ratio(np.zeros(2), np.zeros(2)) == 1.0
    n = 60
    raw = _raw_still(n, _pose())
    raw[:, 4] = 0.0
    raw[:, 5:7] = [0.0, 0.1]  # the model walks 10 cm per frame forward (+Z)
    given = np.zeros(n, bool)
    given[[10, 30]] = True
    raw[10, 0:4] = [0.0, 0.0, 0.9, 0.0]
    raw[30, 0:4] = [0.0, 0.3, 0.9, 0.4]  # the given frames: 0.5 m, forward and sideways, in 20 frames
    _, root, _ = decode.decode_root(raw, given)
    # between them the steps are scaled by 0.4 * 2 / 2^2 and the rest spread: a straight line
    np.testing.assert_allclose(root[10:31, 0], 0.3 * np.arange(21) / 20, atol=1e-12)
    np.testing.assert_allclose(root[10:31, 2], 0.4 * np.arange(21) / 20, atol=1e-12)
    # beyond them the model's steps, scaled by the same ratio
    np.testing.assert_allclose(np.diff(root[30:, 2]), 0.02, atol=1e-12)
    np.testing.assert_allclose(np.diff(root[:11, 2]), 0.02, atol=1e-12)
    # given frames sideways of the model's walk: beyond them it stands
    raw[30, 0:4] = [0.0, 0.5, 0.9, 0.0]
    _, root, _ = decode.decode_root(raw, given)
    np.testing.assert_allclose(root[30:, [0, 2]] - [0.5, 0.0], 0.0, atol=1e-12)
    np.testing.assert_allclose(root[:11, [0, 2]], 0.0, atol=1e-12)
    # given frames that stand still: beyond them the model neither walks nor turns
    raw[:, 4] = 0.01
    raw[30, 0:4] = raw[10, 0:4]
    phi, root, _ = decode.decode_root(raw, given)
    np.testing.assert_allclose(root[30:, [0, 2]], 0.0, atol=1e-12)
    np.testing.assert_allclose(phi[30:], 0.0, atol=1e-12)
    np.testing.assert_allclose(root[:11, [0, 2]], 0.0, atol=1e-12)
    # a span without a generated frame inside (a consecutive pair) says nothing of the
    # travel: beyond it the model walks at its own pace (after the pair's velocity fades)
    given2 = np.zeros(n, bool)
    given2[[10, 11]] = True
    raw2 = _raw_still(n, _pose())
    raw2[:, 4] = 0.0
    raw2[:, 5:7] = [0.0, 0.1]
    raw2[10, 0:4] = raw2[11, 0:4] = [0.0, 0.0, 0.9, 0.0]
    _, root2, _ = decode.decode_root(raw2, given2)
    far = np.arange(11 + decode.FADE, n - 1)
    np.testing.assert_allclose(np.diff(root2[:, 2])[far], 0.1, atol=1e-12)


def test_beyond_the_keyframes_the_model_goes_no_faster_than_they_do():
    """The keyframes walk 3 cm per frame (0.6 m/s); the model as fast between them, then
    10 cm per frame from 5 frames past the last: there it goes on at the keyframes' pace.
    Slower than them (before the first) it keeps its own steps."""
    assert decode.beyond_ratio(1.0, 0.03, np.array([[0.0, 0.1]] * 5)) == pytest.approx(0.3)
    assert decode.beyond_ratio(0.5, 0.2, np.array([[0.0, 0.1]] * 5)) == 0.5  # never above r
    assert decode.beyond_ratio(0.7, 0.03, np.zeros((5, 2))) == 0.7  # no steps to slow
    assert decode.beyond_ratio(0.7, 0.03, np.zeros((0, 2))) == 0.7
    n = 60
    raw = _raw_still(n, _pose())
    raw[:, 4] = 0.0
    raw[:, 5:7] = [0.0, 0.01]
    raw[10:36, 5:7] = [0.0, 0.03]
    raw[36:, 5:7] = [0.0, 0.1]
    given = np.zeros(n, bool)
    given[[10, 30]] = True
    raw[10, 0:4] = [0.0, 0.0, 0.9, 0.0]
    raw[30, 0:4] = [0.0, 0.0, 0.9, 0.6]
    _, root, _ = decode.decode_root(raw, given)
    after = np.linalg.norm(np.diff(root[30:, [0, 2]], axis=0), axis=1)
    assert after.mean() == pytest.approx(0.03, abs=1e-12)
    assert after[-1] > 0.029  # the model's steps keep their shape: the last are the longest
    before = np.diff(root[:11, 2])
    assert before[:5] == pytest.approx(0.01, abs=1e-9)  # its own pace, not sped up to 3 cm
    # keyframes that walk 10 cm per frame: past them the model walks on at 10 cm
    raw[30, 0:4] = [0.0, 0.0, 0.9, 2.0]
    _, root, _ = decode.decode_root(raw, given)
    assert np.diff(root[-10:, 2]) == pytest.approx(0.1, abs=1e-9)


def test_beyond_keyframes_that_do_not_travel_the_root_stays():
    """Keyframes 20 frames apart and 10 cm (0.1 m/s: a body shifting its weight, not
    walking), a model that walks 5 cm per frame and turns all along: before the first and
    after the last the root neither moves nor turns. At 0.35 m/s, half way between
    STILL_PACE and WALK_PACE, it goes on at half their pace."""
    assert decode.travelling(decode.STILL_PACE / 20.0) == 0.0
    assert decode.travelling(decode.WALK_PACE / 20.0) == 1.0
    assert decode.travelling(0.35 / 20.0) == pytest.approx(0.5)
    assert decode.beyond_ratio(0.7, 0.0, np.zeros((5, 2))) == 0.0
    n = 60
    raw = _raw_still(n, _pose())
    raw[:, 4] = 0.01
    raw[:, 5:7] = [0.0, 0.05]
    given = np.zeros(n, bool)
    given[[10, 30]] = True
    raw[10, 0:4] = [0.0, 0.0, 0.9, 0.0]
    raw[30, 0:4] = [0.0, 0.0, 0.9, 0.1]
    phi, root, _ = decode.decode_root(raw, given)
    np.testing.assert_allclose(root[30:, [0, 2]], np.broadcast_to([0.0, 0.1], (30, 2)), atol=1e-12)
    np.testing.assert_allclose(root[:11, [0, 2]], 0.0, atol=1e-12)
    np.testing.assert_allclose(phi[30:], 0.0, atol=1e-12)
    np.testing.assert_allclose(phi[:11], 0.0, atol=1e-12)
    # 0.35 m in 20 frames (0.35 m/s) and a model that walks straight on: past the last
    # keyframe it goes on at half the keyframes' pace
    raw[:, 4] = 0.0
    raw[30, 0:4] = [0.0, 0.0, 0.9, 0.35]
    _, root, _ = decode.decode_root(raw, given)
    after = np.linalg.norm(np.diff(root[30:, [0, 2]], axis=0), axis=1)
    np.testing.assert_allclose(after, 0.5 * 0.35 / 20, atol=1e-12)


def test_foot_lock_lets_go_of_a_foot_the_body_leaves_behind():
    """Contact all along while the whole body glides 2 m: a pin held for the whole span
    would drag the leg out straight behind the hip; the reach rule cuts the span."""
    n = 60
    pose = _pose()
    p = np.repeat(pose[None], n, axis=0)
    p[..., 2] += np.linspace(0.0, 2.0, n)[:, None]
    off = np.broadcast_to(skeleton.skeleton_offsets(pose), (n, 22, 3))
    lengths = skeleton.bone_lengths(off)
    p, _ = skeleton.rebuild(p, off)
    out = footlock.lock_feet(p, np.ones((n, 4)), np.zeros(n, bool), lengths)
    for hip, knee, ankle, foot in ((1, 4, 7, 10), (2, 5, 8, 11)):
        reach = lengths[:, knee] + lengths[:, ankle]
        d = np.linalg.norm(out[:, ankle] - out[:, hip], axis=-1)
        assert d.max() <= reach.max() * (1 - 1e-7)
        # the ankle never ends up far behind the hip (the span's pin is let go)
        assert (out[:, hip, 2] - out[:, ankle, 2]).max() < 0.8 * reach.max()
        # what is left of the span still holds the ball of the foot (the ankle follows it):
        # within 3 cm of its pin in each part (the leg reaches as far as it can at the ends)
        parts = footlock.spans(p[:, foot], np.ones(n), np.zeros(n, bool), p[:, hip], reach + lengths[:, foot])
        assert len(parts) > 1
        for lo, hi, pin in parts:
            assert np.abs(out[lo:hi, foot][:, [0, 2]] - pin).max() < 0.03
        moved = np.abs(p[:, foot][:, [0, 2]] - p[0, foot, [0, 2]]).max()
        assert moved > 1.5  # while the unlocked foot glides 2 m


def test_smoothing_removes_frame_rate_jitter_keeps_a_steady_motion_and_the_keyframes():
    rng = np.random.default_rng(6)
    n = 60
    t = np.arange(n, dtype=np.float64)
    # a slow, linear motion per coordinate, with jitter from frame to frame on top
    steady = rng.normal(0, 0.3, (1, 21, 3)) + 0.01 * t[:, None, None] * rng.normal(0, 1, (1, 21, 3))
    jitter = rng.normal(0, 0.02, (n, 21, 3))
    given = np.zeros(n, bool)
    given[[0, 20, 41]] = True
    out = smooth.smooth_poses(steady + jitter, given)
    np.testing.assert_array_equal(out[given], (steady + jitter)[given])  # given frames untouched
    # a linear motion is its own Gaussian mean wherever the kernel is whole
    inner = [u for u in range(smooth.RADIUS, n - smooth.RADIUS) if not given[u]]
    np.testing.assert_allclose(smooth.smooth_poses(steady, given)[inner], steady[inner], atol=1e-12)

    def acc(x):
        return np.abs(x[2:] - 2 * x[1:-1] + x[:-2]).mean()

    assert acc(out - steady) < 0.3 * acc(jitter)
    # a run of one frame, and the ends of a run, use the part of the kernel inside it
    one = rng.normal(0, 1, (1, 21, 3))
    np.testing.assert_array_equal(smooth.smooth_poses(one, np.zeros(1, bool)), one)
    w = smooth.weights()[smooth.RADIUS:]
    x = rng.normal(0, 1, (n, 21, 3))
    expect = np.tensordot(w / w.sum(), x[:smooth.RADIUS + 1], axes=(0, 0))
    np.testing.assert_allclose(smooth.smooth_poses(x, np.zeros(n, bool))[0], expect, atol=1e-12)


def test_the_root_velocity_and_height_jitter_is_smoothed_like_the_poses():
    n = 40
    raw = _raw_still(n, _pose())
    raw[:, decode.ROOT_LIN_VEL] = (0.03, 0.05)
    raw[::2, 5] += 0.02  # the sideways velocity zig-zags from frame to frame
    raw[:, decode.ROOT_HEIGHT] = 0.9 + 0.01 * (-1.0) ** np.arange(n)
    given = np.zeros(n, bool)
    w, v, h = decode._root_channels(raw, given, 0, n)
    np.testing.assert_allclose(v[:, 0], smooth.gaussian(raw[:, 5]), atol=1e-15)
    np.testing.assert_allclose(h, smooth.gaussian(raw[:, decode.ROOT_HEIGHT]), atol=1e-15)
    inner = slice(smooth.RADIUS, n - smooth.RADIUS)
    assert np.ptp(v[inner, 0]) < 0.1 * 0.02 and np.ptp(h[inner]) < 0.1 * 0.02
    np.testing.assert_allclose(v[inner, 1], 0.05, atol=1e-12)  # a steady channel is kept
    # smooth_poses is the same kernel, given frames restored
    x = np.random.default_rng(2).normal(0, 1, (n, 3))
    keep = np.zeros(n, bool)
    keep[7] = True
    out = smooth.smooth_poses(x, keep)
    np.testing.assert_array_equal(out[7], x[7])
    np.testing.assert_array_equal(out[~keep], smooth.gaussian(x)[~keep])


def test_floor_lifts_sinking_feet_and_leaves_keyframes_and_a_lower_floor_alone():
    n = 40
    pose = _pose()
    pose[:, 1] -= pose[:, 1].min()  # lowest joint on the floor
    p = np.repeat(pose[None], n, axis=0)
    p[10:25, :, 1] -= 0.08  # the body sinks 8 cm for 15 frames
    given = np.zeros(n, bool)
    given[0] = True
    out = floor.lift(p, given, 0.0)
    np.testing.assert_array_equal(out[0], p[0])  # a given frame does not move
    feet = out[:, floor.FEET, 1].min(axis=1)
    # lifted onto the floor where the lift has faded in, never pushed under it elsewhere
    far = [t for t in range(10, 25) if t >= decode.FADE]
    assert far and np.all(feet[far] > -1e-9)
    assert np.all(feet > -0.08 - 1e-9)
    # the body only moves up and down, by one amount per frame
    np.testing.assert_array_equal(out[..., [0, 2]], p[..., [0, 2]])
    d = out[..., 1] - p[..., 1]
    np.testing.assert_allclose(d, d[:, :1].repeat(22, axis=1), atol=1e-12)
    # the lift changes slowly: no frame-to-frame step above 8 cm / WINDOW
    assert np.abs(np.diff(d[:, 0])).max() <= 0.08 / floor.WINDOW + 1e-9
    # nothing moves when the feet are above the floor
    np.testing.assert_array_equal(floor.lift(p + [0, 0.1, 0], given, 0.0), p + [0, 0.1, 0])
    # a user's character on a floor 1 m lower is lifted onto its own floor, not onto ours
    low = p - [0, 1.0, 0]
    level = floor.floor_level(low[given])
    assert level == pytest.approx(-1.0)
    np.testing.assert_allclose(floor.lift(low, given, level), out - [0, 1.0, 0], atol=1e-12)
    assert floor.floor_level(np.zeros((0, 22, 3))) == 0.0


def test_a_foot_still_under_the_floor_next_to_a_keyframe_is_raised_by_leg_ik():
    n = 30
    pose = _pose()
    pose[:, 1] -= pose[:, 1].min()
    p = np.repeat(pose[None], n, axis=0)
    p[10:25, :, 1] -= 0.08  # the body sinks 8 cm right after the keyframe at frame 9
    given = np.zeros(n, bool)
    given[[0, 9]] = True
    lengths = np.repeat(skeleton.bone_lengths(skeleton.skeleton_offsets(pose))[None], n, axis=0)
    lifted = floor.lift(p, given, 0.0)
    assert lifted[10:15, floor.FEET, 1].min() < -0.03  # where the lift fades in, feet are still under
    out = floor.plant(lifted, given, 0.0, lengths)
    assert out[:, floor.FEET, 1].min() > -1e-9  # no ankle or ball of the foot under the floor
    np.testing.assert_array_equal(out[given], p[given])  # the keyframes do not move
    for t in range(n):  # the bones keep their lengths
        np.testing.assert_allclose(skeleton.skeleton_offsets(out[t]), skeleton.skeleton_offsets(pose), atol=1e-9)
    legs = [j for leg in footlock.LEGS for j in leg[1:4]]  # knees, ankles, balls of the feet
    others = [j for j in range(22) if j not in legs]
    np.testing.assert_array_equal(out[:, others], lifted[:, others])
    # frames whose feet were on or above the floor do not move
    fine = lifted[:, floor.FEET, 1].min(axis=1) >= 0.0
    assert fine.sum() > 10
    np.testing.assert_array_equal(out[fine], lifted[fine])
    # a raised ankle stays above its old place (x, z kept unless out of the leg's reach)
    np.testing.assert_allclose(out[10:15, [7, 8]][..., [0, 2]], lifted[10:15, [7, 8]][..., [0, 2]], atol=1e-6)


def test_consecutive_given_frames_carry_their_velocity_into_the_generated_frames():
    n = 30
    raw = _raw_still(n, _pose())
    raw[:, 4:7] = 0.0  # the model says: stand still
    given = np.zeros(n, bool)
    given[:5] = True  # a context of 5 frames walking 4 cm a frame along +X, facing +Z
    raw[:5, 0] = 0.0
    raw[:5, 1] = 0.04 * np.arange(5)
    raw[:5, 3] = 0.0
    phi, root, _ = decode.decode_root(raw, given)
    steps = np.diff(root[:, 0])
    np.testing.assert_allclose(steps[:4], 0.04, atol=1e-12)  # the given frames themselves
    # the first generated step continues the context, then the model's standing still
    # takes over linearly over FADE steps
    np.testing.assert_allclose(steps[4:4 + decode.FADE], 0.04 * (1 - np.arange(decode.FADE) / decode.FADE),
                               atol=1e-12)
    np.testing.assert_allclose(steps[4 + decode.FADE:], 0.0, atol=1e-12)
    np.testing.assert_allclose(root[:, 2], 0.0, atol=1e-12)
    np.testing.assert_allclose(phi, 0.0, atol=1e-12)
    # one given frame alone has no velocity: nothing is carried
    g1 = np.zeros(n, bool)
    g1[4] = True
    _, root1, _ = decode.decode_root(raw, g1)
    np.testing.assert_allclose(root1[5:, 0], root1[4, 0], atol=1e-12)
    # the pose: the neighbour of a consecutive pair continues its motion
    rng = np.random.default_rng(8)
    ric = np.repeat(rng.normal(0, 0.3, (1, 21, 3)), n, axis=0)
    vel = rng.normal(0, 0.01, (21, 3))
    ric[:5] += np.arange(5)[:, None, None] * vel
    out = decode.anchor_poses(ric, given)
    e = ric[4] + vel - ric[5]
    u = 1 / decode.POSE_FADE_OUT
    np.testing.assert_allclose(out[5] - ric[5], (1 - u * u * (3 - 2 * u)) * e, atol=1e-12)


def _rotated_bones(ric: np.ndarray, deg: float) -> np.ndarray:
    """ric [21, 3] with every bone not attached to the root tilted by ``deg`` (toward a
    fixed direction perpendicular to it), rebuilt down the chains."""
    from pmg.motion import PARENTS
    out = ric.copy()
    for j in range(1, 22):
        p = PARENTS[j]
        if p == 0:
            continue
        d = ric[j - 1] - ric[p - 1]
        length = np.linalg.norm(d)
        d = d / length
        side = np.cross(d, [0.3, 0.5, 0.8])
        side /= np.linalg.norm(side)
        r = np.radians(deg)
        out[j - 1] = out[p - 1] + length * (np.cos(r) * d + np.sin(r) * side)
    return out


def test_pose_distrust_is_the_bone_angle_to_the_neighbour_on_a_ramp():
    from pmg import trust
    ric0 = keyframe_raw267(_pose()[None].astype(np.float32))[0, 8:71].astype(np.float64).reshape(21, 3)
    given = np.array([True, False, False, True, False])
    for deg, want in ((0.0, 0.0), (10.0, 0.0), (trust.TRUST_FULL + 5.0, 0.25), (25.0, 0.5), (50.0, 1.0)):
        ric = np.repeat(ric0[None], 5, axis=0)
        ric[1] = _rotated_bones(ric0, deg)  # frame 0's neighbour
        c = trust.distrust(ric, given)
        assert set(c) == {0, 3}
        np.testing.assert_allclose(c[0], want, atol=1e-9)
        assert c[3] == 0.0  # its neighbour (4) holds its pose
    # a given frame between two given frames has no neighbour: trusted
    assert trust.distrust(np.repeat(ric0[None], 3, 0), np.array([True, True, True])) == {0: 0.0, 1: 0.0, 2: 0.0}


def test_untrusted_keyframes_pull_the_poses_between_them_to_their_interpolation():
    from pmg import trust
    rng = np.random.default_rng(8)
    n = 12
    joints = rng.normal(0, 0.3, (n, 22, 3))
    given = np.zeros(n, bool)
    given[[2, 8]] = True
    flat = np.array([1.0, 0.0, 1.0])
    # beyond the ends: frame 0's root half HOLD_REACH from frame 2's, frame 1's at it,
    # frames 9-11 farther than HOLD_REACH from frame 8's
    reach = trust.HOLD_REACH
    joints[0, 0, [0, 2]] = joints[2, 0, [0, 2]] + [0.6 * reach / 2, 0.8 * reach / 2]
    joints[1, 0, [0, 2]] = joints[2, 0, [0, 2]]
    for t in (9, 10, 11):
        joints[t, 0, [0, 2]] = joints[8, 0, [0, 2]] + [0.0, 1.01 * reach * (t - 8)]

    def local(p):
        return p - p[0] * flat

    def toward(t, w, pose):
        return joints[t] + w * (joints[t, 0] * flat + pose - joints[t])

    # no distrust: nothing moves; full distrust at both: the interpolation, root XZ kept
    np.testing.assert_array_equal(trust.blend(joints, given, {2: 0.0, 8: 0.0}), joints)
    out = trust.blend(joints, given, {2: 1.0, 8: 1.0})
    for t in range(3, 8):
        u = (t - 2) / 6
        np.testing.assert_allclose(local(out[t]), (1 - u) * local(joints[2]) + u * local(joints[8]), atol=1e-12)
        np.testing.assert_allclose(out[t, 0, [0, 2]], joints[t, 0, [0, 2]], atol=1e-12)
    # beyond the ends the given pose is held, fading with the root's distance from it
    np.testing.assert_allclose(out[1], toward(1, 1.0, local(joints[2])), atol=1e-12)
    np.testing.assert_allclose(out[0], toward(0, 0.5, local(joints[2])), atol=1e-12)
    np.testing.assert_array_equal(out[[2, 8, 9, 10, 11]], joints[[2, 8, 9, 10, 11]])
    # one side distrusted: the weight falls linearly to the other
    half = trust.blend(joints, given, {2: 1.0, 8: 0.0})
    u = 2 / 6
    np.testing.assert_allclose(half[4], toward(4, 1 - u, (1 - u) * local(joints[2]) + u * local(joints[8])),
                               atol=1e-12)

