"""pmg-eval's motion-quality metrics (issue 9) on hand-made motions with known answers:
acceleration, planted-foot slide, bone-length variation, lowest foot height, path length,
the walk prompts read from a dataset's texts."""

import json

import numpy as np
import pytest

from pmg import evaluate as E
from pmg import motion as M

FPS = E.FPS


def _rest(n):
    """[n, 22, 3]: the reference skeleton's rest pose (FK of identity rotations), the feet
    lifted to y = 0.2 m so that nothing counts as planted unless a test puts it down."""
    q = np.zeros((n, 22, 4))
    q[..., 0] = 1.0
    j = M.forward_kinematics(q, np.zeros((n, 3)))
    j[..., 1] += 0.2 - j[:, list(E.LOW_FOOT_JOINTS), 1].min()
    return j


# --------------------------------------------------------------------------------------------
# acceleration
# --------------------------------------------------------------------------------------------


def test_constant_velocity_has_no_acceleration():
    j = _rest(30)
    j += np.array([0.7, 0.0, -1.2]) * (np.arange(30) / FPS)[:, None, None]  # 0.7 and 1.2 m/s
    assert E.root_acceleration(j) == pytest.approx(0.0, abs=1e-9)
    assert E.joint_acceleration(j) == pytest.approx(0.0, abs=1e-9)
    assert E.acceleration_sums(j, FPS, (0,))[1] == 28  # the inner frames


def test_a_known_constant_acceleration():
    n = 25
    t = np.arange(n) / FPS
    j = _rest(n)
    j[:, 0, 0] += 0.5 * 2.0 * t ** 2  # the root alone accelerates at 2 m/s^2 along x
    assert E.root_acceleration(j) == pytest.approx(2.0, rel=1e-9)
    assert E.joint_acceleration(j) == pytest.approx(2.0 / 22, rel=1e-9)  # 1 of 22 joints moves
    body = _rest(n) + np.array([0.0, 0.5 * 3.0, 0.0]) * (t ** 2)[:, None, None]  # everything at 3 m/s^2 up
    assert E.joint_acceleration(body) == pytest.approx(3.0, rel=1e-9)
    # pooled over motions: every inner frame counts once
    still = _rest(12)  # 10 inner frames at 0
    assert E.root_acceleration([j, still]) == pytest.approx(2.0 * 23 / 33, rel=1e-9)
    # too short for a second difference: nothing to average
    assert E.acceleration_sums(_rest(2))[1] == 0
    assert np.isnan(E.root_acceleration(_rest(2)))


def test_a_jump_shows_as_acceleration():
    j = _rest(10)
    j[5:, :, 0] += 0.1  # the whole body jumps 10 cm between frames 4 and 5
    # second differences: +0.1 at t=4, -0.1 at t=5, over 8 inner frames
    assert E.root_acceleration(j) == pytest.approx(2 * 0.1 * FPS ** 2 / 8)


# --------------------------------------------------------------------------------------------
# planted-foot slide
# --------------------------------------------------------------------------------------------


def _feet(n, y_left, y_right, v_left, v_right):
    j = _rest(n)
    t = np.arange(n) / FPS
    j[:, 10, 1], j[:, 11, 1] = y_left, y_right
    j[:, 10, 0] = v_left * t
    j[:, 11, 2] = v_right * t
    return j


def test_a_foot_sliding_on_the_floor():
    s = E.planted_foot_slide(_feet(21, 0.0, 0.3, 1.0, 0.0))  # left foot on the floor at 1 m/s, right in the air
    assert s["speed"] == pytest.approx(1.0) and s["share_fast"] == 1.0 and s["planted_pairs"] == 20
    s = E.planted_foot_slide(_feet(21, 0.01, 0.02, 1.0, 0.0))  # both planted: one at 1 m/s, one still
    assert s["speed"] == pytest.approx(0.5) and s["share_fast"] == pytest.approx(0.5) and s["planted_pairs"] == 40
    s = E.planted_foot_slide(_feet(21, 0.0, 0.0, 0.3, 0.3))  # slow slide: in the speed, not in the share
    assert s["speed"] == pytest.approx(0.3) and s["share_fast"] == 0.0
    s = E.planted_foot_slide(_feet(21, 0.3, 0.3, 1.0, 1.0))  # nothing planted: undefined
    assert np.isnan(s["speed"]) and np.isnan(s["share_fast"]) and s["planted_pairs"] == 0


def test_planted_needs_both_frames_below_the_threshold():
    y = np.zeros(11)
    y[5] = E.PLANT_HEIGHT  # the foot lifts to exactly 5 cm at frame 5 (not below): pairs (4,5), (5,6) drop out
    s = E.planted_foot_slide(_feet(11, y, 0.3, 1.0, 0.0))
    assert s["planted_pairs"] == 8 and s["speed"] == pytest.approx(1.0)
    # only the horizontal motion counts: a planted foot moving up and down (below 5 cm) does not slide
    yy = 0.02 + 0.02 * np.sin(np.arange(11))
    s = E.planted_foot_slide(_feet(11, yy, 0.3, 0.0, 0.0))
    assert s["planted_pairs"] == 10 and s["speed"] == pytest.approx(0.0, abs=1e-12)


def test_slide_pools_motions_exactly():
    a = _feet(11, 0.0, 0.3, 1.0, 0.0)  # 10 planted pairs at 1 m/s
    b = _feet(31, 0.0, 0.3, 0.0, 0.0)  # 30 planted pairs at 0
    s = E.planted_foot_slide([a, b])
    assert s["speed"] == pytest.approx(10 / 40) and s["share_fast"] == pytest.approx(10 / 40)
    assert s["planted_pairs"] == 40


# --------------------------------------------------------------------------------------------
# bone lengths, lowest foot, path
# --------------------------------------------------------------------------------------------


def test_a_rigid_skeleton_has_no_bone_variation():
    j = _rest(20) + np.array([1.0, 0.0, 2.0]) * (np.arange(20) / FPS)[:, None, None]
    v = E.bone_length_variation(j)
    assert v.shape == (21,) and np.all(np.abs(v) < 1e-12)
    assert E.bone_variation(j) == pytest.approx(0.0, abs=1e-12)
    assert len(E.BONES) == 21 and E.BONES[19] == (M.PARENTS[20], 20)


def test_a_bone_stretched_by_ten_percent_in_half_the_frames():
    n = 20
    j = _rest(n)
    par = M.PARENTS[20]  # left elbow -> left wrist: a leaf bone, stretching it moves no other joint
    bone = j[:, 20] - j[:, par]
    j[n // 2:, 20] = j[n // 2:, par] + 1.1 * bone[n // 2:]
    v = E.bone_length_variation(j)
    want = 0.05 / 1.05  # lengths L and 1.1 L half the time each: mean 1.05 L, population std 0.05 L
    assert v[19] == pytest.approx(want, rel=1e-9)
    assert np.all(np.abs(np.delete(v, 19)) < 1e-12)
    assert E.bone_variation(j) == pytest.approx(want / 21, rel=1e-9)
    # each motion counts once, whatever its length
    assert E.bone_variation([j, _rest(50)]) == pytest.approx(want / 42, rel=1e-9)
    q = E.motion_quality(j)
    assert q["bone_variation_pct"] == pytest.approx(round(100 * want / 21, 4))


def test_lowest_foot_height():
    j = _rest(10)  # the lowest ankle/foot joint at 0.2 m
    assert E.lowest_foot_height(j) == pytest.approx(0.2)
    sunk = j.copy()
    sunk[7, 11, 1] = -0.03  # the right foot goes 3 cm into the floor in one frame
    assert E.lowest_foot_height(sunk) == pytest.approx(-0.03)
    assert E.mean_lowest_foot([j, sunk]) == pytest.approx(0.085)
    hand = j.copy()
    hand[:, 20, 1] = -1.0  # a hand below the floor is not a foot
    assert E.lowest_foot_height(hand) == pytest.approx(0.2)


def test_foot_lift_is_a_percentile_of_the_balls_of_the_feet_pooled():
    j = _rest(100)
    j[:, 10, 1] = np.linspace(0.0, 0.99, 100)  # the left ball rises 1 cm per frame
    j[:, 11, 1] = 0.0
    j[:, 20, 1] = 5.0  # a hand up high is not a foot
    pooled = np.concatenate([j[:, 10, 1], j[:, 11, 1]])
    assert E.foot_lift(j) == pytest.approx(np.percentile(pooled, 95))
    assert E.foot_lift(j, q=50.0) == pytest.approx(np.percentile(pooled, 50))
    # pooled over motions: a second motion with both feet on the floor pulls it down
    flat = j.copy()
    flat[:, 10, 1] = 0.0
    both = np.concatenate([pooled, np.zeros(200)])
    assert E.foot_lift([j, flat]) == pytest.approx(np.percentile(both, 95))
    assert E.motion_quality(j)["foot_lift_m"] == pytest.approx(round(np.percentile(pooled, 95), 4))


def test_foot_flips_count_the_foot_bone_turns_over_the_limit():
    n = 11
    j = _rest(n)
    # the left foot bone turns 10 degrees per frame about the vertical, then 45 once
    angles = np.radians(np.r_[10.0 * np.arange(6), 50.0 + 45.0 + 10.0 * np.arange(5)])
    j[:, 10] = j[:, 7] + 0.15 * np.stack([np.sin(angles), np.zeros(n), np.cos(angles)], -1)
    j[:, 11] = j[:, 8] + [0.0, -0.05, 0.14]  # the right one stays still
    assert E.foot_flips(j) == pytest.approx(100.0 * 1 / (2 * (n - 1)))
    assert E.foot_flips(j, degrees=50.0) == 0.0
    assert E.foot_flips(j, degrees=5.0) == pytest.approx(100.0 * (n - 1) / (2 * (n - 1)))
    # pooled over motions: a still second motion halves the share
    still = j.copy()
    still[:, 10] = still[:, 7] + [0.0, -0.05, 0.14]
    assert E.foot_flips([j, still]) == pytest.approx(100.0 * 1 / (4 * (n - 1)))
    assert E.motion_quality(j)["foot_flips_pct"] == pytest.approx(round(100.0 / 20, 4))


def test_path_length_and_travel():
    j = _rest(5)
    corners = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0, 0]], dtype=np.float64)  # a 1 m square, back home
    j[:, :, 0] += corners[:, 0][:, None]
    j[:, :, 2] += corners[:, 1][:, None]
    assert E.path_length(j) == pytest.approx(4.0)
    assert E.root_travel(j) == pytest.approx(0.0)
    j[:, :, 1] += np.arange(5)[:, None]  # height does not count
    assert E.path_length(j) == pytest.approx(4.0)


def test_motion_quality_is_json_ready():
    walk = _feet(41, 0.0, 0.3, 1.0, 0.0)
    q = E.motion_quality([walk, _rest(30)])
    assert q["motions"] == 2 and q["planted_pairs"] == 40
    assert q["slide_speed_mps"] == pytest.approx(1.0) and q["slide_share"] == 1.0
    assert q["root_accel_mps2"] == pytest.approx(0.0, abs=1e-9)
    json.dumps(q, allow_nan=False)
    air = E.motion_quality(_rest(10))  # no planted foot: None, not NaN
    assert air["slide_speed_mps"] is None and air["slide_share"] is None and air["planted_pairs"] == 0
    json.dumps(air, allow_nan=False)
    with pytest.raises(ValueError):
        E.motion_quality([])


# --------------------------------------------------------------------------------------------
# the walk prompts of a dataset
# --------------------------------------------------------------------------------------------


def test_walk_prompts_from_the_texts(tmp_path):
    t = tmp_path / "texts"
    t.mkdir()

    def write(name, *caps):
        (t / f"{name}.txt").write_text("".join(f"{c}#x/NOUN#0.0#0.0\n" for c in caps), encoding="utf-8")

    write("a", "a person walks in a circle", "someone walks forward")
    write("b", "a person walks in a circle", "a person walks backwards")
    write("c", "A person walks  backwards", "a person walks forward", "a person walks slowly")
    write("d", "a person waves")
    (t / "bad.txt").write_text("no fields here\n", encoding="utf-8")
    # WALK_PROMPT first, then by count (ties alphabetical); case and spacing folded
    assert E.walk_prompts(tmp_path, 4) == [E.WALK_PROMPT, "a person walks backwards", "a person walks in a circle",
                                           "a person walks slowly"]
    assert E.walk_prompts(tmp_path, 2) == [E.WALK_PROMPT, "a person walks backwards"]
    assert E.walk_prompts(tmp_path / "nowhere", 3) == [E.WALK_PROMPT]
