//! A rigid skeleton (docs/contract.md section 7, step 2; the Python reference is
//! `models/pmg/skeleton.py`): joint rotations from positions (IK), positions from
//! rotations (FK), and the bone lengths a motion is rebuilt with.
//!
//! The model outputs joint positions whose bones stretch from frame to frame. The
//! service returns joints of one skeleton instead: IK turns the decoded positions into
//! local joint rotations (bone directions only), FK rebuilds the positions on fixed
//! bone lengths. The lengths are the keyframes' own (the user's character): per frame,
//! linear between two consecutive keyframes' lengths and held beyond the first and
//! last, so every keyframe is met and one character stays rigid. With no keyframe the
//! HumanML3D reference skeleton is used (the one the training data is retargeted to).
//!
//! Rotations (the `rotations` output format; docs/motion.md, "Rotations"): unit
//! quaternions `(w, x, y, z)` rotating column vectors. Joint 0 holds the root's global
//! rotation, a yaw about +Y taking +Z to the body's forward (from hips and shoulders);
//! every other joint j the local rotation `q_j` of the bone parent(j) -> j, with
//! `G_j = G_parent(j) q_j` and `p_j = p_parent(j) + G_j (REST[j] * len_j)`. Each `q_j`
//! is the shortest arc from the rest direction to the bone's direction seen from the
//! parent's frame (no twist is invented).

use crate::decode::Joints;
use crate::motion::{self, JOINTS};

/// A unit quaternion `(w, x, y, z)`.
pub type Quat = [f64; 4];
/// One local rotation per joint (the layout of the module doc).
pub type Quats = [Quat; JOINTS];
/// Bone lengths of one frame, per joint (the bone parent(j) -> j; 0 for the root).
pub type Lengths = [f64; JOINTS];

/// Parent of each joint (HumanML3D's kinematic chains); the root has none. Every
/// parent comes before its children, so index order is a topological order.
pub const PARENTS: [usize; JOINTS] = [
    0, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19,
];

/// Unit rest direction of each bone parent -> joint (HumanML3D's `RAW_OFFSETS`; row 0
/// unused): legs and arms straight down, spine up, feet forward.
pub const REST: [[f64; 3]; JOINTS] = [
    [0.0, 0.0, 0.0],
    [1.0, 0.0, 0.0],
    [-1.0, 0.0, 0.0],
    [0.0, 1.0, 0.0],
    [0.0, -1.0, 0.0],
    [0.0, -1.0, 0.0],
    [0.0, 1.0, 0.0],
    [0.0, -1.0, 0.0],
    [0.0, -1.0, 0.0],
    [0.0, 1.0, 0.0],
    [0.0, 0.0, 1.0],
    [0.0, 0.0, 1.0],
    [0.0, 1.0, 0.0],
    [1.0, 0.0, 0.0],
    [-1.0, 0.0, 0.0],
    [0.0, 0.0, 1.0],
    [0.0, -1.0, 0.0],
    [0.0, -1.0, 0.0],
    [0.0, -1.0, 0.0],
    [0.0, -1.0, 0.0],
    [0.0, -1.0, 0.0],
    [0.0, -1.0, 0.0],
];

/// Bone lengths (metres) of the HumanML3D reference skeleton (`pmg.motion`'s
/// `REFERENCE_BONE_LENGTHS`).
pub const REFERENCE_BONE_LENGTHS: Lengths = [
    0.0, 0.1030740, 0.1098835, 0.1315683, 0.3936233, 0.3901882, 0.1431903, 0.4324335, 0.4256438,
    0.0573647, 0.1433816, 0.1494191, 0.2193602, 0.1374869, 0.1433830, 0.1030391, 0.1316141,
    0.1229842, 0.2568398, 0.2630920, 0.2660116, 0.2698759,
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
    scale(v, 1.0 / norm(v).max(1e-12))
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
        let a = scale(a, 1.0 / norm(a));
        return [0.0, a[0], a[1], a[2]];
    }
    [q[0] / n, q[1] / n, q[2] / n, q[3] / n]
}

// -- IK / FK ------------------------------------------------------------------------------

/// The yaw about +Y taking +Z to a pose's forward (`forward = up x across` from hips
/// and shoulders); the identity when the pose has no horizontal facing.
pub fn root_rotation(p: &Joints) -> Quat {
    let (ax, az) = motion::across_xz(p);
    let (fx, fz) = (az, -ax);
    let psi = if fx.hypot(fz) <= 1e-9 {
        0.0
    } else {
        fx.atan2(fz)
    };
    let (s, c) = (0.5 * psi).sin_cos();
    [c, 0.0, s, 0.0]
}

/// Local rotations of one pose (the layout of the module doc).
pub fn inverse_kinematics(p: &Joints) -> Quats {
    let mut q = [IDENTITY; JOINTS];
    let mut g = [IDENTITY; JOINTS];
    q[0] = root_rotation(p);
    g[0] = q[0];
    for j in 1..JOINTS {
        let par = PARENTS[j];
        let d = unit(sub(p[j], p[par]));
        let local = qrot(qconj(g[par]), d);
        q[j] = qbetween(REST[j], local);
        g[j] = qmul(g[par], q[j]);
    }
    q
}

/// Positions of one pose from its local rotations, root position and bone lengths.
pub fn forward_kinematics(q: &Quats, root: [f64; 3], lengths: &Lengths) -> Joints {
    let mut p = [[0.0; 3]; JOINTS];
    let mut g = [IDENTITY; JOINTS];
    p[0] = root;
    g[0] = q[0];
    for j in 1..JOINTS {
        let par = PARENTS[j];
        g[j] = qmul(g[par], q[j]);
        p[j] = add(p[par], qrot(g[j], scale(REST[j], lengths[j])));
    }
    p
}

// -- bone lengths -------------------------------------------------------------------------

/// `|p_j - p_parent(j)|` per joint (0 for the root).
pub fn bone_lengths(p: &Joints) -> Lengths {
    let mut out = [0.0; JOINTS];
    for j in 1..JOINTS {
        out[j] = norm(sub(p[j], p[PARENTS[j]]));
    }
    out
}

/// Bone lengths of each of `n` frames: the keyframes' own, linear in the frame index
/// between consecutive keyframes and held before the first and after the last; the
/// reference skeleton's when there is none. `keyframes`: `(frame, pose)` in frame order.
pub fn frame_bone_lengths(n: usize, keyframes: &[(usize, Joints)]) -> Vec<Lengths> {
    if keyframes.is_empty() {
        return vec![REFERENCE_BONE_LENGTHS; n];
    }
    let lens: Vec<(usize, Lengths)> = keyframes
        .iter()
        .map(|(f, p)| (*f, bone_lengths(p)))
        .collect();
    (0..n)
        .map(|t| match lens.iter().position(|(f, _)| *f >= t) {
            None => lens[lens.len() - 1].1,
            Some(0) => lens[0].1,
            Some(i) if lens[i].0 == t => lens[i].1,
            Some(i) => {
                let ((fa, a), (fb, b)) = (lens[i - 1], lens[i]);
                let s = (t - fa) as f64 / (fb - fa) as f64;
                std::array::from_fn(|j| a[j] + s * (b[j] - a[j]))
            }
        })
        .collect()
}

/// `(positions, local rotations)`: the bone directions of `p` on bones of `lengths`,
/// from the same root.
pub fn rebuild(p: &Joints, lengths: &Lengths) -> (Joints, Quats) {
    let q = inverse_kinematics(p);
    (forward_kinematics(&q, p[0], lengths), q)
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
        forward_kinematics(&q, at, &REFERENCE_BONE_LENGTHS)
    }

    fn close(a: &Joints, b: &Joints, tol: f64) -> bool {
        a.iter().zip(b).all(|(x, y)| norm(sub(*x, *y)) <= tol)
    }

    #[test]
    fn parents_are_the_kinematic_chains() {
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
        assert!(REST[1..].iter().all(|r| (norm(*r) - 1.0).abs() < 1e-12));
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
    fn fk_of_ik_is_the_pose_on_a_rigid_skeleton() {
        for (yaw, at) in [(0.0, [0.0, 0.95, 0.0]), (2.4, [1.5, 0.9, -3.0])] {
            let p = rigid_pose(yaw, at);
            let lens = bone_lengths(&p);
            for j in 1..JOINTS {
                assert!((lens[j] - REFERENCE_BONE_LENGTHS[j]).abs() < 1e-12);
            }
            let (back, q) = rebuild(&p, &lens);
            assert!(close(&back, &p, 1e-9), "FK(IK(p)) != p");
            for qj in &q {
                let n = qj.iter().map(|x| x * x).sum::<f64>().sqrt();
                assert!((n - 1.0).abs() < 1e-12, "unit quaternions");
            }
            // the root rotation is the pose's yaw
            let psi = 2.0 * q[0][2].atan2(q[0][0]);
            assert!(crate::decode::wrap(psi - yaw).abs() < 0.2, "{psi} vs {yaw}");
        }
    }

    #[test]
    fn fk_on_other_lengths_keeps_directions_and_sets_lengths() {
        let p = rigid_pose(0.7, [0.0, 1.0, 0.0]);
        let long: Lengths = std::array::from_fn(|j| REFERENCE_BONE_LENGTHS[j] * 1.2);
        let q = inverse_kinematics(&p);
        let r = forward_kinematics(&q, p[0], &long);
        let got = bone_lengths(&r);
        for j in 1..JOINTS {
            assert!((got[j] - long[j]).abs() < 1e-12);
            let (a, b) = (sub(p[j], p[PARENTS[j]]), sub(r[j], r[PARENTS[j]]));
            assert!(
                norm(sub(unit(a), unit(b))) < 1e-9,
                "joint {j} direction kept"
            );
        }
    }

    #[test]
    fn bone_lengths_interpolate_between_keyframes_and_hold_beyond() {
        let a = rigid_pose(0.0, [0.0, 1.0, 0.0]);
        let mut b = a;
        for j in 1..JOINTS {
            // every bone twice as long, same directions
            b[j] = add(b[PARENTS[j]], scale(sub(a[j], a[PARENTS[j]]), 2.0));
        }
        let lens = frame_bone_lengths(10, &[(2, a), (6, b)]);
        let la = bone_lengths(&a);
        for j in 1..JOINTS {
            assert!((lens[0][j] - la[j]).abs() < 1e-12);
            assert!((lens[2][j] - la[j]).abs() < 1e-12);
            assert!((lens[4][j] - 1.5 * la[j]).abs() < 1e-12);
            assert!((lens[6][j] - 2.0 * la[j]).abs() < 1e-12);
            assert!((lens[9][j] - 2.0 * la[j]).abs() < 1e-12);
        }
        assert_eq!(frame_bone_lengths(3, &[])[1], REFERENCE_BONE_LENGTHS);
    }
}
