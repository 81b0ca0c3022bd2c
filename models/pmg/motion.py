"""Motion representation: HumanML3D 263-dim features and PMG's 267-dim variant.

Everything here is numpy. Public functions take and return float32 arrays and compute
in float64 inside. See ``docs/motion.md`` for the representation and every choice made.

Conventions (HumanML3D): 22 SMPL joints, metres, +Y up, 20 fps. Quaternions are
``(w, x, y, z)`` and ``qrot(q, v)`` rotates column vectors. ``R_y(phi)`` is
``[[c, 0, s], [0, 1, 0], [-s, 0, c]]`` and PMG applies it to row vectors:
``p_world = p_ric @ R_y(phi)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

# ---------------------------------------------------------------------------
# Skeleton constants
# ---------------------------------------------------------------------------

JOINT_NAMES: tuple[str, ...] = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee",
    "spine2", "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot",
    "neck", "left_collar", "right_collar", "head", "left_shoulder",
    "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
)
NUM_JOINTS = 22

KINEMATIC_CHAIN: tuple[tuple[int, ...], ...] = (
    (0, 2, 5, 8, 11),
    (0, 1, 4, 7, 10),
    (0, 3, 6, 9, 12, 15),
    (9, 14, 17, 19, 21),
    (9, 13, 16, 18, 20),
)

# Unit rest directions of each bone (parent -> joint); joint 0 has none.
RAW_OFFSETS = np.array(
    [
        [0, 0, 0], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, -1, 0],
        [0, 1, 0], [0, -1, 0], [0, -1, 0], [0, 1, 0], [0, 0, 1], [0, 0, 1],
        [0, 1, 0], [1, 0, 0], [-1, 0, 0], [0, 0, 1], [0, -1, 0], [0, -1, 0],
        [0, -1, 0], [0, -1, 0], [0, -1, 0], [0, -1, 0],
    ],
    dtype=np.float64,
)

PARENTS: tuple[int, ...] = tuple(
    [-1] + [next(c[i - 1] for c in KINEMATIC_CHAIN for i in range(1, len(c)) if c[i] == j)
            for j in range(1, NUM_JOINTS)]
)

# Bone lengths (metres) of the HumanML3D reference skeleton (the one every clip is
# retargeted to). Derived once from clip 012314 (already retargeted), mean over its
# 170 frames of |joint - parent| (spread < 2e-6 m); see docs/motion.md and
# tests/test_motion.py::test_reference_offsets_match_golden.
REFERENCE_BONE_LENGTHS = np.array(
    [
        0.0, 0.1030740, 0.1098835, 0.1315683, 0.3936233, 0.3901882, 0.1431903,
        0.4324335, 0.4256438, 0.0573647, 0.1433816, 0.1494191, 0.2193602,
        0.1374869, 0.1433830, 0.1030391, 0.1316141, 0.1229842, 0.2568398,
        0.2630920, 0.2660116, 0.2698759,
    ],
    dtype=np.float64,
)
REFERENCE_OFFSETS = (RAW_OFFSETS * REFERENCE_BONE_LENGTHS[:, None]).astype(np.float32)

FACE_JOINTS = (2, 1, 17, 16)  # r_hip, l_hip, r_shoulder, l_shoulder
FOOT_CONTACT_JOINTS = (7, 10, 8, 11)  # l_ankle, l_toe, r_ankle, r_toe (dims 259:263)
MIRROR_PAIRS = ((1, 2), (4, 5), (7, 8), (10, 11), (13, 14), (16, 17), (18, 19), (20, 21))
MIRROR_PERMUTATION = tuple(
    {**{a: b for a, b in MIRROR_PAIRS}, **{b: a for a, b in MIRROR_PAIRS}}.get(j, j)
    for j in range(NUM_JOINTS)
)

FPS = 20
HML_DIM = 263
PMG_DIM = 267
FOOT_CONTACT_THRESHOLD = 0.002  # squared per-frame displacement (m^2), HumanML3D
FACING_SMOOTH_SIGMA = 20.0  # frames, gaussian smoothing of the facing for features

# HumanML3D feature groups (263) and their offsets inside the 267 layout (+4).
HML_GROUPS: dict[str, slice] = {
    "root_rot_vel": slice(0, 1),
    "root_lin_vel": slice(1, 3),
    "root_y": slice(3, 4),
    "ric": slice(4, 67),
    "rot6d": slice(67, 193),
    "local_vel": slice(193, 259),
    "foot_contact": slice(259, 263),
}
PMG_YAW = 0
PMG_ROOT = slice(1, 4)
PMG_HML = slice(4, 267)
PMG_RIC = slice(8, 71)
PMG_CONTACT = slice(263, 267)

GIVEN_DIMS = np.concatenate([np.arange(0, 4), np.arange(8, 71), np.arange(263, 267)]).astype(np.int64)

# Foot-contact heights for single-pose keyframes: [ankle, toe, ankle, toe] metres.
# See docs/motion.md ("Keyframe contact heights") for how these were chosen.
DEFAULT_CONTACT_HEIGHT = (0.12, 0.05, 0.12, 0.05)


def given_mask() -> np.ndarray:
    """bool[267]: True on the dims a given frame carries (GIVEN_DIMS)."""
    m = np.zeros(PMG_DIM, dtype=bool)
    m[GIVEN_DIMS] = True
    return m


def mask_given(norm267: np.ndarray) -> np.ndarray:
    """Copy of ``norm267`` [..., 267] with every non-given dim set to 0."""
    x = np.array(norm267, copy=True)
    if x.shape[-1] != PMG_DIM:
        raise ValueError(f"expected last dim {PMG_DIM}, got shape {x.shape}")
    x[..., ~given_mask()] = 0
    return x


# ---------------------------------------------------------------------------
# Quaternion helpers (float64, (w, x, y, z))
# ---------------------------------------------------------------------------


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def _qinv(q: np.ndarray) -> np.ndarray:
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def _qrot(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors v [..., 3] by unit quaternions q [..., 4] (broadcasting)."""
    w = q[..., :1]
    u = q[..., 1:]
    uv = np.cross(u, v)
    uuv = np.cross(u, uv)
    return v + 2.0 * (w * uv + uuv)


def _qbetween(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Shortest-arc unit quaternion taking direction u to direction v ([..., 3])."""
    u, v = np.broadcast_arrays(u, v)
    nu = np.linalg.norm(u, axis=-1, keepdims=True)
    nv = np.linalg.norm(v, axis=-1, keepdims=True)
    w = nu * nv + np.sum(u * v, axis=-1, keepdims=True)
    q = np.concatenate([w, np.cross(u, v)], axis=-1)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    bad = (n[..., 0] <= 1e-12 * np.maximum(nu * nv, 1e-300)[..., 0])
    if np.any(bad):  # opposite directions: half turn about any axis perpendicular to u
        ub = u[bad] / np.maximum(nu[bad], 1e-300)
        ref = np.where(np.abs(ub[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
        axis = np.cross(ub, ref)
        axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
        q = q.copy()
        n = n.copy()
        q[bad] = np.concatenate([np.zeros((len(axis), 1)), axis], axis=-1)
        n[bad] = 1.0
    return q / n


def _qfix(q: np.ndarray) -> np.ndarray:
    """Flip quaternion signs along axis 0 so consecutive ones have dot >= 0."""
    out = q.copy()
    if len(q) < 2:
        return out
    flips = np.sum(q[1:] * q[:-1], axis=-1) < 0
    parity = (np.cumsum(flips, axis=0) % 2).astype(bool)
    out[1:][parity] *= -1
    return out


def _quat_to_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = np.moveaxis(q, -1, 0)
    s = 2.0 / np.sum(q * q, axis=-1)
    m = np.stack(
        [
            1 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w),
            s * (x * y + z * w), 1 - s * (x * x + z * z), s * (y * z - x * w),
            s * (x * z - y * w), s * (y * z + x * w), 1 - s * (x * x + y * y),
        ],
        axis=-1,
    )
    return m.reshape(q.shape[:-1] + (3, 3))


def _quat_to_cont6d(q: np.ndarray) -> np.ndarray:
    """6D rotation: the first two columns of the rotation matrix, column after column."""
    m = _quat_to_matrix(q)
    return np.concatenate([m[..., :, 0], m[..., :, 1]], axis=-1)


def _yaw_quat(angle: np.ndarray) -> np.ndarray:
    """Quaternion of a rotation by ``angle`` about +Y (column-vector convention)."""
    h = 0.5 * np.asarray(angle, dtype=np.float64)
    z = np.zeros_like(h)
    return np.stack([np.cos(h), z, np.sin(h), z], axis=-1)


def rot_y(phi: float | np.ndarray) -> np.ndarray:
    """``R_y(phi) = [[c,0,s],[0,1,0],[-s,0,c]]`` ([..., 3, 3], float64)."""
    phi = np.asarray(phi, dtype=np.float64)
    c, s = np.cos(phi), np.sin(phi)
    o, z = np.ones_like(phi), np.zeros_like(phi)
    return np.stack([c, z, s, z, o, z, -s, z, c], axis=-1).reshape(phi.shape + (3, 3))


def interpolate_held(n_frames: int, frames, values) -> np.ndarray:
    """[N, ...] float64: ``values`` [K, ...] at ``frames`` (K increasing frame indices),
    linear per component between consecutive frames and held before the first and after
    the last (``np.interp`` per component): the keyframes' interpolation of lerp
    (``pmg.evaluate``) and of the self-check, and the per-frame skeleton's offsets."""
    f = np.asarray(frames, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64)
    flat = v.reshape(len(f), -1)
    t = np.arange(n_frames, dtype=np.float64)
    out = np.stack([np.interp(t, f, flat[:, k]) for k in range(flat.shape[1])], axis=-1)
    return out.reshape((n_frames,) + v.shape[1:])


def interpolate_smooth(n_frames: int, frames, values) -> np.ndarray:
    """[N, ...] float64: ``values`` [K, ...] at ``frames`` (K increasing frame indices), a
    cubic Hermite spline per component between consecutive frames, held before the first
    and after the last. Its tangent at a frame is the slope from the frame before it to
    the one after (at the first and the last, the slope of their one segment), so it
    passes through every value with no kink in its velocity there; with two frames it is
    :func:`interpolate_held`'s line. The self-check's move toward the keyframes
    (``pmg.selfcheck.blend``): on the real takes, from 4 given frames on, it is nearer
    them than the line in 21 of 24 settings (docs/default-model.md)."""
    f = np.asarray(frames, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64)
    if len(f) < 3:
        return interpolate_held(n_frames, f, v)
    p = v.reshape(len(f), -1)
    lo = np.maximum(np.arange(len(f)) - 1, 0)
    hi = np.minimum(np.arange(len(f)) + 1, len(f) - 1)
    m = (p[hi] - p[lo]) / (f[hi] - f[lo])[:, None]
    t = np.arange(n_frames, dtype=np.float64)
    out = np.where((t <= f[0])[:, None], p[0], p[-1])
    inside = (t > f[0]) & (t < f[-1])
    ti = t[inside]
    i = np.searchsorted(f, ti, side="right") - 1  # f[i] <= t < f[i + 1]
    h = f[i + 1] - f[i]
    u = (ti - f[i]) / h
    h00, h10 = (1.0 + 2.0 * u) * (1.0 - u) ** 2, u * (1.0 - u) ** 2
    h01, h11 = u * u * (3.0 - 2.0 * u), u * u * (u - 1.0)
    out[inside] = (h00[:, None] * p[i] + (h10 * h)[:, None] * m[i]
                   + h01[:, None] * p[i + 1] + (h11 * h)[:, None] * m[i + 1])
    return out.reshape((n_frames,) + v.shape[1:])


# ---------------------------------------------------------------------------
# Facing, IK, FK
# ---------------------------------------------------------------------------


def _across(joints: np.ndarray) -> np.ndarray:
    r_hip, l_hip, r_sho, l_sho = FACE_JOINTS
    return (joints[..., r_hip, :] - joints[..., l_hip, :]) + (joints[..., r_sho, :] - joints[..., l_sho, :])


def facing_direction(joints: np.ndarray) -> np.ndarray:
    """Unit horizontal forward direction [..., 3] of poses [..., 22, 3] (float64).

    ``across = (r_hip - l_hip) + (r_shoulder - l_shoulder)`` projected to XZ,
    ``forward = cross(up, across)``, normalized. Raises ValueError when a pose has no
    horizontal across direction.
    """
    a = _across(np.asarray(joints, dtype=np.float64))
    fwd = np.stack([a[..., 2], np.zeros_like(a[..., 0]), -a[..., 0]], axis=-1)
    n = np.linalg.norm(fwd, axis=-1, keepdims=True)
    if np.any(n <= 1e-9):
        raise ValueError("pose has no horizontal facing direction (hips and shoulders give a vertical or zero across vector)")
    return fwd / n


def facing_yaw(joints: np.ndarray) -> np.ndarray:
    """phi [...] such that R_y(phi) (column convention) takes the forward to +Z,
    i.e. forward = (-sin phi, 0, cos phi)."""
    f = facing_direction(joints)
    return np.arctan2(-f[..., 0], f[..., 2])


def _gaussian_smooth(x: np.ndarray, sigma: float) -> np.ndarray:
    """1-D gaussian smoothing along axis 0, edge ('nearest') padding, kernel radius
    round(4 sigma): the filter HumanML3D applies to the facing direction."""
    radius = int(4.0 * sigma + 0.5)
    k = np.arange(-radius, radius + 1, dtype=np.float64)
    w = np.exp(-0.5 * (k / sigma) ** 2)
    w /= w.sum()
    pad = np.concatenate([np.repeat(x[:1], radius, axis=0), x, np.repeat(x[-1:], radius, axis=0)], axis=0)
    n = len(x)
    out = np.zeros_like(x)
    for i in range(2 * radius + 1):
        out += w[i] * pad[i:i + n]
    return out


def _root_quat(joints: np.ndarray, smooth: bool) -> np.ndarray:
    """Per-frame root (facing) quaternions of HumanML3D's inverse kinematics.

    Reproduces the dataset's code exactly, quirks included (they are baked into every
    published feature file): the hip term of ``across`` has the opposite sign of the one
    in FACE_JOINTS' definition (``(l_hip - r_hip) + (r_sho - l_sho)``), the forward
    ``cross(up, unit across)`` is optionally gaussian-smoothed over time (sigma 20 frames)
    before normalizing, and frame 0 is forced to the identity. See docs/motion.md.
    """
    _, _, r_sho, l_sho = FACE_JOINTS
    a = (joints[:, 1] - joints[:, 2]) + (joints[:, r_sho] - joints[:, l_sho])
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    fwd = np.cross(np.array([0.0, 1.0, 0.0]), a)  # not yet unit: smoothing acts on this
    if smooth:
        fwd = _gaussian_smooth(fwd, FACING_SMOOTH_SIGMA)
    fwd = fwd / np.linalg.norm(fwd, axis=-1, keepdims=True)
    q = _qbetween(fwd, np.array([0.0, 0.0, 1.0]))
    q[0] = (1.0, 0.0, 0.0, 0.0)
    return q


def inverse_kinematics(joints: np.ndarray, smooth_facing: bool = False) -> np.ndarray:
    """Local joint quaternions [N, 22, 4] (float64) of joint positions [N, 22, 3].

    Joint 0 holds the root (facing) rotation; joint j != 0 holds the rotation of the
    bone that ends at j relative to the accumulated rotation of its chain (every chain,
    the arm chains included, starts from the root rotation). FK of these quaternions
    with any bone lengths reproduces the bone directions.
    """
    joints = np.asarray(joints, dtype=np.float64)
    n = joints.shape[0]
    quats = np.zeros((n, NUM_JOINTS, 4))
    quats[..., 0] = 1.0
    root = _root_quat(joints, smooth_facing)
    quats[:, 0] = root
    for chain in KINEMATIC_CHAIN:
        r = root
        for a, b in zip(chain[:-1], chain[1:]):
            v = joints[:, b] - joints[:, a]
            v = v / np.linalg.norm(v, axis=-1, keepdims=True)
            world = _qbetween(np.broadcast_to(RAW_OFFSETS[b], v.shape), v)
            local = _qmul(_qinv(r), world)
            quats[:, b] = local
            r = _qmul(r, local)
    return quats


def forward_kinematics(quats: np.ndarray, root_pos: np.ndarray, offsets: np.ndarray | None = None) -> np.ndarray:
    """Joint positions [N, 22, 3] (float64) from local quaternions [N, 22, 4] (the
    inverse_kinematics layout), root positions [N, 3] and bone offsets [22, 3]
    (default REFERENCE_OFFSETS)."""
    offsets = np.asarray(REFERENCE_OFFSETS if offsets is None else offsets, dtype=np.float64)
    quats = np.asarray(quats, dtype=np.float64)
    out = np.zeros(quats.shape[:-2] + (NUM_JOINTS, 3))
    out[:, 0] = root_pos
    for chain in KINEMATIC_CHAIN:
        r = quats[:, 0]
        for a, b in zip(chain[:-1], chain[1:]):
            r = _qmul(r, quats[:, b])
            out[:, b] = _qrot(r, np.broadcast_to(offsets[b], out[:, b].shape)) + out[:, a]
    return out


def bone_lengths(joints: np.ndarray) -> np.ndarray:
    """|joint - parent| [..., 22] (0 for the root)."""
    joints = np.asarray(joints, dtype=np.float64)
    par = np.array(PARENTS[1:])
    lens = np.zeros(joints.shape[:-1])
    lens[..., 1:] = np.linalg.norm(joints[..., 1:, :] - joints[..., par, :], axis=-1)
    return lens


def retarget(joints: np.ndarray) -> np.ndarray:
    """Retarget [N, 22, 3] to the reference skeleton the way HumanML3D does: IK (facing
    not smoothed), FK with REFERENCE_OFFSETS, root trajectory scaled by the ratio of leg
    lengths (right thigh + shin, reference over source frame 0)."""
    joints = np.asarray(joints, dtype=np.float64)
    src = bone_lengths(joints[0])
    src_leg = src[5] + src[8]
    tgt_leg = REFERENCE_BONE_LENGTHS[5] + REFERENCE_BONE_LENGTHS[8]
    if not src_leg > 0:
        raise ValueError("source skeleton has zero leg length")
    quats = inverse_kinematics(joints, smooth_facing=False)
    return forward_kinematics(quats, joints[:, 0] * (tgt_leg / src_leg))


# ---------------------------------------------------------------------------
# joints <-> 263
# ---------------------------------------------------------------------------


def _check_joints(joints: np.ndarray, min_frames: int = 1) -> np.ndarray:
    j = np.asarray(joints)
    if j.ndim != 3 or j.shape[1:] != (NUM_JOINTS, 3):
        raise ValueError(f"expected joints [N, 22, 3], got shape {j.shape}")
    if j.shape[0] < min_frames:
        raise ValueError(f"need at least {min_frames} frames, got {j.shape[0]}")
    if not np.all(np.isfinite(j)):
        raise ValueError("joints contain NaN or inf")
    return j.astype(np.float64)


def foot_contacts(positions: np.ndarray, threshold: float = FOOT_CONTACT_THRESHOLD) -> np.ndarray:
    """[N-1, 4] float: 1 where the squared per-frame displacement of joints
    FOOT_CONTACT_JOINTS (l_ankle, l_toe, r_ankle, r_toe) is below ``threshold``."""
    p = np.asarray(positions, dtype=np.float64)[:, list(FOOT_CONTACT_JOINTS)]
    d2 = np.sum((p[1:] - p[:-1]) ** 2, axis=-1)
    return (d2 < threshold).astype(np.float64)


def joints_to_hml(joints: np.ndarray, *, feet_threshold: float = FOOT_CONTACT_THRESHOLD) -> np.ndarray:
    """HumanML3D features [N-1, 263] (float32) of a joint sequence [N, 22, 3] (N >= 2).

    The full HumanML3D process: retarget to the reference skeleton, floor at y = 0
    (min over the clip), frame-0 root XZ to the origin, rotate so frame 0 faces +Z,
    then root velocities, root height, ric, 6D rotations (IK with the facing smoothed
    over time), local velocities and foot contacts. Feature frame t describes joint
    frame t; the last joint frame only serves the velocities of frame N-2.
    """
    p = retarget(_check_joints(joints, min_frames=2))
    p[..., 1] -= p[..., 1].min()
    p = p - p[0, 0] * np.array([1.0, 0.0, 1.0])
    q0 = _qbetween(facing_direction(p[0]), np.array([0.0, 0.0, 1.0]))
    p = _qrot(q0, p)
    n = len(p)

    contacts = foot_contacts(p, feet_threshold)

    quats = _qfix(inverse_kinematics(p, smooth_facing=True))
    rot6d = _quat_to_cont6d(quats)  # [N, 22, 6]
    r_rot = quats[:, 0]  # [N, 4]
    root_vel = _qrot(r_rot[1:], p[1:, 0] - p[:-1, 0])  # in the next frame's facing
    r_vel = _qmul(r_rot[1:], _qinv(r_rot[:-1]))
    yaw_vel = np.arcsin(np.clip(r_vel[:, 2], -1.0, 1.0))  # half the yaw change

    local = p.copy()
    local[..., 0] -= p[:, :1, 0]
    local[..., 2] -= p[:, :1, 2]
    ric = _qrot(r_rot[:, None], local)[:, 1:]  # [N, 21, 3]

    gvel = _qrot(r_rot[:-1, None], p[1:] - p[:-1])  # [N-1, 22, 3]

    feats = np.concatenate(
        [
            yaw_vel[:, None],
            root_vel[:, [0, 2]],
            p[:-1, 0, 1:2],
            ric[:-1].reshape(n - 1, -1),
            rot6d[:-1, 1:].reshape(n - 1, -1),
            gvel.reshape(n - 1, -1),
            contacts,
        ],
        axis=-1,
    )
    if not np.all(np.isfinite(feats)):
        raise ValueError("degenerate poses: features are not finite (zero-length bone or no facing direction)")
    return feats.astype(np.float32)


def _check_feats(f: np.ndarray, dim: int) -> np.ndarray:
    f = np.asarray(f)
    if f.ndim != 2 or f.shape[1] != dim:
        raise ValueError(f"expected features [T, {dim}], got shape {f.shape}")
    return f.astype(np.float64)


def _root_from_hml(f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(phi [T], root xyz [T, 3]) integrated from 263 features (float64)."""
    theta = np.zeros(len(f))
    theta[1:] = np.cumsum(f[:-1, 0])
    phi = 2.0 * theta
    step = np.zeros((len(f), 3))
    step[1:, 0] = f[:-1, 1]
    step[1:, 2] = f[:-1, 2]
    step = np.einsum("ti,tij->tj", step, rot_y(phi))  # row vector @ R_y(phi)
    root = np.cumsum(step, axis=0)
    root[:, 1] = f[:, 3]
    return phi, root


def _joints_from_root_ric(phi: np.ndarray, root: np.ndarray, ric: np.ndarray) -> np.ndarray:
    ric = ric.reshape(len(ric), NUM_JOINTS - 1, 3)
    body = np.einsum("tji,tik->tjk", ric, rot_y(phi))
    body[..., 0] += root[:, None, 0]
    body[..., 2] += root[:, None, 2]
    return np.concatenate([root[:, None], body], axis=1)


def hml_to_joints(f263: np.ndarray) -> np.ndarray:
    """Joints [T, 22, 3] (float32) from HumanML3D features [T, 263]: yaw and root XZ
    integrated from the velocities (frame 0 at the origin, facing +Z), root Y from dim 3,
    joints from ric."""
    f = _check_feats(f263, HML_DIM)
    phi, root = _root_from_hml(f)
    return _joints_from_root_ric(phi, root, f[:, 4:67]).astype(np.float32)


def hml_to_pmg(f263: np.ndarray) -> np.ndarray:
    """PMG 267 features [T, 267] (float32): [yaw phi, root x, y, z] + the 263, where phi
    and the root are integrated from the 263 (relative to the first frame given)."""
    f = _check_feats(f263, HML_DIM)
    phi, root = _root_from_hml(f)
    return np.concatenate([phi[:, None], root, f], axis=-1).astype(np.float32)


def pmg_to_hml(f267: np.ndarray) -> np.ndarray:
    """The 263 HumanML3D dims [T, 263] of PMG features [T, 267]."""
    f = np.asarray(f267)
    if f.shape[-1] != PMG_DIM:
        raise ValueError(f"expected last dim {PMG_DIM}, got shape {f.shape}")
    return np.array(f[..., PMG_HML], dtype=np.float32)


def pmg_to_joints(raw267: np.ndarray) -> np.ndarray:
    """Joints [T, 22, 3] (float32) from raw (de-normalized) PMG features [T, 267], using
    the absolute yaw and root (no integration): ``ric @ R_y(phi) + root_xz``."""
    f = _check_feats(raw267, PMG_DIM)
    return _joints_from_root_ric(f[:, 0], f[:, 1:4], f[:, PMG_RIC]).astype(np.float32)


def fit_contact_height(heights: np.ndarray, contacts: np.ndarray) -> np.ndarray:
    """Height thresholds [ankle, toe, ankle, toe] (float64) that best predict the
    velocity-based contacts from joint heights alone.

    ``heights`` [N, 4]: y of FOOT_CONTACT_JOINTS per frame; ``contacts`` [N, 4]: the
    0/1 contact features of the same frames. Per joint, the threshold (on a 5 mm grid
    from 0 to 0.3 m) maximizing the agreement of ``height < threshold`` with the contact
    flag; left and right are then averaged so the result is symmetric.
    """
    h = np.asarray(heights, dtype=np.float64)
    c = np.asarray(contacts) > 0.5
    if h.ndim != 2 or h.shape[1] != 4 or c.shape != h.shape or len(h) == 0:
        raise ValueError(f"expected heights and contacts [N, 4], got {h.shape} and {c.shape}")
    grid = np.arange(0.0, 0.3001, 0.005)
    best = np.array([grid[np.argmax([np.mean((h[:, i] < g) == c[:, i]) for g in grid])] for i in range(4)])
    ankle, toe = 0.5 * (best[0] + best[2]), 0.5 * (best[1] + best[3])
    return np.array([ankle, toe, ankle, toe])


# ---------------------------------------------------------------------------
# Mirroring
# ---------------------------------------------------------------------------


def mirror_joints(joints: np.ndarray) -> np.ndarray:
    """Left/right mirror of poses [..., 22, 3]: swap the L/R joints and negate X."""
    j = np.asarray(joints)
    if j.shape[-2:] != (NUM_JOINTS, 3):
        raise ValueError(f"expected [..., 22, 3], got shape {j.shape}")
    out = np.array(j[..., list(MIRROR_PERMUTATION), :], copy=True)
    out[..., 0] *= -1
    return out


# ---------------------------------------------------------------------------
# Keyframes: canonical transform and encoding
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class CanonicalTransform:
    """Rigid map from the user's world to the model's canonical frame:
    ``canonical = (world - shift) @ R_y(yaw)^T`` with ``shift = (x0, 0, z0)``.
    Y is never shifted. The identity is ``CanonicalTransform()``."""

    yaw: float = 0.0
    shift_x: float = 0.0
    shift_z: float = 0.0

    @property
    def shift(self) -> np.ndarray:
        return np.array([self.shift_x, 0.0, self.shift_z])

    def apply(self, joints: np.ndarray) -> np.ndarray:
        """World -> canonical, for points [..., 3] (float32 out)."""
        p = np.asarray(joints, dtype=np.float64) - self.shift
        return (p @ rot_y(self.yaw).T).astype(np.float32)

    def invert(self, joints: np.ndarray) -> np.ndarray:
        """Canonical -> world, for points [..., 3] (float32 out)."""
        p = np.asarray(joints, dtype=np.float64) @ rot_y(self.yaw) + self.shift
        return p.astype(np.float32)

    def inverse(self) -> "CanonicalTransform":
        """The transform whose ``invert`` is this one's ``apply`` (and back)."""
        s = self.shift @ rot_y(self.yaw).T  # apply(p) = p @ R^T - shift @ R^T
        return CanonicalTransform(yaw=-self.yaw, shift_x=float(-s[0]), shift_z=float(-s[2]))


def output_placement(transform: CanonicalTransform, has_keyframes: bool,
                     first_frame: np.ndarray) -> CanonicalTransform:
    """Where a generated motion's canonical joints go (``placement.invert``). With keyframes,
    back to the user's world (``transform``). With none, the model's frame 0 ([22, 3],
    canonical) is moved to the XZ origin, facing +Z: DESIGN section 2 says a text-only motion
    starts there (as the training clips do), and the model's absolute root channels only
    approximate it. A rigid move: the motion's shape, path length and heights do not change.
    The service does the same (server/src/motion.rs, Canonical::placement)."""
    if has_keyframes:
        return transform
    return canonical_transform([first_frame]).inverse()


def canonical_transform(keyframe_joints: Sequence[np.ndarray]) -> CanonicalTransform:
    """Transform from the first entry (the earliest keyframe; pass them in frame order):
    its root X, Z to the origin, then the Y rotation taking its forward to +Z.
    Identity when the sequence is empty."""
    if len(keyframe_joints) == 0:
        return CanonicalTransform()
    j = np.asarray(keyframe_joints[0], dtype=np.float64)
    if j.shape != (NUM_JOINTS, 3):
        raise ValueError(f"expected keyframe joints [22, 3], got shape {j.shape}")
    return CanonicalTransform(yaw=float(facing_yaw(j)), shift_x=float(j[0, 0]), shift_z=float(j[0, 2]))


def keyframe_raw267(joints: np.ndarray, contact_height: Sequence[float] = DEFAULT_CONTACT_HEIGHT) -> np.ndarray:
    """Raw PMG vector [..., 267] (float32) of poses [..., 22, 3] (already canonical): yaw
    phi of each pose's own forward, root = joint 0, ric = joints 1..21 minus root XZ
    rotated by R_y(phi)^-1, foot contacts from heights. Only GIVEN_DIMS are meaningful;
    others 0. Training encodes its given frames with this too, so that the model sees
    given frames exactly as the service builds them from a user's keyframes."""
    return _keyframe_raw64(joints, contact_height).astype(np.float32)


def _keyframe_raw64(joints: np.ndarray, contact_height: Sequence[float]) -> np.ndarray:
    j = np.asarray(joints, dtype=np.float64)
    if j.shape[-2:] != (NUM_JOINTS, 3):
        raise ValueError(f"expected keyframe joints [..., 22, 3], got shape {j.shape}")
    if not np.all(np.isfinite(j)):
        raise ValueError("keyframe joints contain NaN or inf")
    h = np.asarray(contact_height, dtype=np.float64)
    if h.shape != (4,):
        raise ValueError(f"contact_height must have 4 values [ankle, toe, ankle, toe], got shape {h.shape}")
    phi = facing_yaw(j)
    root = j[..., 0, :]
    local = j[..., 1:, :] - root[..., None, :] * np.array([1.0, 0.0, 1.0])
    ric = local @ np.swapaxes(rot_y(phi), -1, -2)  # p @ R_y(phi)^-1 (R orthogonal)
    out = np.zeros(j.shape[:-2] + (PMG_DIM,))
    out[..., PMG_YAW] = phi
    out[..., PMG_ROOT] = root
    out[..., PMG_RIC] = ric.reshape(j.shape[:-2] + (63,))
    out[..., PMG_CONTACT] = (j[..., list(FOOT_CONTACT_JOINTS), 1] < h).astype(np.float64)
    return out


def encode_keyframes(
    keyframes: Sequence[tuple[int, np.ndarray]],
    mean: np.ndarray,
    std: np.ndarray,
    contact_height: Sequence[float] = DEFAULT_CONTACT_HEIGHT,
) -> tuple[CanonicalTransform, list[int], np.ndarray]:
    """(transform, sorted frames, normalized masked features [n, 267] float32) of user
    keyframes ``[(frame, joints [22, 3]), ...]`` in world space (docs/contract.md 1)."""
    mean = np.asarray(mean, dtype=np.float64).reshape(-1)
    std = np.asarray(std, dtype=np.float64).reshape(-1)
    if mean.shape != (PMG_DIM,) or std.shape != (PMG_DIM,):
        raise ValueError("mean and std must have 267 values each")
    items = sorted(((int(f), np.asarray(j, dtype=np.float64)) for f, j in keyframes), key=lambda t: t[0])
    frames = [f for f, _ in items]
    if len(set(frames)) != len(frames):
        raise ValueError(f"duplicate keyframe frames: {frames}")
    if any(f < 0 for f in frames):
        raise ValueError(f"keyframe frames must be >= 0: {frames}")
    transform = canonical_transform([j for _, j in items])
    if not items:
        return transform, [], np.zeros((0, PMG_DIM), dtype=np.float32)
    raw = np.stack([_keyframe_raw64(_apply64(transform, j), contact_height) for _, j in items])
    norm = (raw - mean) / std
    return transform, frames, mask_given(norm).astype(np.float32)


def _apply64(t: CanonicalTransform, joints: np.ndarray) -> np.ndarray:
    return (np.asarray(joints, dtype=np.float64) - t.shift) @ rot_y(t.yaw).T
