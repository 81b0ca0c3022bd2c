//! A rigid skeleton (docs/contract.md section 7, step 2; the Python reference is
//! `models/pmg/skeleton.py`): joint rotations from positions (IK), positions from
//! rotations (FK), and the offsets (the character) a motion is rebuilt with.
//!
//! The model outputs joint positions whose bones stretch and whose pelvis and chest
//! deform from frame to frame. The service returns joints of one skeleton instead, in
//! the layout BVH and glTF use, so an exporter writes the rotations and offsets as they
//! are: every joint J has one rotation, and it moves all of J's children by their fixed
//! offsets. IK turns the decoded positions into those rotations, FK rebuilds the
//! positions from them.
//!
//! Layout (the `rotations` output format; docs/motion.md, "Rotations"):
//!
//! - `p_c = p_J + G_J offset_c` for every child c of J; `G_J = G_parent(J) q_J` with
//!   `q_J` the local rotation (`G_0 = q_0`, the pelvis's global rotation). Quaternions
//!   are unit `(w, x, y, z)` rotating column vectors.
//! - Two joints are rigid bodies with three children ([`BODIES`]): the pelvis (0; hips
//!   1, 2 and spine 3) and the upper chest (9; collars 13, 14 and neck 12). Their
//!   rotation is the body frame `[x y z]`: `x` = unit(left child - right child), `y` =
//!   the up child's direction made orthogonal to x, `z = x cross y` (forward). Their
//!   children's offsets are full 3D vectors in that frame, so the three children keep
//!   their places relative to each other.
//! - Every other joint with a child has one child c ([`CHILD`]); its rotation is the
//!   shortest arc from the parent's frame that takes the rest direction
//!   `REST_DIRECTIONS[c]` to the bone's direction (no twist is invented: positions
//!   carry none), and `offset_c = REST_DIRECTIONS[c] * length_c`.
//! - Joints with no child (feet 10/11, head 15, wrists 20/21) keep their parent's
//!   rotation (`q` = identity).
//! - The rest pose (all `q` identity) is a T-pose facing +Z, +Y up: legs straight down,
//!   feet forward, spine, neck and head up, arms along +-X.
//!
//! The offsets are the keyframes' own (the user's character): per frame, linear (per
//! component) between two consecutive keyframes' offsets and held beyond the first and
//! last, so every keyframe is met exactly and a single character stays rigid. With no
//! keyframe the HumanML3D reference skeleton ([`REFERENCE_SKELETON`]) is used, the one
//! the training data is retargeted to.
//!
//! Every function does the Python reference's float64 operations in its order, so the
//! two agree to round-off (~1e-12), well inside the f32 the service returns.

use crate::decode::Joints;
use crate::motion::{self, JOINTS};

/// A unit quaternion `(w, x, y, z)`.
pub type Quat = [f64; 4];
/// One rotation per joint (local or global, the layout of the module doc).
pub type Quats = [Quat; JOINTS];
/// Offsets of one frame: per joint j, the vector from its parent to j in the parent's
/// frame (metres; 0 for the root).
pub type Offsets = [[f64; 3]; JOINTS];
/// Bone lengths of one frame, per joint (the bone parent(j) -> j; 0 for the root).
pub type Lengths = [f64; JOINTS];

/// Parent of each joint (HumanML3D's kinematic chains); the root has none. Every
/// parent comes before its children, so index order is a topological order.
pub const PARENTS: [usize; JOINTS] = [
    0, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19,
];

/// The rigid bodies: `(joint, [left child, right child, up child])`.
pub const BODIES: [(usize, [usize; 3]); 2] = [(0, [1, 2, 3]), (9, [13, 14, 12])];

/// The one child of every other joint that has one (it fixes the joint's rotation);
/// `None` for the bodies and the leaves.
pub const CHILD: [Option<usize>; JOINTS] = [
    None,
    Some(4),
    Some(5),
    Some(6),
    Some(7),
    Some(8),
    Some(9),
    Some(10),
    Some(11),
    None,
    None,
    None,
    Some(15),
    Some(16),
    Some(17),
    None,
    Some(18),
    Some(19),
    Some(20),
    Some(21),
    None,
    None,
];

/// Children of a body: their offsets are 3D vectors in the body's frame.
pub const BODY_CHILDREN: [usize; 6] = [1, 2, 3, 12, 13, 14];

/// Unit rest direction of the bone parent(j) -> j for the other joints (T-pose, +Z
/// forward); rows of body children and of joint 0 are unused (0).
pub const REST_DIRECTIONS: [[f64; 3]; JOINTS] = [
    [0.0, 0.0, 0.0],
    [0.0, 0.0, 0.0],
    [0.0, 0.0, 0.0],
    [0.0, 0.0, 0.0],
    [0.0, -1.0, 0.0],
    [0.0, -1.0, 0.0],
    [0.0, 1.0, 0.0],
    [0.0, -1.0, 0.0],
    [0.0, -1.0, 0.0],
    [0.0, 1.0, 0.0],
    [0.0, 0.0, 1.0],
    [0.0, 0.0, 1.0],
    [0.0, 0.0, 0.0],
    [0.0, 0.0, 0.0],
    [0.0, 0.0, 0.0],
    [0.0, 1.0, 0.0],
    [1.0, 0.0, 0.0],
    [-1.0, 0.0, 0.0],
    [1.0, 0.0, 0.0],
    [-1.0, 0.0, 0.0],
    [1.0, 0.0, 0.0],
    [-1.0, 0.0, 0.0],
];

/// Bone lengths (metres) of the HumanML3D reference skeleton (`pmg.motion`'s
/// `REFERENCE_BONE_LENGTHS`).
pub const REFERENCE_BONE_LENGTHS: Lengths = [
    0.0, 0.1030740, 0.1098835, 0.1315683, 0.3936233, 0.3901882, 0.1431903, 0.4324335, 0.4256438,
    0.0573647, 0.1433816, 0.1494191, 0.2193602, 0.1374869, 0.1433830, 0.1030391, 0.1316141,
    0.1229842, 0.2568398, 0.2630920, 0.2660116, 0.2698759,
];

/// Offsets (metres) of the HumanML3D reference skeleton in this layout (`pmg.skeleton`'s
/// `REFERENCE_SKELETON`): the body children's are the mean over clip 012314's frames in
/// its body frames (where they are constant to 1e-5 m), the others `REST_DIRECTIONS`
/// times [`REFERENCE_BONE_LENGTHS`].
pub const REFERENCE_SKELETON: Offsets = [
    [0.0, 0.0, 0.0],
    [0.0542673, -0.0839886, -0.0250045],
    [-0.0662952, -0.0839886, -0.0250045],
    [0.0032805, 0.1315273, 0.0],
    [0.0, -0.3936233, 0.0],
    [0.0, -0.3901882, 0.0],
    [0.0, 0.1431903, 0.0],
    [0.0, -0.4324335, 0.0],
    [0.0, -0.4256438, 0.0],
    [0.0, 0.0573647, 0.0],
    [0.0, 0.0, 0.1433816],
    [0.0, 0.0, 0.1494191],
    [-0.0066639, 0.2192588, 0.0],
    [0.0661384, 0.1195796, -0.0151340],
    [-0.0776550, 0.1195796, -0.0151340],
    [0.0, 0.1030391, 0.0],
    [0.1316141, 0.0, 0.0],
    [-0.1229842, 0.0, 0.0],
    [0.2568398, 0.0, 0.0],
    [-0.2630920, 0.0, 0.0],
    [0.2660116, 0.0, 0.0],
    [-0.2698759, 0.0, 0.0],
];

/// The identity rotation.
pub const IDENTITY: Quat = [1.0, 0.0, 0.0, 0.0];

// -- vectors and quaternions, f64 --------------------------------------------------------

#[inline]
pub fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

#[inline]
pub fn add(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

#[inline]
pub fn scale(a: [f64; 3], s: f64) -> [f64; 3] {
    [a[0] * s, a[1] * s, a[2] * s]
}

/// `a / d` per component (a division, as numpy's, not a product by `1 / d`).
#[inline]
fn div(a: [f64; 3], d: f64) -> [f64; 3] {
    [a[0] / d, a[1] / d, a[2] / d]
}

#[inline]
pub fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

#[inline]
pub fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

#[inline]
pub fn norm(a: [f64; 3]) -> f64 {
    dot(a, a).sqrt()
}

/// `v / max(|v|, 1e-12)`.
#[inline]
fn unit(v: [f64; 3]) -> [f64; 3] {
    div(v, norm(v).max(1e-12))
}

/// `q / |q|`.
#[inline]
fn qnormalize(q: Quat) -> Quat {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    [q[0] / n, q[1] / n, q[2] / n, q[3] / n]
}

/// Hamilton product `a b`.
pub fn qmul(a: Quat, b: Quat) -> Quat {
    let [aw, ax, ay, az] = a;
    let [bw, bx, by, bz] = b;
    [
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ]
}

pub fn qconj(q: Quat) -> Quat {
    [q[0], -q[1], -q[2], -q[3]]
}

/// `v` rotated by the unit quaternion `q`.
pub fn qrot(q: Quat, v: [f64; 3]) -> [f64; 3] {
    let u = [q[1], q[2], q[3]];
    let uv = cross(u, v);
    let uuv = cross(u, uv);
    add(v, scale(add(scale(uv, q[0]), uuv), 2.0))
}

/// The shortest-arc unit quaternion taking unit `u` to unit `v`; for opposite
/// directions a half turn about an axis perpendicular to `u` (`u x X`, or `u x Y`
/// when `u` is near X).
pub fn qbetween(u: [f64; 3], v: [f64; 3]) -> Quat {
    let c = cross(u, v);
    let q = [1.0 + dot(u, v), c[0], c[1], c[2]];
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    if n < 1e-9 {
        let r = if u[0].abs() < 0.9 {
            [1.0, 0.0, 0.0]
        } else {
            [0.0, 1.0, 0.0]
        };
        let a = cross(u, r);
        let a = div(a, norm(a));
        return [0.0, a[0], a[1], a[2]];
    }
    [q[0] / n, q[1] / n, q[2] / n, q[3] / n]
}

/// The unit quaternion (`w >= 0`) of a rotation matrix `m[row][column]`, by the largest
/// of `w, x, y, z` (Shepperd's method: the square root is taken of the largest, so it
/// is stable for every rotation, half turns included). On a tie the earlier candidate
/// of `trace, m00, m11, m22` wins, as numpy's `argmax`.
pub fn matrix_to_quat(m: [[f64; 3]; 3]) -> Quat {
    let r = |i: usize, j: usize| m[i][j];
    let tr = r(0, 0) + r(1, 1) + r(2, 2);
    let cand = [tr, r(0, 0), r(1, 1), r(2, 2)];
    let mut k = 0;
    for (i, &c) in cand.iter().enumerate().skip(1) {
        if c > cand[k] {
            k = i;
        }
    }
    let q = match k {
        0 => {
            let s = (1.0 + tr).sqrt() * 2.0;
            [
                0.25 * s,
                (r(2, 1) - r(1, 2)) / s,
                (r(0, 2) - r(2, 0)) / s,
                (r(1, 0) - r(0, 1)) / s,
            ]
        }
        1 => {
            let s = (1.0 + r(0, 0) - r(1, 1) - r(2, 2)).sqrt() * 2.0;
            [
                (r(2, 1) - r(1, 2)) / s,
                0.25 * s,
                (r(0, 1) + r(1, 0)) / s,
                (r(0, 2) + r(2, 0)) / s,
            ]
        }
        2 => {
            let s = (1.0 + r(1, 1) - r(0, 0) - r(2, 2)).sqrt() * 2.0;
            [
                (r(0, 2) - r(2, 0)) / s,
                (r(0, 1) + r(1, 0)) / s,
                0.25 * s,
                (r(1, 2) + r(2, 1)) / s,
            ]
        }
        _ => {
            let s = (1.0 + r(2, 2) - r(0, 0) - r(1, 1)).sqrt() * 2.0;
            [
                (r(1, 0) - r(0, 1)) / s,
                (r(0, 2) + r(2, 0)) / s,
                (r(1, 2) + r(2, 1)) / s,
                0.25 * s,
            ]
        }
    };
    let sign = if q[0] < 0.0 { -1.0 } else { 1.0 };
    qnormalize([q[0] * sign, q[1] * sign, q[2] * sign, q[3] * sign])
}

// -- IK / FK ------------------------------------------------------------------------------

/// The yaw about +Y taking +Z to a pose's forward (`forward = up x across` from hips
/// and shoulders); the identity when the pose has no horizontal facing. The pelvis's
/// rotation when its own frame is degenerate.
pub fn root_yaw(p: &Joints) -> Quat {
    let (ax, az) = motion::across_xz(p);
    let (fx, fz) = (az, -ax);
    let psi = if fx.hypot(fz) <= 1e-9 {
        0.0
    } else {
        fx.atan2(fz)
    };
    let h = 0.5 * psi;
    [h.cos(), 0.0, h.sin(), 0.0]
}

/// The left, right and up children of `j` when it is a rigid body.
fn body_of(j: usize) -> Option<[usize; 3]> {
    BODIES.iter().find(|(b, _)| *b == j).map(|(_, c)| *c)
}

/// Global rotation of the rigid body `body` (a joint of [`BODIES`]) in pose `p`: the
/// frame of the module doc; `fallback` where the frame is degenerate (coincident or
/// collinear children, to 1e-9 m), so a broken pose still gets a rotation.
pub fn body_frame(p: &Joints, body: usize, fallback: Quat) -> Quat {
    let [left, right, up] = body_of(body).expect("a rigid body");
    let x = sub(p[left], p[right]);
    let nx = norm(x);
    let x = div(x, nx.max(1e-12));
    let u = sub(p[up], p[body]);
    let y = sub(u, scale(x, dot(u, x)));
    let ny = norm(y);
    let y = div(y, ny.max(1e-12));
    if nx <= 1e-9 || ny <= 1e-9 {
        return fallback;
    }
    let z = cross(x, y);
    matrix_to_quat([[x[0], y[0], z[0]], [x[1], y[1], z[1]], [x[2], y[2], z[2]]])
}

/// Global rotations `G` of one pose (the layout of the module doc).
pub fn global_rotations(p: &Joints) -> Quats {
    let mut g = [IDENTITY; JOINTS];
    g[0] = body_frame(p, 0, root_yaw(p));
    for j in 1..JOINTS {
        let par = g[PARENTS[j]];
        g[j] = if body_of(j).is_some() {
            body_frame(p, j, par)
        } else if let Some(c) = CHILD[j] {
            let local = qrot(qconj(par), unit(sub(p[c], p[j])));
            qmul(par, qbetween(REST_DIRECTIONS[c], local))
        } else {
            par
        };
    }
    g
}

/// Local rotations `q` of one pose: `q_0 = G_0`, `q_j = conj(G_parent(j)) G_j`.
pub fn inverse_kinematics(p: &Joints) -> Quats {
    let g = global_rotations(p);
    let mut q = g;
    for j in 1..JOINTS {
        q[j] = qmul(qconj(g[PARENTS[j]]), g[j]);
    }
    q
}

/// Positions of one pose from its local rotations, root position and offsets.
pub fn forward_kinematics(q: &Quats, root: [f64; 3], offsets: &Offsets) -> Joints {
    let mut p = [[0.0; 3]; JOINTS];
    let mut g = [IDENTITY; JOINTS];
    p[0] = root;
    g[0] = q[0];
    for j in 1..JOINTS {
        let par = PARENTS[j];
        g[j] = qmul(g[par], q[j]);
        p[j] = add(p[par], qrot(g[par], offsets[j]));
    }
    p
}

// -- offsets -------------------------------------------------------------------------------

/// Offsets of one pose in the module doc's layout: FK of its IK with them gives the
/// pose back.
pub fn skeleton_offsets(p: &Joints) -> Offsets {
    let g = global_rotations(p);
    let mut off = [[0.0; 3]; JOINTS];
    for j in 1..JOINTS {
        let par = PARENTS[j];
        let d = sub(p[j], p[par]);
        off[j] = if BODY_CHILDREN.contains(&j) {
            qrot(qconj(g[par]), d)
        } else {
            scale(REST_DIRECTIONS[j], norm(d))
        };
    }
    off
}

/// Offsets of each of `n` frames: the keyframes' own, linear (per component) in the
/// frame index between consecutive keyframes and held before the first and after the
/// last (numpy's `interp`, its rounding included); the reference skeleton's when there
/// is none. `keyframes`: `(frame, pose)` in frame order.
pub fn frame_offsets(n: usize, keyframes: &[(usize, Joints)]) -> Vec<Offsets> {
    if keyframes.is_empty() {
        return vec![REFERENCE_SKELETON; n];
    }
    let offs: Vec<(f64, Offsets)> = keyframes
        .iter()
        .map(|(f, p)| (*f as f64, skeleton_offsets(p)))
        .collect();
    (0..n)
        .map(|t| motion::interpolate_held(&offs, t as f64))
        .collect()
}

/// The bone lengths of offsets (`|offset_j|`).
pub fn bone_lengths(offsets: &Offsets) -> Lengths {
    std::array::from_fn(|j| norm(offsets[j]))
}

/// The bone lengths of a pose (`|p_j - p_parent(j)|`; 0 for the root).
pub fn pose_bone_lengths(p: &Joints) -> Lengths {
    std::array::from_fn(|j| {
        if j == 0 {
            0.0
        } else {
            norm(sub(p[j], p[PARENTS[j]]))
        }
    })
}

/// `(positions, local rotations)`: the rotations of `p` on the skeleton of `offsets`,
/// from the same root.
pub fn rebuild(p: &Joints, offsets: &Offsets) -> (Joints, Quats) {
    let q = inverse_kinematics(p);
    (forward_kinematics(&q, p[0], offsets), q)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A standing pose on the reference skeleton, facing +Z, bent a little everywhere.
    pub(crate) fn rigid_pose(yaw: f64, at: [f64; 3]) -> Joints {
        let mut q = [IDENTITY; JOINTS];
        for (j, qj) in q.iter_mut().enumerate().skip(1) {
            let a = 0.15 * ((j as f64) * 1.7).sin();
            let axis = unit([(j as f64).cos(), 0.3, (j as f64 * 0.5).sin()]);
            let (s, c) = (0.5 * a).sin_cos();
            *qj = [c, s * axis[0], s * axis[1], s * axis[2]];
        }
        let (s, c) = (0.5 * yaw).sin_cos();
        q[0] = [c, 0.0, s, 0.0];
        forward_kinematics(&q, at, &REFERENCE_SKELETON)
    }

    fn close(a: &Joints, b: &Joints, tol: f64) -> bool {
        a.iter().zip(b).all(|(x, y)| norm(sub(*x, *y)) <= tol)
    }

    fn qclose(a: Quat, b: Quat, tol: f64) -> bool {
        a.iter().zip(b).all(|(x, y)| (x - y).abs() <= tol)
    }

    /// `p` with every coordinate moved by up to `amp` (deterministic), bones stretched
    /// and bodies deformed.
    fn jitter(p: &Joints, amp: f64) -> Joints {
        std::array::from_fn(|j| {
            std::array::from_fn(|k| p[j][k] + amp * ((7 * j + 3 * k) as f64 * 1.3).sin())
        })
    }

    #[test]
    fn tables_follow_the_parents() {
        // (0,2,5,8,11), (0,1,4,7,10), (0,3,6,9,12,15), (9,14,17,19,21), (9,13,16,18,20)
        for chain in [
            &[0, 2, 5, 8, 11][..],
            &[0, 1, 4, 7, 10],
            &[0, 3, 6, 9, 12, 15],
            &[9, 14, 17, 19, 21],
            &[9, 13, 16, 18, 20],
        ] {
            for w in chain.windows(2) {
                assert_eq!(PARENTS[w[1]], w[0]);
            }
        }
        assert!((1..JOINTS).all(|j| PARENTS[j] < j));
        for (j, &child) in CHILD.iter().enumerate() {
            let kids: Vec<usize> = (1..JOINTS).filter(|&c| PARENTS[c] == j).collect();
            match body_of(j) {
                Some(cs) => {
                    let mut cs = cs.to_vec();
                    cs.sort();
                    assert_eq!(cs, kids, "body {j}");
                    assert_eq!(child, None);
                }
                None => assert_eq!(child, kids.first().copied(), "joint {j}"),
            }
        }
        let mut bc: Vec<usize> = BODIES.iter().flat_map(|(_, c)| *c).collect();
        bc.sort();
        assert_eq!(bc, BODY_CHILDREN);
        for j in 1..JOINTS {
            let unused = BODY_CHILDREN.contains(&j);
            assert_eq!(
                norm(REST_DIRECTIONS[j]),
                if unused { 0.0 } else { 1.0 },
                "{j}"
            );
            if !unused {
                assert_eq!(
                    REFERENCE_SKELETON[j],
                    scale(REST_DIRECTIONS[j], REFERENCE_BONE_LENGTHS[j]),
                    "{j}"
                );
            }
            let l = bone_lengths(&REFERENCE_SKELETON)[j];
            assert!((l - REFERENCE_BONE_LENGTHS[j]).abs() < 1e-4, "{j}");
        }
    }

    #[test]
    fn quaternion_basics() {
        let q = qbetween([1.0, 0.0, 0.0], [0.0, 0.0, -1.0]);
        let r = qrot(q, [1.0, 0.0, 0.0]);
        assert!(norm(sub(r, [0.0, 0.0, -1.0])) < 1e-12);
        // opposite directions: a half turn about an axis perpendicular to u
        for u in [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0]] {
            let q = qbetween(u, scale(u, -1.0));
            assert!(norm(sub(qrot(q, u), scale(u, -1.0))) < 1e-12, "{u:?}");
        }
        let a = qbetween([0.0, 1.0, 0.0], unit([0.3, 0.2, 0.9]));
        let b = qbetween([1.0, 0.0, 0.0], unit([-0.1, 0.7, 0.2]));
        let v = [0.4, -0.5, 0.6];
        let ab = qrot(qmul(a, b), v);
        assert!(norm(sub(ab, qrot(a, qrot(b, v)))) < 1e-12);
        assert!(norm(sub(qrot(qconj(a), qrot(a, v)), v)) < 1e-12);
    }

    #[test]
    fn matrix_to_quat_inverts_every_case_of_shepperd() {
        // rotations whose largest candidate is each of w, x, y, z (half turns included)
        let axis_angle = |a: [f64; 3], t: f64| {
            let a = unit(a);
            let (s, c) = (0.5 * t).sin_cos();
            [c, s * a[0], s * a[1], s * a[2]]
        };
        for q in [
            axis_angle([0.2, 0.5, -0.3], 0.4),
            axis_angle([1.0, 0.1, 0.2], 2.9),
            axis_angle([0.1, -1.0, 0.3], 3.0),
            axis_angle([0.2, 0.1, 1.0], -2.8),
            axis_angle([0.0, 0.0, 1.0], std::f64::consts::PI),
            IDENTITY,
        ] {
            let cols = [
                qrot(q, [1.0, 0.0, 0.0]),
                qrot(q, [0.0, 1.0, 0.0]),
                qrot(q, [0.0, 0.0, 1.0]),
            ];
            let m = std::array::from_fn(|i| std::array::from_fn(|k| cols[k][i]));
            let got = matrix_to_quat(m);
            let want = if q[0] < 0.0 { q.map(|x| -x) } else { q };
            assert!(got[0] >= 0.0);
            assert!(qclose(got, want, 1e-12), "{got:?} vs {want:?}");
        }
    }

    #[test]
    fn fk_of_ik_gives_back_any_pose_on_its_own_offsets() {
        for (yaw, at) in [(0.0, [0.0, 0.95, 0.0]), (2.4, [1.5, 0.9, -3.0])] {
            let p = jitter(&rigid_pose(yaw, at), 0.02); // not rigid at all
            let q = inverse_kinematics(&p);
            let back = forward_kinematics(&q, p[0], &skeleton_offsets(&p));
            assert!(close(&back, &p, 1e-9), "FK(IK(p)) != p");
            for qj in &q {
                let n = qj.iter().map(|x| x * x).sum::<f64>().sqrt();
                assert!((n - 1.0).abs() < 1e-12, "unit quaternions");
            }
            // joints without a child keep their parent's rotation
            for leaf in [10, 11, 15, 20, 21] {
                assert!((q[leaf][0].abs() - 1.0).abs() < 1e-12, "leaf {leaf}");
            }
            // the offsets keep the bone lengths
            let (lo, lp) = (bone_lengths(&skeleton_offsets(&p)), pose_bone_lengths(&p));
            assert!((0..JOINTS).all(|j| (lo[j] - lp[j]).abs() < 1e-12));
        }
    }

    #[test]
    fn rest_pose_is_a_t_pose_facing_plus_z_with_identity_rotations() {
        let rest = forward_kinematics(&[IDENTITY; JOINTS], [0.0; 3], &REFERENCE_SKELETON);
        assert!(
            rest[4][1] < rest[1][1] && rest[7][1] < rest[4][1],
            "legs down"
        );
        assert!(rest[15][1] > rest[12][1] && rest[12][1] > rest[9][1] && rest[9][1] > rest[0][1]);
        let xs = [20, 18, 16].map(|j| rest[j][0]);
        assert!(
            xs[0] > xs[1] && xs[1] > xs[2] && xs[2] > 0.0,
            "left arm along +X"
        );
        let xs = [17, 19, 21].map(|j| rest[j][0]);
        assert!(
            0.0 > xs[0] && xs[0] > xs[1] && xs[1] > xs[2],
            "right arm along -X"
        );
        assert!(rest[10][2] > rest[7][2], "feet forward");
        for qj in inverse_kinematics(&rest) {
            assert!(qclose(qj, IDENTITY, 1e-12), "{qj:?}");
        }
        // with no horizontal facing the pose's yaw is 0
        assert_eq!(root_yaw(&[[0.0; 3]; JOINTS]), IDENTITY);
    }

    #[test]
    fn the_root_rotation_is_the_pelvis_frame() {
        let p = rigid_pose(2.4, [1.5, 0.9, -3.0]);
        let q = inverse_kinematics(&p);
        assert!(qclose(q[0], [1.2f64.cos(), 0.0, 1.2f64.sin(), 0.0], 1e-12));
        // a degenerate pelvis (hips on each other): the pose's yaw instead
        let mut d = p;
        d[2] = d[1];
        assert_eq!(global_rotations(&d)[0], root_yaw(&d));
        // a degenerate chest: its parent's rotation
        let mut d = p;
        d[12] = add(d[9], sub(d[13], d[14]));
        let g = global_rotations(&d);
        assert_eq!(g[9], g[6]);
    }

    #[test]
    fn rebuild_makes_pelvis_and_chest_rigid_and_keeps_the_bone_directions() {
        let p = jitter(&rigid_pose(0.7, [0.0, 1.0, 0.0]), 0.02); // stretchy bones
        let (r, _) = rebuild(&p, &REFERENCE_SKELETON);
        let off = skeleton_offsets(&r);
        for j in 0..JOINTS {
            assert!(
                norm(sub(off[j], REFERENCE_SKELETON[j])) < 1e-9,
                "offset {j}"
            );
        }
        for j in (1..JOINTS).filter(|j| !BODY_CHILDREN.contains(j)) {
            let (a, b) = (sub(p[j], p[PARENTS[j]]), sub(r[j], r[PARENTS[j]]));
            assert!(
                norm(sub(unit(a), unit(b))) < 1e-9,
                "joint {j} direction kept"
            );
        }
    }

    #[test]
    fn offsets_interpolate_between_keyframes_and_hold_beyond() {
        let a = rigid_pose(0.0, [0.0, 1.0, 0.0]);
        let b: Joints = std::array::from_fn(|j| scale(a[j], 1.1));
        let off = frame_offsets(11, &[(2, a), (8, b)]);
        let (oa, ob) = (skeleton_offsets(&a), skeleton_offsets(&b));
        for j in 0..JOINTS {
            for k in 0..3 {
                assert_eq!(off[0][j][k], oa[j][k]);
                assert_eq!(off[2][j][k], oa[j][k]);
                let mid = 0.5 * (oa[j][k] + ob[j][k]);
                assert!((off[5][j][k] - mid).abs() < 1e-15, "{j} {k}");
                assert_eq!(off[8][j][k], ob[j][k]);
                assert_eq!(off[10][j][k], ob[j][k]);
            }
        }
        assert_eq!(frame_offsets(3, &[])[1], REFERENCE_SKELETON);
        assert_eq!(frame_offsets(3, &[(1, a)])[2], oa);
    }
}
