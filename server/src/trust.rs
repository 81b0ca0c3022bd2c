//! Pose trust (docs/contract.md section 7, step 1's last part; the Python reference is
//! `models/pmg/trust.py`, whose docstring has the figures): between two keyframes the
//! model's poses are kept as far as the model continues the keyframes' poses, and give
//! way to the interpolation of the keyframes where it does not.
//!
//! On motion it knows, the model's generated frame next to a keyframe carries the
//! keyframe's pose on (a few degrees between their bone directions); on motion it never
//! saw it starts a pose of its own (tens of degrees), and there its poses between the
//! keyframes were further from the real ones than the keyframes' interpolation. So each
//! given frame a gets a distrust `c_a` from that angle ([`distrust`]), and between
//! consecutive given frames a < b each generated frame's root-relative pose (its joints
//! less the root's XZ) moves toward the linear interpolation of a's and b's by
//! `(1 - u) c_a + u c_b` ([`blend`]); beyond the first (last) given frame, toward that
//! frame's pose while the root stays near it. The root's XZ never changes.

use crate::decode::{self, neighbour, Joints, Ric};
use crate::motion::JOINTS;
use crate::skeleton::PARENTS;

/// Mean bone-direction angle (degrees) up to which the model's poses are kept as they are.
pub const TRUST_FULL: f64 = 15.0;
/// ... and from which the frames between two given frames follow the interpolation.
pub const TRUST_NONE: f64 = 35.0;
/// Beyond the first and the last given frame an untrusted given pose is held while the
/// root stays this close to where it was (metres, about a step), fading out linearly
/// with the distance: a body that walks on takes the model's poses back.
pub const HOLD_REACH: f64 = 0.5;

/// Unit directions of the bones whose parent is not the root (their direction in ric
/// needs no root height), in joint order.
fn directions(ric: &Ric) -> Vec<[f64; 3]> {
    (1..JOINTS)
        .filter(|&j| PARENTS[j] != 0)
        .map(|j| {
            let (c, p) = (ric[j - 1], ric[PARENTS[j] - 1]);
            let d = [c[0] - p[0], c[1] - p[1], c[2] - p[2]];
            let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt().max(1e-12);
            [d[0] / len, d[1] / len, d[2] / len]
        })
        .collect()
}

/// The distrust of each frame of one run (0 where not given, and for a given frame
/// without a generated neighbour): `clip((theta - TRUST_FULL) / (TRUST_NONE -
/// TRUST_FULL), 0, 1)`, theta the mean angle (degrees) between the bone directions of
/// the given frame's raw ric and its neighbour's.
pub fn distrust(ric: &[Ric], given: &[bool]) -> Vec<f64> {
    (0..given.len())
        .map(|a| {
            let Some(nb) = given[a].then(|| neighbour(given, a)).flatten() else {
                return 0.0;
            };
            let (da, db) = (directions(&ric[a]), directions(&ric[nb]));
            let theta = da
                .iter()
                .zip(&db)
                .map(|(x, y)| {
                    let cos = (x[0] * y[0] + x[1] * y[1] + x[2] * y[2]).clamp(-1.0, 1.0);
                    cos.acos().to_degrees()
                })
                .sum::<f64>()
                / da.len() as f64;
            ((theta - TRUST_FULL) / (TRUST_NONE - TRUST_FULL)).clamp(0.0, 1.0)
        })
        .collect()
}

/// Frame `p` moved by `w` toward `pose` (root-relative: XZ from the root, absolute
/// heights) placed at its own root's XZ.
fn toward(p: &mut Joints, w: f64, pose: &Joints) {
    let base = [p[0][0], 0.0, p[0][2]];
    for (pj, qj) in p.iter_mut().zip(pose) {
        for k in 0..3 {
            pj[k] += w * (base[k] + qj[k] - pj[k]);
        }
    }
}

/// One run's canonical joints with each generated frame between two given frames moved
/// toward their interpolation, and each frame beyond the first (last) given frame
/// toward that frame's pose while the root stays within [`HOLD_REACH`] of it, by the
/// weights of `c` ([`distrust`]).
pub fn blend(joints: &mut [Joints], given: &[bool], c: &[f64]) {
    let anchors: Vec<usize> = (0..given.len()).filter(|&t| given[t]).collect();
    let (Some(&first), Some(&last)) = (anchors.first(), anchors.last()) else {
        return;
    };
    // root-relative poses keep their heights: only the root's XZ is taken off
    let local = |p: &Joints| -> Joints {
        std::array::from_fn(|j| [p[j][0] - p[0][0], p[j][1], p[j][2] - p[0][2]])
    };
    for w2 in anchors.windows(2) {
        let (a, b) = (w2[0], w2[1]);
        let (la, lb) = (local(&joints[a]), local(&joints[b]));
        for (i, frame) in joints[a + 1..b].iter_mut().enumerate() {
            let u = (i + 1) as f64 / (b - a) as f64;
            let pose: Joints = std::array::from_fn(|j| {
                std::array::from_fn(|k| (1.0 - u) * la[j][k] + u * lb[j][k])
            });
            toward(frame, (1.0 - u) * c[a] + u * c[b], &pose);
        }
    }
    let n = joints.len();
    for (a, beyond) in [(first, 0..first), (last, last + 1..n)] {
        let (pose, root) = (local(&joints[a]), joints[a][0]);
        for frame in &mut joints[beyond] {
            let away = (frame[0][0] - root[0]).hypot(frame[0][2] - root[2]);
            toward(frame, c[a] * (1.0 - away / HOLD_REACH).max(0.0), &pose);
        }
    }
}

/// Decoded canonical joints ([`decode::decode_joints`]) of raw features `[n * 267]`,
/// each run of `known` frames blended on its own; frames outside `known` stay.
pub fn trust_poses(raw: &[f32], joints: &mut [Joints], given: &[bool], known: &[bool]) {
    let ric: Vec<Ric> = (0..given.len()).map(|t| decode::ric_of(raw, t)).collect();
    for (lo, hi) in decode::runs(known) {
        let c = distrust(&ric[lo..hi], &given[lo..hi]);
        blend(&mut joints[lo..hi], &given[lo..hi], &c);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A pose's ric with every bone not attached to the root tilted by `deg` toward a
    /// fixed perpendicular direction, rebuilt down the chains.
    fn tilted(ric: &Ric, deg: f64) -> Ric {
        let mut out = *ric;
        for j in 1..JOINTS {
            let p = PARENTS[j];
            if p == 0 {
                continue;
            }
            let d: [f64; 3] = std::array::from_fn(|k| ric[j - 1][k] - ric[p - 1][k]);
            let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            let d = d.map(|x| x / len);
            let f = [0.3, 0.5, 0.8];
            let s = [
                d[1] * f[2] - d[2] * f[1],
                d[2] * f[0] - d[0] * f[2],
                d[0] * f[1] - d[1] * f[0],
            ];
            let sl = (s[0] * s[0] + s[1] * s[1] + s[2] * s[2]).sqrt();
            let r = deg.to_radians();
            out[j - 1] = std::array::from_fn(|k| {
                out[p - 1][k] + len * (r.cos() * d[k] + r.sin() * s[k] / sl)
            });
        }
        out
    }

    fn pose() -> Ric {
        // a standing pose: joints spread so that no bone has zero length
        std::array::from_fn(|j| {
            let x = j as f64;
            [
                0.1 * (x * 0.7).sin(),
                0.9 + 0.04 * x,
                0.05 * (x * 1.3).cos(),
            ]
        })
    }

    #[test]
    fn distrust_is_the_bone_angle_to_the_neighbour_on_a_ramp() {
        let given = [true, false, false, true, false];
        for (deg, want) in [
            (0.0, 0.0),
            (10.0, 0.0),
            (TRUST_FULL + 5.0, 0.25),
            (25.0, 0.5),
            (50.0, 1.0),
        ] {
            let mut ric = vec![pose(); 5];
            ric[1] = tilted(&pose(), deg);
            let c = distrust(&ric, &given);
            assert!((c[0] - want).abs() < 1e-9, "{deg} deg: {} != {want}", c[0]);
            assert_eq!(
                &c[1..],
                &[0.0; 4],
                "not given, or a neighbour that holds the pose"
            );
        }
        // given frames without a generated neighbour are trusted
        assert_eq!(distrust(&vec![pose(); 3], &[true; 3]), vec![0.0; 3]);
    }

    #[test]
    fn untrusted_keyframes_pull_the_poses_between_to_their_interpolation() {
        let n = 12;
        let mut joints: Vec<Joints> = (0..n)
            .map(|t| {
                std::array::from_fn(|j| {
                    let x = (t * 31 + j * 7) as f64;
                    [x.sin(), (0.5 * x).cos(), (0.3 * x).sin()]
                })
            })
            .collect();
        // beyond the ends: frame 0's root half HOLD_REACH from frame 2's, frame 1's at
        // it, frames 9..12 farther than HOLD_REACH from frame 8's
        let r2 = joints[2][0];
        joints[0][0] = [
            r2[0] + 0.3 * HOLD_REACH,
            joints[0][0][1],
            r2[2] + 0.4 * HOLD_REACH,
        ];
        joints[1][0] = [r2[0], joints[1][0][1], r2[2]];
        let r8 = joints[8][0];
        for (i, p) in joints[9..12].iter_mut().enumerate() {
            p[0] = [r8[0], p[0][1], r8[2] + 1.01 * HOLD_REACH * (i + 1) as f64];
        }
        let orig = joints.clone();
        let mut given = vec![false; n];
        given[2] = true;
        given[8] = true;
        let mut c = vec![0.0; n];
        blend(&mut joints, &given, &c);
        assert_eq!(joints, orig, "no distrust: nothing moves");
        c[2] = 1.0;
        c[8] = 1.0;
        blend(&mut joints, &given, &c);
        let local = |p: &Joints, j: usize, k: usize| p[j][k] - if k == 1 { 0.0 } else { p[0][k] };
        let close = |x: f64, y: f64| (x - y).abs() < 1e-12;
        for t in 3..8 {
            let u = (t - 2) as f64 / 6.0;
            for j in 0..JOINTS {
                for k in 0..3 {
                    let want = (1.0 - u) * local(&orig[2], j, k) + u * local(&orig[8], j, k);
                    assert!(close(local(&joints[t], j, k), want));
                }
            }
            assert_eq!(
                [joints[t][0][0], joints[t][0][2]],
                [orig[t][0][0], orig[t][0][2]]
            );
        }
        // beyond the ends the given pose is held, fading with the root's distance from it
        for (t, w) in [(1, 1.0), (0, 0.5)] {
            for j in 0..JOINTS {
                for k in 0..3 {
                    let target = if k == 1 { 0.0 } else { orig[t][0][k] } + local(&orig[2], j, k);
                    assert!(close(
                        joints[t][j][k],
                        orig[t][j][k] + w * (target - orig[t][j][k])
                    ));
                }
            }
        }
        for t in [2, 8, 9, 10, 11] {
            assert_eq!(joints[t], orig[t], "frame {t}: given, or beyond HOLD_REACH");
        }
    }
}
