"""pmg.bvh: parsing, forward kinematics, resampling, joint maps."""

from __future__ import annotations

import gzip

import numpy as np
import pytest

from pmg import bvh, importer
from pmg.bvh import BvhError
from script_support import load_script
from shared_folder import SHARED

BANDAI = SHARED / "data" / "bandai-namco-motion" / "dataset"
WALK = BANDAI / "Bandai-Namco-Research-Motiondataset-2/data/dataset-2_walk_normal_001.bvh.gz"

# Root with 6 channels (Z X Y rotation order), a child with X Y Z order, a grandchild
# with only Y X rotations, an End Site. Three frames.
SMALL = """HIERARCHY
ROOT Root
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT A
  {
    OFFSET 0 10 0
    CHANNELS 3 Xrotation Yrotation Zrotation
    JOINT B
    {
      OFFSET 5 0 0
      CHANNELS 2 Yrotation Xrotation
      End Site
      {
        OFFSET 0 0 2
      }
    }
  }
}
MOTION
Frames: 3
Frame Time: 0.0333333
1 2 3  0 0 0   0 0 0   0 0
1 2 3  90 0 0  90 0 0  0 0
0 0 0  0 0 0   90 90 0 0 0
"""


def test_hierarchy_and_channels():
    b = bvh.parse_bvh(SMALL)
    assert [j.name for j in b.joints] == ["Root", "A", "B", "B_EndSite"]
    assert b.joint_names == ["Root", "A", "B"]
    assert [j.parent for j in b.joints] == [-1, 0, 1, 2]
    assert b.joints[0].channels == ("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation")
    assert b.joints[1].channels == ("Xrotation", "Yrotation", "Zrotation")
    assert b.joints[2].channels == ("Yrotation", "Xrotation")
    assert [j.channel_start for j in b.joints[:3]] == [0, 6, 9]
    assert b.joints[3].is_end_site and b.joints[3].channels == ()
    np.testing.assert_allclose(b.joints[3].offset, [0, 0, 2])
    assert b.num_frames == 3 and b.num_channels == 11
    assert b.fps == 30.0
    np.testing.assert_allclose(b.channel("A", "xrotation"), [0, 90, 90])


def test_fk_known_pose():
    b = bvh.parse_bvh(SMALL)
    p = b.forward_kinematics(include_end_sites=True)
    assert p.shape == (3, 4, 3)
    # frame 0: no rotation, root translated to (1, 2, 3)
    np.testing.assert_allclose(p[0], [[1, 2, 3], [1, 12, 3], [6, 12, 3], [6, 12, 5]], atol=1e-9)
    # frame 1: root Rz(90): (0,10,0) -> (-10,0,0); A Rx(90) keeps (5,0,0); Rz(90) -> (0,5,0);
    # end site (0,0,2): Rx(90) -> (0,-2,0), Rz(90) -> (2,0,0)
    np.testing.assert_allclose(p[1], [[1, 2, 3], [-9, 2, 3], [-9, 7, 3], [-7, 7, 3]], atol=1e-9)
    # frame 2: A = Rx(90) @ Ry(90) (listed order X then Y): (5,0,0) -> Ry -> (0,0,-5) -> Rx -> (0,5,0)
    np.testing.assert_allclose(p[2, 2], [0, 15, 0], atol=1e-9)
    # without end sites
    assert b.forward_kinematics().shape == (3, 3, 3)


def test_channel_order_matters():
    m_xy = bvh.euler_to_matrix([90, 90], "XY")
    m_yx = bvh.euler_to_matrix([90, 90], "YX")
    np.testing.assert_allclose(m_xy @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(m_yx @ [1, 0, 0], [0, 0, -1], atol=1e-12)
    # the same joint written with the other channel order gives the other result
    swapped = SMALL.replace("CHANNELS 3 Xrotation Yrotation Zrotation", "CHANNELS 3 Yrotation Xrotation Zrotation")
    p = bvh.parse_bvh(swapped).forward_kinematics()
    # A = Ry(90) @ Rx(90): (5,0,0) -> (5,0,0) -> (0,0,-5)
    np.testing.assert_allclose(p[2, 2], [0, 10, -5], atol=1e-9)


def test_position_channels_replace_or_add():
    text = SMALL.replace("OFFSET 0 0 0\n  CHANNELS 6", "OFFSET 100 0 0\n  CHANNELS 6")
    b = bvh.parse_bvh(text)
    np.testing.assert_allclose(b.forward_kinematics()[0, 0], [1, 2, 3])
    np.testing.assert_allclose(b.forward_kinematics(position_channels="add")[0, 0], [101, 2, 3])
    with pytest.raises(ValueError):
        b.forward_kinematics(position_channels="bogus")


def test_fk_matches_rotations():
    b = bvh.parse_bvh(SMALL)
    pos, rot = b.forward_kinematics(return_rotations=True)
    assert rot.shape == (3, 3, 3, 3)
    np.testing.assert_allclose(rot @ np.swapaxes(rot, -1, -2), np.broadcast_to(np.eye(3), rot.shape), atol=1e-12)


def test_gzip_and_plain(tmp_path):
    plain = tmp_path / "small.bvh"
    plain.write_text(SMALL)
    gz = tmp_path / "small.bvh.gz"
    gz.write_bytes(gzip.compress(SMALL.encode()))
    odd = tmp_path / "gzipped_without_suffix.bvh"
    odd.write_bytes(gzip.compress(SMALL.encode()))
    a, b, c = bvh.load_bvh(plain), bvh.load_bvh(gz), bvh.load_bvh(odd)
    np.testing.assert_array_equal(a.motion, b.motion)
    np.testing.assert_array_equal(a.motion, c.motion)
    assert b.path == str(gz)


def test_crlf_and_tabs():
    text = SMALL.replace("\n", "\r\n").replace("  ", "\t")
    b = bvh.parse_bvh(text)
    assert b.num_frames == 3


@pytest.mark.parametrize(
    "old, new, line, words",
    [
        ("OFFSET 0 10 0", "OFFSET 0 ten 0", 8, "expected a number"),
        ("CHANNELS 2 Yrotation Xrotation", "CHANNELS 2 Yrotation Wrotation", 13, "unknown channel"),
        ("CHANNELS 2 Yrotation Xrotation", "CHANNELS 9 Yrotation Xrotation", 13, "channel count"),
        ("0 0 0  0 0 0   90 90 0 0 0", "0 0 0  0 0 0   90 90 0 0", 26, "has 10 values"),
        ("1 2 3  90 0 0  90 0 0  0 0", "1 2 3  90 0 0  90 x 0  0 0", 25, "not a number"),
        ("Frames: 3", "Frames: 4", 26, "'Frames: 4' but the file has 3"),
        ("Frame Time: 0.0333333", "Frame Tim: 0.03", 23, "Frame Time"),
        ("Frame Time: 0.0333333", "Frame Time: 0", 23, "positive"),
        ("Frames: 3", "Frames: three", 22, "bad frame count"),
        ("      End Site", "      End Sight", 14, "expected 'Site'"),
        ("    JOINT B", "    JIONT B", 10, "unexpected 'JIONT'"),
        ("HIERARCHY", "HIERARCHIE", 1, "expected 'HIERARCHY'"),
        ("ROOT Root", "ROOT", 2, "without a name"),
    ],
)
def test_malformed_errors_name_file_and_line(old, new, line, words):
    assert old in SMALL
    bad = SMALL.replace(old, new, 1)
    with pytest.raises(BvhError) as ei:
        bvh.parse_bvh(bad, path="clip.bvh")
    msg = str(ei.value)
    assert msg.startswith(f"clip.bvh:{line}:"), msg
    assert words in msg, msg


def test_missing_brace_and_truncated(tmp_path):
    # drop the last closing brace of the hierarchy
    lines = SMALL.splitlines()
    i = lines.index("MOTION")
    bad = "\n".join(lines[: i - 1] + lines[i:])
    with pytest.raises(BvhError, match=r"^clip\.bvh:\d+: MOTION before the hierarchy"):
        bvh.parse_bvh(bad, path="clip.bvh")
    with pytest.raises(BvhError, match=r"^clip\.bvh:\d+: unexpected end of file"):
        bvh.parse_bvh("HIERARCHY\nROOT Root\n{\n  OFFSET 0 0", path="clip.bvh")
    p = tmp_path / "trunc.bvh.gz"
    p.write_bytes(gzip.compress(SMALL.encode())[:-20])
    with pytest.raises(BvhError, match=r"trunc\.bvh\.gz:0: corrupt gzip"):
        bvh.load_bvh(p)
    with pytest.raises(BvhError, match=r"nope\.bvh:0: cannot read"):
        bvh.load_bvh(tmp_path / "nope.bvh")


def test_effective_fps():
    assert bvh.effective_fps(0.0333333) == 30.0
    assert bvh.effective_fps(1 / 120) == 120.0
    assert bvh.effective_fps(0.05) == 20.0
    assert abs(bvh.effective_fps(0.04) - 25.0) < 1e-12
    assert abs(bvh.effective_fps(0.0123) - 1 / 0.0123) < 1e-9  # not near an integer: kept


def test_resample_linear():
    t = np.arange(31) / 30.0  # one second at 30 fps
    x = np.stack([t, 2 * t, np.sin(t)], -1)[:, None, :]  # (31, 1, 3)
    y = bvh.resample(x, 30, 20)
    assert y.shape == (21, 1, 3)
    tt = np.arange(21) / 20.0
    np.testing.assert_allclose(y[:, 0, 0], tt, atol=1e-12)  # linear signals are exact
    np.testing.assert_allclose(y[:, 0, 1], 2 * tt, atol=1e-12)
    np.testing.assert_array_equal(y[::2], x[::3])  # every second output frame is a source frame
    np.testing.assert_allclose(y[1], 0.5 * (x[1] + x[2]), atol=1e-12)  # the others: 50/50 blends
    assert bvh.resample_length(273, 30, 20) == 182
    assert bvh.resample_length(1, 30, 20) == 1
    np.testing.assert_array_equal(bvh.resample(x, 20, 20), x)
    np.testing.assert_array_equal(bvh.resample(x, 60, 20), x[::3])


JM_TOML = """
[skeleton]
name = "small"
unit_scale = 0.01
up_axis = "z"
[joints]
""" + "\n".join(f'{n} = "A"' for n in bvh.HML_JOINT_NAMES if n != "pelvis") + """
pelvis = { blend = [["Root", 0.25], ["A", 0.75]] }
"""


def test_joint_map_blend_scale_axes(tmp_path):
    p = tmp_path / "small.toml"
    p.write_text(JM_TOML)
    jm = bvh.load_joint_map(p)
    assert jm.name == "small" and jm.scale == 0.01 and jm.axes == ("x", "z", "-y")
    assert not jm.mirrors
    b = bvh.parse_bvh(SMALL)
    j = jm.apply(b)
    assert j.shape == (3, 22, 3)
    # frame 0: Root (1,2,3), A (1,12,3); pelvis = 0.25 R + 0.75 A = (1, 9.5, 3)
    # Z-up -> Y-up: (x, y, z) -> (x, z, -y), then cm -> m
    np.testing.assert_allclose(j[0, 0], [0.01, 0.03, -0.095], atol=1e-12)
    np.testing.assert_allclose(j[0, 1], [0.01, 0.03, -0.12], atol=1e-12)
    j20 = bvh.bvh_to_joints(b, jm)
    assert j20.shape == (bvh.resample_length(3, 30, 20), 22, 3)


@pytest.mark.parametrize(
    "edit, words",
    [
        (lambda s: s.replace('left_hip = "A"\n', ""), "lacks ['left_hip']"),
        (lambda s: s + 'tail = "A"\n', "unknown HumanML3D joint"),
        (lambda s: s.replace("0.75", "0.7"), "sum to"),
        (lambda s: s.replace('up_axis = "z"', 'up_axis = "w"'), "up_axis"),
        (lambda s: s.replace("unit_scale = 0.01", "unit_scale = -1"), "unit_scale"),
        (lambda s: s.replace('up_axis = "z"', 'axes = ["x", "x", "z"]'), "basis"),
        (lambda s: s.replace("[joints]", "[joints"), "line"),
    ],
)
def test_joint_map_errors(tmp_path, edit, words):
    p = tmp_path / "bad.toml"
    p.write_text(edit(JM_TOML))
    with pytest.raises(BvhError) as ei:
        bvh.load_joint_map(p)
    assert str(ei.value).startswith(str(p)), str(ei.value)
    assert words in str(ei.value)


def test_joint_map_missing_bvh_joint(tmp_path):
    p = tmp_path / "small.toml"
    p.write_text(JM_TOML.replace('right_wrist = "A"', 'right_wrist = "Hand_R"'))
    with pytest.raises(BvhError, match=r"^clip\.bvh:0: joint map 'small' needs joints missing from the file: Hand_R"):
        bvh.load_joint_map(p).apply(bvh.parse_bvh(SMALL, path="clip.bvh"))


def test_bundled_map_names_match_motion():
    from pmg import motion

    assert tuple(motion.JOINT_NAMES) == bvh.HML_JOINT_NAMES
    jm = bvh.load_joint_map("bandai_namco")
    assert jm.scale == 0.01 and jm.axes == ("x", "y", "z") and jm.position_channels == "replace"
    assert len(jm.sources) == 22


# A standing Character Creator body (CC_Base rig, cm, +Y up, facing +Z, left on +X): the
# joints the cc_base map reads, as (parent, position relative to the hip joints' height).
CC_STANDING = {
    "Hip": (None, (0.0, 2.3, 0.0)), "Pelvis": ("Hip", (0.0, 2.3, 0.0)),
    "L_Thigh": ("Pelvis", (9.7, 0.0, 0.0)), "L_Calf": ("L_Thigh", (9.5, -47.7, 0.5)),
    "L_Foot": ("L_Calf", (9.3, -97.5, 0.0)), "L_ToeBase": ("L_Foot", (9.3, -103.0, 12.5)),
    "R_Thigh": ("Pelvis", (-9.7, 0.0, 0.0)), "R_Calf": ("R_Thigh", (-9.5, -47.7, 0.5)),
    "R_Foot": ("R_Calf", (-9.3, -97.5, 0.0)), "R_ToeBase": ("R_Foot", (-9.3, -103.0, 12.5)),
    "Waist": ("Hip", (0.0, 9.7, 1.4)), "Spine01": ("Waist", (0.0, 13.2, 3.0)),
    "Spine02": ("Spine01", (0.0, 27.9, 1.2)), "NeckTwist01": ("Spine02", (0.0, 55.1, 1.0)),
    "Head": ("NeckTwist01", (0.0, 61.9, 2.0)),
    "L_Clavicle": ("Spine02", (5.6, 48.3, 1.0)), "L_Upperarm": ("L_Clavicle", (18.6, 48.3, 0.0)),
    "L_Forearm": ("L_Upperarm", (19.5, 23.1, 0.0)), "L_Hand": ("L_Forearm", (20.2, -2.6, 0.0)),
    "R_Clavicle": ("Spine02", (-5.6, 48.3, 1.0)), "R_Upperarm": ("R_Clavicle", (-18.6, 48.3, 0.0)),
    "R_Forearm": ("R_Upperarm", (-19.5, 23.1, 0.0)), "R_Hand": ("R_Forearm", (-20.2, -2.6, 0.0)),
}


def _cc_bvh(frames: int = 2, t_pose_first: bool = False) -> str:
    """CC_STANDING as a BVH at 60 fps, each frame 10 cm further along +Z than the one
    before, no rotation; with ``t_pose_first`` the first frame has the upper arms turned
    90 degrees out to the sides (a T-pose)."""
    kids: dict = {}
    for name, (parent, _) in CC_STANDING.items():
        kids.setdefault(parent, []).append(name)

    def node(name: str, depth: int) -> list[str]:
        parent, pos = CC_STANDING[name]
        base = CC_STANDING[parent][1] if parent else (0.0, -100.0, 0.0)
        off = " ".join(f"{a - b:.2f}" for a, b in zip(pos, base))
        pad = "  " * depth
        head = f"{pad}ROOT CC_Base_{name}" if parent is None else f"{pad}JOINT CC_Base_{name}"
        chans = "6 Xposition Yposition Zposition Zrotation Xrotation Yrotation" if parent is None \
            else "3 Zrotation Xrotation Yrotation"
        lines = [head, pad + "{", f"{pad}  OFFSET {off}", f"{pad}  CHANNELS {chans}"]
        for k in kids.get(name, []):
            lines += node(k, depth + 1)
        if name not in kids:
            lines += [f"{pad}  End Site", pad + "  {", f"{pad}    OFFSET 0 1 0", pad + "  }"]
        return lines + [pad + "}"]

    order = [line.split()[1][len("CC_Base_"):] for line in node("Hip", 0) if line.split()[0] in ("ROOT", "JOINT")]
    hip = CC_STANDING["Hip"][1]
    rows = []
    for f in range(frames):
        rot = {n: [0.0, 0.0, 0.0] for n in order[1:]}  # Z X Y
        if t_pose_first and f == 0:
            rot["L_Upperarm"][0], rot["R_Upperarm"][0] = 90.0, -90.0
        rows.append(" ".join([f"{hip[0]} {hip[1] + 100.0} {hip[2] + 10.0 * f} 0 0 0"]
                             + [f"{z} {x} {y}" for n in order[1:] for z, x, y in [rot[n]]]))
    return "\n".join(["HIERARCHY", *node("Hip", 0), "MOTION", f"Frames: {frames}", "Frame Time: 0.0166667",
                      *rows]) + "\n"


def test_cc_base_map_puts_the_spine_where_humanml3d_has_it():
    b = bvh.parse_bvh(_cc_bvh(), path="cc.bvh")
    j = bvh.bvh_to_joints(b, "cc_base", fps=None)
    assert j.shape == (2, 22, 3)
    names = bvh.HML_JOINT_NAMES
    y = {n: j[0, k, 1] for k, n in enumerate(names)}
    hips = 0.5 * (y["left_hip"] + y["right_hip"])
    # metres: the hip joints 1.00 m above the file's y = 0 (the body stands on y = -3 cm)
    assert y["left_hip"] == pytest.approx(1.0, abs=1e-6)
    chain = ["left_ankle", "left_knee", "left_hip", "pelvis", "spine1", "spine2", "spine3", "neck", "head"]
    assert all(y[a] < y[b] for a, b in zip(chain[:-1], chain[1:]))
    # pelvis and spine at HumanML3D's shares of the hips-to-neck height
    for n, share in (("pelvis", 0.117), ("spine1", 0.30), ("spine2", 0.565), ("spine3", 0.655)):
        assert (y[n] - hips) / (y["neck"] - hips) == pytest.approx(share, abs=0.01), n
    # handedness: left on +X facing +Z (the toes ahead of the ankles)
    x = {n: j[0, k, 0] for k, n in enumerate(names)}
    assert x["left_hip"] > 0 > x["right_hip"] and x["left_wrist"] > 0 > x["right_wrist"]
    assert j[0, names.index("left_foot"), 2] > j[0, names.index("left_ankle"), 2] + 0.1
    # the root's position channels move every joint
    assert np.allclose(j[1] - j[0], [0.0, 0.0, 0.1], atol=1e-9)


def test_cmu_clip_folder_reads_a_cc_base_take_and_drops_its_leading_t_pose(tmp_path):
    """scripts/cmu_clip_folder.py: a BVH take with CC_Base joints is read with the cc_base
    map, and a first frame in T-pose (which some conversions put before the take) is
    dropped; a take without one keeps every frame."""
    F = load_script("cmu_clip_folder")
    with_t = tmp_path / "05_01.bvh"
    with_t.write_text(_cc_bvh(frames=7, t_pose_first=True))
    plain = tmp_path / "05_02.bvh"
    plain.write_text(_cc_bvh(frames=7))
    mapped = bvh.bvh_to_joints(bvh.load_bvh(with_t), "cc_base", fps=None)
    assert importer.is_t_pose(mapped[0]) and not importer.is_t_pose(mapped[1])
    assert len(importer.drop_rest_pose(mapped)[0]) == 6
    assert len(importer.drop_rest_pose(np.repeat(mapped[:1], 3, axis=0))[0]) == 3  # it stands in one: kept
    kept = F.bvh_joints(plain)
    dropped = F.bvh_joints(with_t)
    assert len(kept) == bvh.resample_length(7, 60.0, F.FPS) == 3
    assert len(dropped) == bvh.resample_length(6, 60.0, F.FPS) == 2
    # the dropped take starts at the second frame, its wrists hanging down
    assert np.allclose(dropped[0], mapped[1], atol=1e-9)
    assert np.all(dropped[:, [20, 21], 1] < dropped[:, [16, 17], 1] - 0.3)
    assert np.allclose(kept[0], mapped[1] - [0.0, 0.0, 0.1], atol=1e-9)


@pytest.mark.skipif(not WALK.exists(), reason="Bandai Namco data not present")
def test_bandai_clip_plausible_skeleton():
    b = bvh.load_bvh(WALK)
    assert b.num_frames == 273 and b.fps == 30.0 and len(b.joint_names) == 22
    j = bvh.bvh_to_joints(b, "bandai_namco")
    assert j.shape == (182, 22, 3)
    y = j[..., 1]
    floor = y.min()
    assert -0.01 < floor < 0.08  # toes sit ~4 cm above y = 0 in this data
    # y is up: head above pelvis above knees above ankles, every frame
    assert np.all(y[:, 15] > y[:, 0]) and np.all(y[:, 0] > y[:, 4]) and np.all(y[:, 4] > y[:, 7])
    # the head joint (skull base) at 1.3-1.8 m; stature (head joint + ~0.15 m) 1.4-2.0 m
    head = y[:, 15] - floor
    assert 1.3 < np.median(head) < 1.8
    assert 1.4 < np.median(head) + 0.15 < 2.0
    # feet near the floor: each foot's lowest point within 3 cm of the floor
    for jt in (10, 11):
        assert y[:, jt].min() - floor < 0.03
    # bones: thigh ~0.39 m, shin ~0.41 m, constant
    thigh = np.linalg.norm(j[:, 4] - j[:, 1], axis=-1)
    shin = np.linalg.norm(j[:, 7] - j[:, 4], axis=-1)
    assert np.allclose(thigh, 0.391, atol=0.005) and np.allclose(shin, 0.41, atol=0.005)
    # handedness: left joints on +X when facing +Z (forward = up x across, across = R - L)
    across = (j[:, 2] - j[:, 1]) + (j[:, 17] - j[:, 16])
    fwd = np.cross([0.0, 1.0, 0.0], across)
    left = j[:, 16] - j[:, 17]
    # left is on the +X side of forward = +Z, i.e. cross(forward, up) points right (-X)
    right_dir = np.cross(fwd, [0.0, 1.0, 0.0])
    assert np.all(np.sum(left * right_dir, -1) < 0)
    # the walk goes forward along the facing (within 45 degrees)
    d = j[-1, 0] - j[0, 0]
    d[1] = 0
    f0 = fwd[0] / np.linalg.norm(fwd[0])
    assert d @ f0 > 0.7 * np.linalg.norm(d) and np.linalg.norm(d) > 5
    # pelvis blend: ~8 cm above the hip joints (SMPL-like)
    assert 0.06 < np.median(y[:, 0] - 0.5 * (y[:, 1] + y[:, 2])) < 0.11
