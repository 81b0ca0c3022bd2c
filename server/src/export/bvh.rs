//! BVH files of the service's motions (`formats: ["bvh"]`), for Blender, Maya and
//! MotionBuilder. The twin of Python's `pmg.bvh_writer`, which says why each choice
//! was made; docs/motion.md "BVH" is the user's description.
//!
//! The skeleton's layout (`crate::skeleton`) is already BVH's: a joint's rotation moves
//! its children by their offsets. So the file is written, not fitted: OFFSETs are frame
//! 0's offsets, the root's position channels carry joint 0, and each joint's local
//! rotation becomes three Euler angles in its own order (`ROTATION_ORDERS`, the middle
//! axis along the bone so that no human pose meets gimbal lock), made continuous from
//! frame to frame. When the skeleton changes over the motion, every joint also gets
//! position channels with its offset of the frame.

use crate::request::{Offsets, Pose, Rotations};
use crate::skeleton::{PARENTS, REST_DIRECTIONS};
use std::f64::consts::PI;
use std::fmt::Write;

/// BVH joint names of the 22 joints, in pmg (HumanML3D) joint order.
pub const BVH_NAMES: [&str; 22] = [
    "Hips",
    "LeftUpLeg",
    "RightUpLeg",
    "Spine",
    "LeftLeg",
    "RightLeg",
    "Spine1",
    "LeftFoot",
    "RightFoot",
    "Spine2",
    "LeftToe",
    "RightToe",
    "Neck",
    "LeftShoulder",
    "RightShoulder",
    "Head",
    "LeftArm",
    "RightArm",
    "LeftForeArm",
    "RightForeArm",
    "LeftHand",
    "RightHand",
];

/// pmg joint index of each BVH joint, in file order (depth first: legs, spine, arms).
pub const BVH_ORDER: [usize; 22] = [
    0, 1, 4, 7, 10, 2, 5, 8, 11, 3, 6, 9, 12, 15, 13, 16, 18, 20, 14, 17, 19, 21,
];

/// Euler order of each joint's rotation channels, pmg joint order (`"ZXY"`: `R = Rz Rx Ry`).
pub const ROTATION_ORDERS: [&str; 22] = [
    "ZXY", "ZYX", "ZYX", "ZYX", "ZYX", "ZYX", "ZYX", "XZY", "XZY", "ZYX", "XZY", "XZY", "ZYX",
    "ZXY", "ZXY", "ZYX", "ZXY", "ZXY", "ZXY", "ZXY", "ZXY", "ZXY",
];

type Mat = [[f64; 3]; 3];

/// The rotation matrix of a unit quaternion (w, x, y, z).
pub fn quat_to_matrix(q: [f32; 4]) -> Mat {
    let [w, x, y, z] = q.map(f64::from);
    [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - w * z),
            2.0 * (x * z + w * y),
        ],
        [
            2.0 * (x * y + w * z),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - w * x),
        ],
        [
            2.0 * (x * z - w * y),
            2.0 * (y * z + w * x),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ]
}

fn axis(c: u8) -> usize {
    match c {
        b'X' => 0,
        b'Y' => 1,
        _ => 2,
    }
}

/// Euler angles (radians, in `order`) with `m = R_order[0](a) R_order[1](b) R_order[2](c)`
/// for a Tait-Bryan order; b in [-pi/2, pi/2]; at gimbal lock (|cos b| < 1e-9) c = 0.
pub fn matrix_to_euler(m: &Mat, order: &str) -> [f64; 3] {
    let o = order.as_bytes();
    let (i, j, k) = (axis(o[0]), axis(o[1]), axis(o[2]));
    // +1 for the cyclic orders XYZ, YZX, ZXY
    let s = if (j + 3 - i) % 3 == 1 { 1.0 } else { -1.0 };
    let b = (s * m[i][k]).clamp(-1.0, 1.0).asin();
    if m[i][i].hypot(m[i][j]) < 1e-9 {
        [(s * m[k][j]).atan2(m[j][j]), b, 0.0]
    } else {
        [
            (-s * m[j][k]).atan2(m[k][k]),
            b,
            (-s * m[i][j]).atan2(m[i][i]),
        ]
    }
}

/// Frame t's triple, of (a, b, c) and (a + pi, pi - b, c + pi) each moved by whole turns
/// nearest `prev`, the one with the smaller summed change (the same rotation either way).
fn continue_from(prev: [f64; 3], e: [f64; 3]) -> [f64; 3] {
    let near = |cand: [f64; 3]| {
        let mut out = cand;
        for (o, p) in out.iter_mut().zip(prev) {
            *o += 2.0 * PI * ((p - *o) / (2.0 * PI)).round_ties_even();
        }
        let cost: f64 = out.iter().zip(prev).map(|(o, p)| (o - p).abs()).sum();
        (out, cost)
    };
    let (a, ca) = near(e);
    let (b, cb) = near([e[0] + PI, PI - e[1], e[2] + PI]);
    if cb < ca {
        b
    } else {
        a
    }
}

fn push_numbers(line: &mut String, values: impl IntoIterator<Item = f64>) {
    for (n, v) in values.into_iter().enumerate() {
        if n > 0 {
            line.push(' ');
        }
        let start = line.len();
        let _ = write!(line, "{v:.6}");
        if &line[start..] == "-0.000000" {
            line.replace_range(start.., "0.000000");
        }
    }
}

/// The BVH text of one motion: world `joints` (only the root is read), local
/// `rotations` and `offsets` per frame, in `crate::skeleton`'s layout; 20 fps.
pub fn write_bvh(
    joints: &[Pose],
    rotations: &[Rotations],
    offsets: &[Offsets],
    fps: f64,
) -> Result<String, String> {
    let moving = super::check_motion("write_bvh", joints, rotations, offsets)?;
    let n = joints.len();
    // Euler angles in degrees, [frame][joint], continuous along the frames.
    let mut euler = vec![[[0.0f64; 3]; 22]; n];
    for j in 0..22 {
        let mut prev: Option<[f64; 3]> = None;
        for (t, rot) in rotations.iter().enumerate() {
            let e = matrix_to_euler(&quat_to_matrix(rot[j]), ROTATION_ORDERS[j]);
            let e = match prev {
                Some(p) => continue_from(p, e),
                None => e,
            };
            prev = Some(e);
            euler[t][j] = e.map(f64::to_degrees);
        }
    }

    let mut out = String::from("HIERARCHY\n");
    write_joint(&mut out, 0, 0, &offsets[0], moving);
    let _ = write!(out, "MOTION\nFrames: {n}\nFrame Time: {:.6}\n", 1.0 / fps);
    let mut line = String::new();
    for t in 0..n {
        line.clear();
        let mut row: Vec<f64> = Vec::with_capacity(22 * 6);
        for &j in &BVH_ORDER {
            if j == 0 {
                row.extend(joints[t][0].map(f64::from));
            } else if moving {
                row.extend(offsets[t][j].map(f64::from));
            }
            row.extend(euler[t][j]);
        }
        push_numbers(&mut line, row);
        out.push_str(&line);
        out.push('\n');
    }
    Ok(out)
}

fn write_joint(out: &mut String, j: usize, depth: usize, offsets: &Offsets, moving: bool) {
    let pad = "\t".repeat(depth);
    let offset = if j == 0 {
        [0.0; 3]
    } else {
        offsets[j].map(f64::from)
    };
    let _ = writeln!(
        out,
        "{pad}{} {}",
        if j == 0 { "ROOT" } else { "JOINT" },
        BVH_NAMES[j]
    );
    let _ = writeln!(out, "{pad}{{");
    let mut line = format!("{pad}\tOFFSET ");
    push_numbers(&mut line, offset);
    out.push_str(&line);
    out.push('\n');
    let rot: Vec<String> = ROTATION_ORDERS[j]
        .chars()
        .map(|a| format!("{a}rotation"))
        .collect();
    if j == 0 || moving {
        let _ = writeln!(
            out,
            "{pad}\tCHANNELS 6 Xposition Yposition Zposition {}",
            rot.join(" ")
        );
    } else {
        let _ = writeln!(out, "{pad}\tCHANNELS 3 {}", rot.join(" "));
    }
    let children: Vec<usize> = BVH_ORDER
        .iter()
        .copied()
        .filter(|&c| c != 0 && PARENTS[c] == j)
        .collect();
    if children.is_empty() {
        // An End Site along the leaf's rest direction, half its bone long.
        let o = offsets[j].map(f64::from);
        let len = (o[0] * o[0] + o[1] * o[1] + o[2] * o[2]).sqrt();
        let end = REST_DIRECTIONS[j].map(|d| d * 0.5 * len);
        let _ = writeln!(out, "{pad}\tEnd Site\n{pad}\t{{");
        let mut line = format!("{pad}\t\tOFFSET ");
        push_numbers(&mut line, end);
        out.push_str(&line);
        let _ = writeln!(out, "\n{pad}\t}}");
    } else {
        for c in children {
            write_joint(out, c, depth + 1, offsets, moving);
        }
    }
    let _ = writeln!(out, "{pad}}}");
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rz(a: f64) -> Mat {
        let (s, c) = a.sin_cos();
        [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    }
    fn rx(a: f64) -> Mat {
        let (s, c) = a.sin_cos();
        [[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]]
    }
    fn ry(a: f64) -> Mat {
        let (s, c) = a.sin_cos();
        [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
    }
    fn mul(a: &Mat, b: &Mat) -> Mat {
        let mut m = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                m[i][j] = (0..3).map(|k| a[i][k] * b[k][j]).sum();
            }
        }
        m
    }
    fn elemental(axis: char, a: f64) -> Mat {
        match axis {
            'X' => rx(a),
            'Y' => ry(a),
            _ => rz(a),
        }
    }

    #[test]
    fn euler_decomposition_inverts_composition_in_every_order() {
        for order in ["XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"] {
            for &(a, b, c) in &[(0.3, -1.2, 2.9), (-2.5, 0.7, -0.4), (1.0, 1.5, -3.0)] {
                let ax: Vec<char> = order.chars().collect();
                let m = mul(
                    &mul(&elemental(ax[0], a), &elemental(ax[1], b)),
                    &elemental(ax[2], c),
                );
                let e = matrix_to_euler(&m, order);
                assert!(
                    (e[0] - a).abs() < 1e-12
                        && (e[1] - b).abs() < 1e-12
                        && (e[2] - c).abs() < 1e-12,
                    "{order}: {e:?} vs {:?}",
                    (a, b, c)
                );
            }
        }
    }

    #[test]
    fn continuity_picks_the_nearest_equivalent_triple() {
        // 179 degrees then -179 degrees of yaw: the second becomes 181.
        let e = continue_from(
            [0.0, 0.0, 179f64.to_radians()],
            [0.0, 0.0, (-179f64).to_radians()],
        );
        assert!((e[2].to_degrees() - 181.0).abs() < 1e-9, "{e:?}");
    }

    #[test]
    fn mismatched_lengths_are_refused() {
        let err = write_bvh(
            &[[[0.0; 3]; 22]; 2],
            &[[[1.0, 0.0, 0.0, 0.0]; 22]; 1],
            &[[[0.0; 3]; 22]; 2],
            20.0,
        )
        .unwrap_err();
        assert!(err.contains("write_bvh"), "{err}");
    }
}
