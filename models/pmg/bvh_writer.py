"""BVH files of the service's motions: what Blender, Maya and MotionBuilder import.

The hierarchy is the 22-joint skeleton of ``pmg.skeleton`` with HumanIK / Mixamo-style
names (``BVH_NAMES``), in BVH order: each leg, then spine, neck and head, then each arm
(docs/motion.md "BVH"). Everything follows from that module's layout, which is already
BVH's: a joint's rotation moves its children by their offsets.

- Units metres, +Y up, the character's rest pose facing +Z (a T-pose: every rotation
  channel 0 gives ``pmg.skeleton``'s rest pose); 20 fps (``Frame Time: 0.05``).
- ``OFFSET`` of each joint = its offset in ``pmg.skeleton`` (frame 0's skeleton); the
  root's is 0 and its position channels carry the root joint. End Sites extend each leaf
  along its rest direction by half its bone.
- Channels: the root ``Xposition Yposition Zposition`` then its rotations, every other
  joint its three rotations, degrees, in the order of ``ROTATION_ORDERS`` (``Zrotation
  Xrotation Yrotation`` means ``R = Rz Rx Ry``). Each joint's middle axis is the one its
  bone twists about (legs and spine ZYX, arms ZXY, feet XZY) and the root's is X: a
  Euler order meets gimbal lock when its middle angle reaches 90 degrees, and that way no
  swing of a limb and no turn of the body does (with one order for all, a knee bent
  90 degrees or a character turned 90 degrees would).
- Angles are made continuous from frame to frame (of the two Euler triples of a rotation
  and their 360-degree turns, the one nearest the previous frame's), so that a tool that
  interpolates between frames does not spin a joint the long way round.
- When the skeleton changes over the motion (keyframes of differently sized characters:
  ``pmg.skeleton`` lerps their offsets), every non-root joint also gets ``Xposition
  Yposition Zposition`` channels that carry its offset of that frame (they replace the
  ``OFFSET``, as ``pmg.bvh`` reads them), so the file still reproduces the joints exactly.

The Rust service writes the same file (server/src/export/bvh.rs).
"""

from __future__ import annotations

import numpy as np

from .motion import FPS, NUM_JOINTS, PARENTS
from .skeleton import REST_DIRECTIONS

#: BVH joint names of the 22 joints, in pmg (HumanML3D) joint order.
BVH_NAMES: tuple[str, ...] = (
    "Hips", "LeftUpLeg", "RightUpLeg", "Spine", "LeftLeg", "RightLeg", "Spine1",
    "LeftFoot", "RightFoot", "Spine2", "LeftToe", "RightToe", "Neck",
    "LeftShoulder", "RightShoulder", "Head", "LeftArm", "RightArm",
    "LeftForeArm", "RightForeArm", "LeftHand", "RightHand",
)
#: pmg joint index of each BVH joint, in file order (depth first: legs, spine, arms).
BVH_ORDER: tuple[int, ...] = (0, 1, 4, 7, 10, 2, 5, 8, 11, 3, 6, 9, 12, 15, 13, 16, 18, 20, 14, 17, 19, 21)
#: Euler order of each joint's rotation channels (pmg joint order): the middle angle, the
#: one that meets gimbal lock at 90 degrees, is about the bone the rotation moves (its
#: twist, small in any human motion); the root's is X (pitch), never the yaw.
ROTATION_ORDERS: tuple[str, ...] = (
    "ZXY", "ZYX", "ZYX", "ZYX", "ZYX", "ZYX", "ZYX", "XZY", "XZY", "ZYX", "XZY", "XZY",
    "ZYX", "ZXY", "ZXY", "ZYX", "ZXY", "ZXY", "ZXY", "ZXY", "ZXY", "ZXY",
)
#: Offsets that change by less than this (m) over the motion count as one skeleton.
SKELETON_TOLERANCE = 1e-6


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices [..., 3, 3] of unit quaternions [..., 4] (w, x, y, z)."""
    w, x, y, z = np.moveaxis(np.asarray(q, np.float64), -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def matrix_to_euler(m: np.ndarray, order: str) -> np.ndarray:
    """Euler angles [..., 3] (radians, in ``order``) with ``m = R_order[0](a) R_order[1](b)
    R_order[2](c)`` for a Tait-Bryan order (three different axes); b in [-pi/2, pi/2]. At
    gimbal lock (|cos b| < 1e-9) c = 0."""
    m = np.asarray(m, np.float64)
    i, j, k = ("XYZ".index(a) for a in order)
    s = 1.0 if (j - i) % 3 == 1 else -1.0  # +1 for the cyclic orders XYZ, YZX, ZXY
    b = np.arcsin(np.clip(s * m[..., i, k], -1.0, 1.0))
    lock = np.hypot(m[..., i, i], m[..., i, j]) < 1e-9
    a = np.where(lock, np.arctan2(s * m[..., k, j], m[..., j, j]), np.arctan2(-s * m[..., j, k], m[..., k, k]))
    c = np.where(lock, 0.0, np.arctan2(-s * m[..., i, j], m[..., i, i]))
    return np.stack([a, b, c], axis=-1)


def continuous_euler(angles: np.ndarray) -> np.ndarray:
    """Euler triples [N, 3] (radians, any Tait-Bryan order) made continuous along N: frame
    t takes, of (a, b, c) and (a + pi, pi - b, c + pi) with each angle moved by whole turns nearest
    frame t-1's, the one with the smaller summed change (the same rotation either way)."""
    out = np.array(angles, np.float64)
    for t in range(1, len(out)):
        prev = out[t - 1]
        a, b, c = out[t]
        best, cost = None, np.inf
        for cand in (np.array([a, b, c]), np.array([a + np.pi, np.pi - b, c + np.pi])):
            cand = cand + 2 * np.pi * np.round((prev - cand) / (2 * np.pi))
            c = float(np.abs(cand - prev).sum())
            if c < cost:
                best, cost = cand, c
        out[t] = best
    return out


def check_motion(writer: str, joints: np.ndarray, rotations: np.ndarray, offsets: np.ndarray) -> bool:
    """Whether the skeleton changes over the motion (then every joint's offset is
    animated too); ValueError naming ``writer`` for arrays of the wrong shapes."""
    n = len(joints)
    if n == 0 or rotations.shape != (n, NUM_JOINTS, 4) or offsets.shape != (n, NUM_JOINTS, 3):
        raise ValueError(f"{writer}: joints {joints.shape}, rotations {rotations.shape}, offsets {offsets.shape}")
    return bool(np.abs(np.asarray(offsets, np.float64) - offsets[:1]).max() > SKELETON_TOLERANCE)


def _fmt(v: float) -> str:
    s = f"{v:.6f}"
    return "0.000000" if s == "-0.000000" else s


def write_bvh(joints: np.ndarray, rotations: np.ndarray, offsets: np.ndarray, fps: float = FPS) -> str:
    """The BVH text of one motion: world ``joints`` [N, 22, 3] (only the root is read),
    local ``rotations`` [N, 22, 4] and ``offsets`` [N, 22, 3] in ``pmg.skeleton``'s layout
    (``pmg.output.Output``'s fields)."""
    joints, rotations, offsets = (np.asarray(x, np.float64) for x in (joints, rotations, offsets))
    moving = check_motion("write_bvh", joints, rotations, offsets)
    n = len(joints)
    euler = np.degrees(np.stack([continuous_euler(matrix_to_euler(quat_to_matrix(rotations[:, j]), ROTATION_ORDERS[j]))
                                 for j in range(NUM_JOINTS)], axis=1))  # [N, 22, 3]
    children = {j: [c for c in BVH_ORDER if PARENTS[c] == j] for j in range(NUM_JOINTS)}
    lines = ["HIERARCHY"]

    def emit(j: int, depth: int) -> None:
        pad = "\t" * depth
        if j == 0:
            lines.append(f"ROOT {BVH_NAMES[j]}")
            off = np.zeros(3)
        else:
            lines.append(f"{pad}JOINT {BVH_NAMES[j]}")
            off = offsets[0, j]
        lines.append(pad + "{")
        lines.append(f"{pad}\tOFFSET {' '.join(_fmt(v) for v in off)}")
        pos = j == 0 or moving
        rot_channels = " ".join(f"{a}rotation" for a in ROTATION_ORDERS[j])
        lines.append(f"{pad}\tCHANNELS {6 if pos else 3} {'Xposition Yposition Zposition ' if pos else ''}{rot_channels}")
        if children[j]:
            for c in children[j]:
                emit(c, depth + 1)
        else:
            end = REST_DIRECTIONS[j] * 0.5 * np.linalg.norm(offsets[0, j])
            lines.append(f"{pad}\tEnd Site")
            lines.append(pad + "\t{")
            lines.append(f"{pad}\t\tOFFSET {' '.join(_fmt(v) for v in end)}")
            lines.append(pad + "\t}")
        lines.append(pad + "}")

    emit(0, 0)
    lines += ["MOTION", f"Frames: {n}", f"Frame Time: {1.0 / fps:.6f}"]
    for t in range(n):
        row: list[float] = []
        for j in BVH_ORDER:
            if j == 0:
                row += list(joints[t, 0])
            elif moving:
                row += list(offsets[t, j])
            row += list(euler[t, j])
        lines.append(" ".join(_fmt(v) for v in row))
    return "\n".join(lines) + "\n"


def bvh_joints(text: str) -> np.ndarray:
    """Joints [N, 22, 3] in pmg order of a BVH text written by :func:`write_bvh`, read back
    by ``pmg.bvh`` (an independent reader: the round-trip check)."""
    from .bvh import parse_bvh

    b = parse_bvh(text)
    pos = b.forward_kinematics()
    names = b.joint_names
    return pos[:, [names.index(BVH_NAMES[j]) for j in range(NUM_JOINTS)]]


__all__ = ["BVH_NAMES", "BVH_ORDER", "ROTATION_ORDERS", "write_bvh", "bvh_joints", "quat_to_matrix",
           "matrix_to_euler", "continuous_euler"]
