"""A rigid skeleton: joint rotations from positions (IK), positions from rotations (FK),
and the bone lengths a motion is rebuilt with.

The model outputs joint positions whose bones stretch from frame to frame. The service
returns joints from one skeleton instead: IK turns the decoded positions into local joint
rotations (bone directions only), FK rebuilds the positions on fixed bone lengths. The
lengths are the keyframes' own (the user's character): per frame, linear between two
consecutive keyframes' lengths and held beyond the first and last, so every keyframe is
met exactly and a single character (equal lengths in every keyframe) stays rigid. With
no keyframe the HumanML3D reference skeleton is used (the one the training data is
retargeted to).

Rotations (``rotations`` output; docs/motion.md "Rotations"): unit quaternions
``(w, x, y, z)``, column-vector convention. Joint 0 holds the root's global rotation, a
yaw about +Y that takes +Z to the body's forward (from hips and shoulders). Every other
joint j holds the local rotation ``q_j`` of the bone parent(j) -> j:
``G_j = G_parent(j) q_j`` (``G_0`` the root rotation) and
``p_j = p_parent(j) + G_j (REST_DIRECTIONS[j] * length_j)``. ``REST_DIRECTIONS`` are
HumanML3D's unit rest directions (legs and arms straight down, spine up, feet forward).
Each ``q_j`` is the shortest arc from the rest direction to the bone's direction seen
from the parent's frame (no twist is invented).

The Rust service does the same (server/src/skeleton.rs).
"""

from __future__ import annotations

import numpy as np

from .motion import NUM_JOINTS, PARENTS, RAW_OFFSETS, REFERENCE_BONE_LENGTHS, _across, _qinv, _qmul, _qrot, bone_lengths

REST_DIRECTIONS = RAW_OFFSETS  # [22, 3], unit (row 0 unused)
# Topological order: every parent before its children (PARENTS[j] < j holds for SMPL-22).
ORDER = tuple(range(1, NUM_JOINTS))
assert all(PARENTS[j] < j for j in ORDER)


# -- quaternions (w, x, y, z), float64 -------------------------------------------------------


# (w, x, y, z) products, conjugates and rotations are pmg.motion's (HumanML3D's own code)
qmul, qconj, qrot = _qmul, _qinv, _qrot


def qbetween(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Shortest-arc unit quaternion taking unit u to unit v ([..., 3]); for opposite
    directions, a half turn about an axis perpendicular to u (X unless u is along X, then Y)."""
    u, v = np.broadcast_arrays(np.asarray(u, np.float64), np.asarray(v, np.float64))
    w = 1.0 + np.sum(u * v, axis=-1, keepdims=True)
    q = np.concatenate([w, np.cross(u, v)], axis=-1)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    bad = n[..., 0] < 1e-9
    if np.any(bad):
        ub = u[bad]
        ref = np.where(np.abs(ub[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
        axis = np.cross(ub, ref)
        axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
        q = q.copy()
        n = n.copy()
        q[bad] = np.concatenate([np.zeros((len(axis), 1)), axis], axis=-1)
        n[bad] = 1.0
    return q / n


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, 1e-12)


# -- IK / FK ----------------------------------------------------------------------------------


def root_rotation(joints: np.ndarray) -> np.ndarray:
    """[N, 4]: the yaw about +Y taking +Z to each pose's forward (hips and shoulders)."""
    a = _across(np.asarray(joints, np.float64))
    fwd_x, fwd_z = a[..., 2], -a[..., 0]  # cross(up, across)
    flat = np.hypot(fwd_x, fwd_z) <= 1e-9  # no horizontal facing: keep +Z
    psi = np.where(flat, 0.0, np.arctan2(fwd_x, fwd_z))
    h = 0.5 * psi
    z = np.zeros_like(h)
    return np.stack([np.cos(h), z, np.sin(h), z], axis=-1)


def inverse_kinematics(joints: np.ndarray) -> np.ndarray:
    """Local rotations [N, 22, 4] of positions [N, 22, 3] (the layout of the module doc)."""
    p = np.asarray(joints, dtype=np.float64)
    n = p.shape[0]
    q = np.zeros((n, NUM_JOINTS, 4))
    g = np.zeros((n, NUM_JOINTS, 4))
    q[:, 0] = g[:, 0] = root_rotation(p)
    for j in ORDER:
        par = PARENTS[j]
        d = _unit(p[:, j] - p[:, par])
        local_d = qrot(qconj(g[:, par]), d)
        q[:, j] = qbetween(np.broadcast_to(REST_DIRECTIONS[j], local_d.shape), local_d)
        g[:, j] = qmul(g[:, par], q[:, j])
    return q


def forward_kinematics(quats: np.ndarray, root: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Positions [N, 22, 3] of local rotations [N, 22, 4], root positions [N, 3] and bone
    lengths [N, 22] or [22]."""
    quats = np.asarray(quats, dtype=np.float64)
    n = quats.shape[0]
    lengths = np.broadcast_to(np.asarray(lengths, dtype=np.float64), (n, NUM_JOINTS))
    p = np.zeros((n, NUM_JOINTS, 3))
    g = np.zeros((n, NUM_JOINTS, 4))
    p[:, 0], g[:, 0] = root, quats[:, 0]
    for j in ORDER:
        par = PARENTS[j]
        g[:, j] = qmul(g[:, par], quats[:, j])
        off = REST_DIRECTIONS[j][None, :] * lengths[:, j : j + 1]
        p[:, j] = p[:, par] + qrot(g[:, j], off)
    return p


# -- bone lengths -----------------------------------------------------------------------------


def frame_bone_lengths(n_frames: int, keyframes: list[tuple[int, np.ndarray]]) -> np.ndarray:
    """[N, 22]: the keyframes' own bone lengths, linear between consecutive keyframes and
    held beyond the first and last; the reference skeleton's when there is none.
    ``keyframes``: (frame, joints [22, 3]) in frame order."""
    if not keyframes:
        return np.broadcast_to(REFERENCE_BONE_LENGTHS, (n_frames, NUM_JOINTS)).copy()
    frames = np.array([f for f, _ in keyframes], dtype=np.float64)
    lens = np.stack([bone_lengths(np.asarray(j, np.float64)) for _, j in keyframes])  # [K, 22]
    t = np.arange(n_frames, dtype=np.float64)
    return np.stack([np.interp(t, frames, lens[:, b]) for b in range(NUM_JOINTS)], axis=-1)


def rebuild(joints: np.ndarray, lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(positions [N, 22, 3], local rotations [N, 22, 4]): the bone directions of
    ``joints`` on bones of ``lengths`` [N, 22], from the same root."""
    q = inverse_kinematics(joints)
    return forward_kinematics(q, np.asarray(joints, np.float64)[:, 0], lengths), q
