"""A rigid skeleton: joint rotations from positions (IK), positions from rotations (FK),
and the offsets (the character) a motion is rebuilt with.

The model outputs joint positions whose bones stretch and whose pelvis and chest deform
from frame to frame. The service returns joints of one skeleton instead, in the layout
BVH and glTF use: every joint J has one rotation, and it moves all of J's children by
their fixed offsets. IK turns the decoded positions into those rotations, FK rebuilds the
positions from them.

Layout (docs/motion.md "Rotations", docs/contract.md section 7):

- ``p_c = p_J + G_J @ offset_c`` for every child c of J; ``G_J = G_parent(J) q_J`` with
  ``q_J`` the local rotation (``G_0 = q_0``, the pelvis's global rotation). Quaternions
  are unit ``(w, x, y, z)``, column-vector convention.
- Two joints are rigid bodies with three children: the pelvis (0; hips 1, 2 and spine 3)
  and the upper chest (9; collars 13, 14 and neck 12). Their rotation is the body frame
  ``[x y z]`` with ``x`` = unit(left child - right child), ``y`` = the up child's
  direction made orthogonal to x, ``z = x cross y`` (forward). Their children's offsets are
  full 3D vectors in that frame.
- Every other joint with a child has one child c; its rotation is the shortest arc from
  the parent's frame that takes the rest direction ``REST_DIRECTIONS[c]`` to the bone's
  direction (no twist is invented), and ``offset_c = REST_DIRECTIONS[c] * length_c``.
- Joints with no child (feet 10/11, head 15, wrists 20/21) keep their parent's rotation
  (``q = identity``).
- The rest pose (all ``q`` identity) is a T-pose facing +Z, +Y up: legs straight down,
  feet forward, spine, neck and head up, arms along +-X.

The offsets are the keyframes' own (the user's character): per frame, linear between two
consecutive keyframes' offsets and held beyond the first and last, so every keyframe is
met exactly and a single character stays rigid. With no keyframe the HumanML3D reference
skeleton (``REFERENCE_SKELETON``) is used, the one the training data is retargeted to.

The Rust service does the same (server/src/skeleton.rs).
"""

from __future__ import annotations

import numpy as np

from .motion import NUM_JOINTS, PARENTS, REFERENCE_BONE_LENGTHS, _across, _qinv, _qmul, _qrot, interpolate_held

# (w, x, y, z) products, conjugates and rotations are pmg.motion's (HumanML3D's own code)
qmul, qconj, qrot = _qmul, _qinv, _qrot

# Topological order: every parent before its children (PARENTS[j] < j holds for SMPL-22).
ORDER = tuple(range(1, NUM_JOINTS))
assert all(PARENTS[j] < j for j in ORDER)

#: The rigid bodies: joint -> (left child, right child, up child).
BODIES: dict[int, tuple[int, int, int]] = {0: (1, 2, 3), 9: (13, 14, 12)}
#: The one child of every other joint that has one (it fixes the joint's rotation).
CHILD: dict[int, int] = {
    j: next(c for c in range(NUM_JOINTS) if PARENTS[c] == j)
    for j in range(NUM_JOINTS)
    if j not in BODIES and any(PARENTS[c] == j for c in range(NUM_JOINTS))
}
#: Children of a body: their offsets are 3D vectors in the body's frame.
BODY_CHILDREN = tuple(sorted(c for cs in BODIES.values() for c in cs))

#: Unit rest direction of the bone parent(j) -> j for the other joints (T-pose, +Z forward);
#: rows of body children and of joint 0 are unused (0).
REST_DIRECTIONS = np.array(
    [
        [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, -1, 0], [0, -1, 0],
        [0, 1, 0], [0, -1, 0], [0, -1, 0], [0, 1, 0], [0, 0, 1], [0, 0, 1],
        [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 1, 0], [1, 0, 0], [-1, 0, 0],
        [1, 0, 0], [-1, 0, 0], [1, 0, 0], [-1, 0, 0],
    ],
    dtype=np.float64,
)

#: Offsets [22, 3] (metres) of the HumanML3D reference skeleton in this layout. The body
#: children's are the mean over clip 012314's 170 frames (in its body frames, where they
#: are constant to 1e-5 m; tests/test_output.py checks them), the others REST_DIRECTIONS
#: * the reference bone lengths.
REFERENCE_SKELETON = REST_DIRECTIONS * REFERENCE_BONE_LENGTHS[:, None]
REFERENCE_SKELETON[[1, 2, 3, 12, 13, 14]] = [
    [0.0542673, -0.0839886, -0.0250045],
    [-0.0662952, -0.0839886, -0.0250045],
    [0.0032805, 0.1315273, 0.0],
    [-0.0066639, 0.2192588, 0.0],
    [0.0661384, 0.1195796, -0.0151340],
    [-0.0776550, 0.1195796, -0.0151340],
]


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


def matrix_to_quat(m: np.ndarray) -> np.ndarray:
    """Unit quaternions [..., 4] (w >= 0 where it can be) of rotation matrices [..., 3, 3],
    by the largest of w, x, y, z (Shepperd's method, stable for every rotation)."""
    m = np.asarray(m, np.float64)
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    cand = np.stack([tr, m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]], axis=-1)
    k = np.argmax(cand, axis=-1)
    q = np.zeros(m.shape[:-2] + (4,))
    r = lambda i, j: m[..., i, j]  # noqa: E731
    for case in range(4):
        sel = k == case
        if not np.any(sel):
            continue
        if case == 0:
            s = np.sqrt(1.0 + tr) * 2
            v = [0.25 * s, (r(2, 1) - r(1, 2)) / s, (r(0, 2) - r(2, 0)) / s, (r(1, 0) - r(0, 1)) / s]
        elif case == 1:
            s = np.sqrt(1.0 + r(0, 0) - r(1, 1) - r(2, 2)) * 2
            v = [(r(2, 1) - r(1, 2)) / s, 0.25 * s, (r(0, 1) + r(1, 0)) / s, (r(0, 2) + r(2, 0)) / s]
        elif case == 2:
            s = np.sqrt(1.0 + r(1, 1) - r(0, 0) - r(2, 2)) * 2
            v = [(r(0, 2) - r(2, 0)) / s, (r(0, 1) + r(1, 0)) / s, 0.25 * s, (r(1, 2) + r(2, 1)) / s]
        else:
            s = np.sqrt(1.0 + r(2, 2) - r(0, 0) - r(1, 1)) * 2
            v = [(r(1, 0) - r(0, 1)) / s, (r(0, 2) + r(2, 0)) / s, (r(1, 2) + r(2, 1)) / s, 0.25 * s]
        q[sel] = np.stack(v, axis=-1)[sel]
    q *= np.where(q[..., :1] < 0, -1.0, 1.0)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, 1e-12)


# -- IK / FK ----------------------------------------------------------------------------------


def root_yaw(joints: np.ndarray) -> np.ndarray:
    """[N, 4]: the yaw about +Y taking +Z to each pose's forward (hips and shoulders); the
    pelvis frame when its own is degenerate."""
    a = _across(np.asarray(joints, np.float64))
    fwd_x, fwd_z = a[..., 2], -a[..., 0]  # cross(up, across)
    flat = np.hypot(fwd_x, fwd_z) <= 1e-9  # no horizontal facing: keep +Z
    psi = np.where(flat, 0.0, np.arctan2(fwd_x, fwd_z))
    h = 0.5 * psi
    z = np.zeros_like(h)
    return np.stack([np.cos(h), z, np.sin(h), z], axis=-1)


def body_frame(p: np.ndarray, body: int, fallback: np.ndarray) -> np.ndarray:
    """Global rotation [N, 4] of rigid body ``body`` in poses [N, 22, 3] (the module doc's
    frame); ``fallback`` [N, 4] where the frame is degenerate (coincident or collinear
    children, to 1e-9 m)."""
    left, right, up = BODIES[body]
    x = p[:, left] - p[:, right]
    nx = np.linalg.norm(x, axis=-1, keepdims=True)
    x = x / np.maximum(nx, 1e-12)
    u = p[:, up] - p[:, body]
    y = u - np.sum(u * x, axis=-1, keepdims=True) * x
    ny = np.linalg.norm(y, axis=-1, keepdims=True)
    y = y / np.maximum(ny, 1e-12)
    q = matrix_to_quat(np.stack([x, y, np.cross(x, y)], axis=-1))
    bad = (nx[:, 0] <= 1e-9) | (ny[:, 0] <= 1e-9)
    return np.where(bad[:, None], fallback, q)


def global_rotations(joints: np.ndarray) -> np.ndarray:
    """Global rotations G [N, 22, 4] of positions [N, 22, 3] (the module doc's layout)."""
    p = np.asarray(joints, dtype=np.float64)
    g = np.zeros(p.shape[:2] + (4,))
    g[:, 0] = body_frame(p, 0, root_yaw(p))
    for j in ORDER:
        par = g[:, PARENTS[j]]
        if j in BODIES:
            g[:, j] = body_frame(p, j, par)
        elif j in CHILD:
            c = CHILD[j]
            local_d = qrot(qconj(par), _unit(p[:, c] - p[:, j]))
            g[:, j] = qmul(par, qbetween(np.broadcast_to(REST_DIRECTIONS[c], local_d.shape), local_d))
        else:
            g[:, j] = par
    return g


def inverse_kinematics(joints: np.ndarray) -> np.ndarray:
    """Local rotations q [N, 22, 4] of positions [N, 22, 3]: ``q_0 = G_0``,
    ``q_j = conj(G_parent(j)) G_j``."""
    g = global_rotations(joints)
    q = g.copy()
    for j in ORDER:
        q[:, j] = qmul(qconj(g[:, PARENTS[j]]), g[:, j])
    return q


def forward_kinematics(quats: np.ndarray, root: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Positions [N, 22, 3] of local rotations [N, 22, 4], root positions [N, 3] and
    offsets [N, 22, 3] or [22, 3]."""
    quats = np.asarray(quats, dtype=np.float64)
    n = quats.shape[0]
    offsets = np.broadcast_to(np.asarray(offsets, dtype=np.float64), (n, NUM_JOINTS, 3))
    p = np.zeros((n, NUM_JOINTS, 3))
    g = np.zeros((n, NUM_JOINTS, 4))
    p[:, 0], g[:, 0] = root, quats[:, 0]
    for j in ORDER:
        par = PARENTS[j]
        g[:, j] = qmul(g[:, par], quats[:, j])
        p[:, j] = p[:, par] + qrot(g[:, par], offsets[:, j])
    return p


# -- offsets ----------------------------------------------------------------------------------


def skeleton_offsets(joints: np.ndarray) -> np.ndarray:
    """Offsets [22, 3] of one pose [22, 3] in the module doc's layout: FK of its IK with
    them gives the pose back."""
    p = np.asarray(joints, dtype=np.float64)[None]
    g = global_rotations(p)
    off = np.zeros((NUM_JOINTS, 3))
    for j in ORDER:
        par = PARENTS[j]
        if j in BODY_CHILDREN:
            off[j] = qrot(qconj(g[:, par]), p[:, j] - p[:, par])[0]
        else:
            off[j] = REST_DIRECTIONS[j] * np.linalg.norm(p[0, j] - p[0, par], axis=-1)
    return off


def frame_offsets(n_frames: int, keyframes: list[tuple[int, np.ndarray]]) -> np.ndarray:
    """[N, 22, 3]: the keyframes' own offsets, linear (per component) between consecutive
    keyframes and held beyond the first and last; the reference skeleton's when there is
    none. ``keyframes``: (frame, joints [22, 3]) in frame order."""
    if not keyframes:
        return np.broadcast_to(REFERENCE_SKELETON, (n_frames, NUM_JOINTS, 3)).copy()
    offsets = np.stack([skeleton_offsets(j) for _, j in keyframes])
    return interpolate_held(n_frames, [f for f, _ in keyframes], offsets)


def bone_lengths(offsets: np.ndarray) -> np.ndarray:
    """[..., 22]: the bone lengths of offsets [..., 22, 3]."""
    return np.linalg.norm(np.asarray(offsets, np.float64), axis=-1)


def rebuild(joints: np.ndarray, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(positions [N, 22, 3], local rotations [N, 22, 4]): the rotations of ``joints`` on
    the skeleton of ``offsets`` [N, 22, 3], from the same root."""
    q = inverse_kinematics(joints)
    return forward_kinematics(q, np.asarray(joints, np.float64)[:, 0], offsets), q


def rebuild_on_first_frame(joints: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(positions, local rotations, offsets [N, 22, 3]) of ``joints`` [N, 22, 3] rebuilt on
    frame 0's skeleton: one rigid character, as the service returns without keyframes of
    differing sizes."""
    p = np.asarray(joints, np.float64)
    off = np.broadcast_to(skeleton_offsets(p[0]), p.shape)
    pos, q = rebuild(p, off)
    return pos, q, off
