"""Writes an evaluation folder (pmg.data layout) from CMU motion capture clips: motion
from another source than the Bandai Namco training data, of kinds the model has not
seen (punches, sword fights, jumps, walks on uneven ground), so that

    pmg-eval --bundle models/bundles/default --data DIR --split test --clips 64

measures the model on it. The CMU Graphics Lab Motion Capture Database
(mocap.cs.cmu.edu) is free for research and commercial use; its files are not in this
repository. Put them in one folder, as CMU ships them or as the cgspeed BVH conversion
names them:

- ``NN.asf`` with ``NN_MM.amc`` (subject NN's skeleton, its takes; 120 fps);
- ``NN_MM.bvh``: the cgspeed conversion (Hips, LeftHip, LeftKnee, ..., CMU length units),
  or a conversion to Reallusion's CC_Base rig (CC_Base_Hip, ..., centimetres; read with the
  bundled joint map ``cc_base``). A first frame in T-pose, which some conversions put
  before the take, is dropped.

The figures in docs/default-model.md used subjects 01 to 03 as ASF/AMC (from the public
GitHub copy cyun9601/CMU-MOCAP-Data, data/CMU/asfamc/subjects/) and takes 131_01 to
131_03 as BVH (yuki-koyama/bvh11, resources/): 33 windows of the 18 takes in CAPTIONS.
A second folder held subjects 05 to 07 (ballet, basketball dribbles, walks) as CC_Base BVH
(DragonForgedTheArtist/IClone-CMU-Mocap, All_BVH/subjects/00N/00N_MM.bvh, saved as
0N_MM.bvh; 06_13 is not in that copy).

Each take is resampled to 20 fps, its floor set at its lowest foot joint, and cut into
windows of 120 frames (a take of 49 to 120 frames is one window of its own length); at
most ``--max-windows`` windows per take, spread over it. The caption of each take comes
from ``CAPTIONS`` (the CMU index's description, as a sentence) or ``--captions FILE``
(lines ``NN_MM<TAB>caption``); a take without one is skipped (and named).

    python models/scripts/cmu_clip_folder.py --src /tmp/cmu/src --out /tmp/cmu/folder
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from pmg import bvh as bvhmod  # noqa: E402
from pmg import importer  # noqa: E402
from pmg import motion  # noqa: E402

UNIT = 2.54 / 0.45 / 100.0  # CMU's length unit (inches / 0.45) in metres
FPS = 20.0
WINDOW = 120  # feature frames
MIN_FRAMES = 49  # feature frames

# the CMU index's descriptions of the takes measured in docs/default-model.md
CAPTIONS = {
    "01_01": "a person jumps forward several times and turns around",
    "02_01": "a person walks forward",
    "02_02": "a person walks forward",
    "02_03": "a person jogs forward",
    "02_04": "a person jumps and balances",
    "02_05": "a person punches and strikes with the fists",
    "02_06": "a person bends over, scoops something up, rises and lifts an arm",
    "02_07": "a person fights with a sword",
    "02_08": "a person fights with a sword",
    "02_09": "a person fights with a sword",
    "02_10": "a person washes themself",
    "03_01": "a person walks over uneven ground",
    "03_02": "a person walks over uneven ground",
    "03_03": "a person walks over uneven ground",
    "03_04": "a person walks over uneven ground",
    "05_01": "a person walks forward",
    "05_02": "a person dances with expressive arms and spins in a pirouette",
    "05_03": "a person dances an arabesque to the side, turns and folds the arms",
    "05_04": "a person dances an arabesque to the side, folds the arms and bends back",
    "05_05": "a person dances, raises a leg above the hip and leaps while turning",
    "05_06": "a person dances, starting like a cartwheel, spins and leaps",
    "05_07": "a person dances small leaps, an arabesque, a pirouette and a turn",
    "05_08": "a person dances, circles a leg in the air, leaps and turns",
    "05_09": "a person dances gliding steps forward and back and an arabesque",
    "05_10": "a person dances gliding steps forward and back and an arabesque",
    "05_11": "a person dances steps to the side and a pirouette",
    "05_12": "a person dances with the arms held high, points a foot and turns the upper body",
    "05_13": "a person dances small leaps and a pirouette",
    "05_14": "a person dances, lifts a foot to the knee and does an arabesque",
    "05_15": "a person dances, lifts a foot to the knee and does an arabesque",
    "05_16": "a person dances a cutting step and leaps while turning",
    "05_17": "a person dances a cutting step and a big turning leap",
    "05_18": "a person dances an arabesque, leaps while turning and bends back",
    "05_19": "a person dances an arabesque, leaps while turning and bends back",
    "05_20": "a person dances an arabesque, leaps while turning and bends back",
    "06_01": "a person walks forward",
    "06_02": "a person dribbles a basketball while moving forward",
    "06_03": "a person dribbles a basketball while moving forward",
    "06_04": "a person dribbles a basketball while moving forward",
    "06_05": "a person dribbles a basketball while moving forward",
    "06_06": "a person dribbles a basketball while moving backward",
    "06_07": "a person dribbles a basketball while moving backward",
    "06_08": "a person dribbles a basketball while moving sideways",
    "06_09": "a person dribbles a basketball while moving sideways",
    "06_10": "a person dribbles a basketball forward and turns left",
    "06_11": "a person dribbles a basketball forward and turns right",
    "06_12": "a person dribbles a basketball forward, turns right and crosses over",
    "06_14": "a person dribbles a basketball, crosses over and shoots",
    "06_15": "a person dribbles a basketball and shoots",
    "07_01": "a person walks forward",
    "07_02": "a person walks forward",
    "07_03": "a person walks forward",
    "07_04": "a person walks forward slowly",
    "07_05": "a person walks forward slowly",
    "07_06": "a person walks forward",
    "07_07": "a person walks forward",
    "07_08": "a person walks forward",
    "07_09": "a person walks forward",
    "07_10": "a person walks forward",
    "07_11": "a person walks forward",
    "07_12": "a person walks forward briskly",
    "131_01": "a person starts walking and then stops",
    "131_02": "a person starts walking and then stops",
    "131_03": "a person starts hopping and then stops",
}

# The cgspeed BVH skeleton -> the 22 HumanML3D joints (pmg.bvh joint-map format).
BVH_MAP = {
    "skeleton": {"name": "cmu_cgspeed", "unit_scale": UNIT, "up_axis": "y"},
    "joints": {
        "pelvis": "Hips", "left_hip": "LeftHip", "right_hip": "RightHip", "spine1": "Chest",
        "left_knee": "LeftKnee", "right_knee": "RightKnee", "spine2": "Chest2",
        "left_ankle": "LeftAnkle", "right_ankle": "RightAnkle",
        "spine3": {"blend": [["Chest2", 0.8], ["Neck", 0.2]]},
        "left_foot": "LeftToe", "right_foot": "RightToe", "neck": "Neck",
        "left_collar": {"blend": [["LeftCollar", 0.5], ["LeftShoulder", 0.5]]},
        "right_collar": {"blend": [["RightCollar", 0.5], ["RightShoulder", 0.5]]},
        "head": "Head", "left_shoulder": "LeftShoulder", "right_shoulder": "RightShoulder",
        "left_elbow": "LeftElbow", "right_elbow": "RightElbow",
        "left_wrist": "LeftWrist", "right_wrist": "RightWrist",
    },
}


# --------------------------------------------------------------------------------------------
# ASF/AMC: an ASF bone's position is its tip (its end away from the parent)
# --------------------------------------------------------------------------------------------


def _rot(axis: int, deg: np.ndarray) -> np.ndarray:
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    m = np.zeros(np.shape(a) + (3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    m[..., axis, axis] = 1.0
    m[..., i, i] = m[..., j, j] = c
    m[..., i, j], m[..., j, i] = -s, s
    return m


def _euler_xyz(x, y, z) -> np.ndarray:
    """R = Rz Ry Rx (about x first), the ASF/AMC order."""
    return _rot(2, z) @ _rot(1, y) @ _rot(0, x)


def read_asf(path: Path) -> tuple[dict, dict]:
    """(bones {name: {"dir", "len", "axis", "dof"}}, parent {child: parent})."""
    bones, parent, mode, cur = {}, {}, None, None
    for n, line in enumerate(path.read_text().splitlines(), 1):
        w = line.split()
        if not w:
            continue
        if w[0].startswith(":"):
            mode = w[0]
            continue
        if mode == ":bonedata":
            if w[0] == "begin":
                cur = {"dof": [], "axis": [0.0, 0.0, 0.0]}
            elif w[0] == "end":
                bones[cur["name"]] = cur
            elif w[0] == "name":
                cur["name"] = w[1]
            elif w[0] == "direction":
                cur["dir"] = np.array([float(v) for v in w[1:4]])
            elif w[0] == "length":
                cur["len"] = float(w[1])
            elif w[0] == "axis":
                if w[4].upper() != "XYZ":
                    raise SystemExit(f"{path}:{n}: axis order {w[4]} (only XYZ is read)")
                cur["axis"] = [float(v) for v in w[1:4]]
            elif w[0] == "dof":
                cur["dof"] = w[1:]
        elif mode == ":hierarchy" and w[0] not in ("begin", "end"):
            for child in w[1:]:
                parent[child] = w[0]
    return bones, parent


def amc_tips(asf: Path, amc: Path) -> dict[str, np.ndarray]:
    """Forward kinematics of an AMC take: {bone: tip positions [T, 3] in metres}, "root"
    the root's position."""
    bones, parent = read_asf(asf)
    frames, cur = [], None
    for line in amc.read_text().splitlines():
        w = line.split()
        if not w or w[0][0] in "#:":
            continue
        if len(w) == 1 and w[0].isdigit():
            cur = {}
            frames.append(cur)
        elif cur is not None:
            cur[w[0]] = [float(v) for v in w[1:]]
    if not frames:
        raise SystemExit(f"{amc}: no frames")
    root = np.array([f["root"] for f in frames])  # TX TY TZ RX RY RZ
    glob = {"root": _euler_xyz(root[:, 3], root[:, 4], root[:, 5])}
    tip = {"root": root[:, :3] * UNIT}
    order, todo = [], ["root"]
    while todo:
        b = todo.pop(0)
        order.append(b)
        todo += [c for c, p in parent.items() if p == b]
    for b in order[1:]:
        bd = bones[b]
        c = _euler_xyz(*bd["axis"])
        ang = np.zeros((len(frames), 3))
        for k, d in enumerate(bd["dof"]):
            ang[:, "xyz".index(d[1])] = [f.get(b, [0.0] * 3)[k] for f in frames]
        local = c @ _euler_xyz(ang[:, 0], ang[:, 1], ang[:, 2]) @ c.T
        glob[b] = glob[parent[b]] @ local
        tip[b] = tip[parent[b]] + np.einsum("tij,j->ti", glob[b], bd["dir"] * bd["len"] * UNIT)
    return tip


def _mix(a: np.ndarray, b: np.ndarray, w: float) -> np.ndarray:
    return (1.0 - w) * a + w * b


def amc_joints(tip: dict[str, np.ndarray]) -> np.ndarray:
    """The 22 HumanML3D joints [T, 22, 3] of a take's bone tips."""
    t = tip
    m = {
        "pelvis": t["root"], "left_hip": t["lhipjoint"], "right_hip": t["rhipjoint"],
        "spine1": t["lowerback"], "left_knee": t["lfemur"], "right_knee": t["rfemur"],
        "spine2": t["upperback"], "left_ankle": t["ltibia"], "right_ankle": t["rtibia"],
        "spine3": _mix(t["upperback"], t["thorax"], 0.3),
        "left_foot": t["lfoot"], "right_foot": t["rfoot"], "neck": t["lowerneck"],
        "left_collar": _mix(t["thorax"], t["lclavicle"], 0.5),
        "right_collar": _mix(t["thorax"], t["rclavicle"], 0.5),
        "head": _mix(t["upperneck"], t["head"], 0.5),
        "left_shoulder": t["lclavicle"], "right_shoulder": t["rclavicle"],
        "left_elbow": t["lhumerus"], "right_elbow": t["rhumerus"],
        "left_wrist": t["lradius"], "right_wrist": t["rradius"],
    }
    return np.stack([m[n] for n in bvhmod.HML_JOINT_NAMES], axis=1)


# --------------------------------------------------------------------------------------------


def bvh_joints(path: Path) -> np.ndarray:
    """[T, 22, 3] of a BVH take at its own rate: the cgspeed or the CC_Base skeleton, by
    its joint names; a leading T-pose frame dropped."""
    b = bvhmod.load_bvh(path)
    if "CC_Base_Hip" in b.joint_names:
        jmap = bvhmod.load_joint_map("cc_base")
    else:
        jmap = bvhmod.joint_map_from_dict(BVH_MAP)
    j, _ = importer.drop_rest_pose(jmap.apply(b))
    return bvhmod.resample(j, b.fps, FPS)


def take_joints(src: Path, take: str) -> np.ndarray:
    """[T, 22, 3] at 20 fps, floor at the lowest foot joint."""
    bvh = src / f"{take}.bvh"
    if bvh.is_file():
        j = bvh_joints(bvh)
    else:
        j = bvhmod.resample(amc_joints(amc_tips(src / f"{take.split('_')[0]}.asf", src / f"{take}.amc")), 120.0, FPS)
    return j - np.array([0.0, j[:, [7, 8, 10, 11], 1].min(), 0.0])


def window_starts(frames: int, max_windows: int) -> list[tuple[int, int]]:
    """(start, joint frames) of a take's windows."""
    n = (frames - 1) // WINDOW
    if n == 0:
        return [(0, frames)] if frames - 1 >= MIN_FRAMES else []
    starts = [k * WINDOW for k in range(n)]
    if n > max_windows:
        starts = [starts[i] for i in np.linspace(0, n - 1, max_windows).round().astype(int)]
    return [(s, WINDOW + 1) for s in starts]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--src", required=True, type=Path, help="folder of NN.asf + NN_MM.amc and/or NN_MM.bvh")
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--captions", type=Path, help="lines 'NN_MM<TAB>caption' (adds to or replaces CAPTIONS)")
    ap.add_argument("--max-windows", type=int, default=4)
    args = ap.parse_args()
    captions = dict(CAPTIONS)
    if args.captions:
        for n, line in enumerate(args.captions.read_text().splitlines(), 1):
            if line.strip():
                take, sep, text = line.partition("\t")
                if not sep or not text.strip():
                    raise SystemExit(f"{args.captions}:{n}: expected 'NN_MM<TAB>caption'")
                captions[take.strip()] = text.strip()
    takes = sorted({p.stem for p in args.src.glob("*.amc")} | {p.stem for p in args.src.glob("*.bvh")})
    missing = [t for t in takes if t not in captions]
    if missing:
        print(f"skipped, no caption (give --captions): {', '.join(missing)}")
    takes = [t for t in takes if t in captions]
    if not takes:
        raise SystemExit(f"{args.src}: no .amc or .bvh take with a caption")
    for sub in ("new_joint_vecs", "new_joints", "texts"):
        (args.out / sub).mkdir(parents=True, exist_ok=True)
    ids = []
    for take in takes:
        j = take_joints(args.src, take)
        wins = window_starts(len(j), args.max_windows)
        print(f"{take}: {len(j)} frames at 20 fps, {len(wins)} windows ({captions[take]!r})")
        for w, (s, length) in enumerate(wins):
            sid = f"cmu{take}_w{w}"
            feats = motion.joints_to_hml(j[s:s + length])
            np.save(args.out / "new_joint_vecs" / f"{sid}.npy", feats.astype(np.float32))
            np.save(args.out / "new_joints" / f"{sid}.npy", motion.hml_to_joints(feats).astype(np.float32))
            (args.out / "texts" / f"{sid}.txt").write_text(f"{captions[take]}#a/DET person/NOUN#0.0#0.0\n")
            ids.append(sid)
    for split in ("train", "test"):
        (args.out / f"{split}.txt").write_text("".join(i + "\n" for i in ids))
    print(f"wrote {args.out}: {len(ids)} windows of {len(takes)} takes")


if __name__ == "__main__":
    main()
