//! Motion numbers (docs/contract.md section 1): the 267-dim PMG frame, keyframe
//! encoding, normalization, given-frame masking, and a given frame's joints from its
//! absolute channels (the inverse of the encoding). Generated frames are turned into
//! joints by the output stages (`decode`, `skeleton`, `footlock`, `output`).
//!
//! Users work in their own world coordinates; the model works in a canonical frame
//! (the earliest keyframe's root at the XZ origin, facing +Z), as its training clips
//! do. [`Canonical`] is that one rigid transform: keyframes go in through it and
//! output joints come back through its inverse, so both directions live here next
//! to each other and cannot drift apart.
//!
//! Rotations follow the contract's row-vector convention: `p_world = p_ric @ R_y(phi)`
//! with `R_y(phi) = [[c,0,s],[0,1,0],[-s,0,c]]`. The math runs in f64 and is stored
//! as f32, like the arrays the graphs take.

use crate::request::{Keyframe, Pose};

/// Dims of one PMG frame: `[yaw, root x, y, z]` + the 263 HumanML3D dims.
pub const FEATURE_DIM: usize = 267;
/// Joints of the HumanML3D skeleton.
pub const JOINTS: usize = 22;

/// Ranges (half-open) of the dims a given frame carries: yaw, root xyz, ric, foot contacts.
pub const GIVEN_RANGES: [(usize, usize); 3] = [(0, 4), (8, 71), (263, 267)];
/// Number of dims a given frame carries (`GIVEN_DIMS.len()`).
pub const GIVEN_DIM_COUNT: usize = 71;
/// The dims a given frame carries, in increasing order (contract section 1).
pub const GIVEN_DIMS: [usize; GIVEN_DIM_COUNT] = given_dims();

const fn given_dims() -> [usize; GIVEN_DIM_COUNT] {
    let mut out = [0usize; GIVEN_DIM_COUNT];
    let mut n = 0;
    let mut r = 0;
    while r < GIVEN_RANGES.len() {
        let (a, b) = GIVEN_RANGES[r];
        let mut d = a;
        while d < b {
            out[n] = d;
            n += 1;
            d += 1;
        }
        r += 1;
    }
    out
}

/// `GIVEN_MASK[d]` is true when dim `d` is kept in a given frame.
pub const GIVEN_MASK: [bool; FEATURE_DIM] = given_mask();

const fn given_mask() -> [bool; FEATURE_DIM] {
    let mut m = [false; FEATURE_DIM];
    let mut i = 0;
    while i < GIVEN_DIM_COUNT {
        m[GIVEN_DIMS[i]] = true;
        i += 1;
    }
    m
}

/// First dim of ric (joints 1..21, 3 each) in the 267 layout.
const RIC: usize = 8;
/// Foot contact dims start; joints in the order of the contract: L ankle, L toe, R ankle, R toe.
const CONTACTS: usize = 263;
pub const CONTACT_JOINTS: [usize; 4] = [7, 10, 8, 11];
/// Face direction joints: r_hip, l_hip, r_shoulder, l_shoulder.
const FACE: [usize; 4] = [2, 1, 17, 16];

/// Below this horizontal length of `across` a pose has no facing (as in `pmg.motion`).
const FACING_EPS: f64 = 1e-9;

/// `across = (r_hip - l_hip) + (r_shoulder - l_shoulder)` on XZ: the facing's basis.
pub(crate) fn across_xz(p: &[[f64; 3]; JOINTS]) -> (f64, f64) {
    let [rh, lh, rs, ls] = FACE;
    let ax = (p[rh][0] - p[lh][0]) + (p[rs][0] - p[ls][0]);
    let az = (p[rh][2] - p[lh][2]) + (p[rs][2] - p[ls][2]);
    (ax, az)
}

/// Whether a pose's hips and shoulders give a horizontal facing direction. Front ends
/// reject keyframes without one (the Python encoder raises on them); the engine treats
/// such a pose as facing +Z rather than failing.
pub fn facing_defined(pose: &Pose) -> bool {
    let (ax, az) = across_xz(&pose_f64(pose));
    let n = (ax * ax + az * az).sqrt();
    n.is_finite() && n > FACING_EPS
}

/// Yaw of a pose's facing direction, `phi` such that `(0,0,1) @ R_y(phi)` is the
/// forward direction (`forward = up x across`, `across = (r_hip - l_hip) +
/// (r_shoulder - l_shoulder)` on XZ). A pose without one (see [`facing_defined`])
/// faces +Z (phi = 0).
pub fn facing_yaw(p: &[[f64; 3]; JOINTS]) -> f64 {
    let (ax, az) = across_xz(p);
    let n = (ax * ax + az * az).sqrt();
    if !(n.is_finite() && n > FACING_EPS) {
        return 0.0;
    }
    let (ax, az) = (ax / n, az / n);
    // forward = up x across = (az, 0, -ax); (0,0,1) @ R_y(phi) = (-sin phi, 0, cos phi)
    let (fx, fz) = (az, -ax);
    (-fx).atan2(fz)
}

/// `p @ R_y(phi)` for a row vector p.
#[inline]
pub fn rot_y(p: [f64; 3], phi: f64) -> [f64; 3] {
    let (s, c) = phi.sin_cos();
    [c * p[0] - s * p[2], p[1], s * p[0] + c * p[2]]
}

/// The rigid transform from user world space to the model's canonical frame:
/// `p_c = (p - shift) @ R_y(-yaw)`, with `shift = (x0, 0, z0)`. Y is never shifted.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Canonical {
    pub yaw: f64,
    pub shift_x: f64,
    pub shift_z: f64,
}

impl Canonical {
    pub const IDENTITY: Canonical = Canonical {
        yaw: 0.0,
        shift_x: 0.0,
        shift_z: 0.0,
    };

    /// From the earliest keyframe (smallest `frame`); identity with no keyframes.
    pub fn from_keyframes(keyframes: &[Keyframe]) -> Canonical {
        match keyframes.iter().min_by_key(|k| k.frame) {
            None => Canonical::IDENTITY,
            Some(k) => Canonical::from_pose(&pose_f64(&k.joints)),
        }
    }

    /// The transform that puts `p`'s root at the XZ origin, facing +Z.
    pub fn from_pose(p: &[[f64; 3]; JOINTS]) -> Canonical {
        Canonical {
            yaw: facing_yaw(p),
            shift_x: p[0][0],
            shift_z: p[0][2],
        }
    }

    /// The transform whose `to_world` is this one's `to_canonical` (and back).
    pub fn inverse(&self) -> Canonical {
        // to_canonical(p) = p @ R_y(-yaw) - shift @ R_y(-yaw)
        let s = rot_y([self.shift_x, 0.0, self.shift_z], -self.yaw);
        Canonical {
            yaw: -self.yaw,
            shift_x: -s[0],
            shift_z: -s[2],
        }
    }

    /// Where a generated motion's canonical joints go in the output. With keyframes,
    /// back to the user's world (`self`). With none, `self` is the identity and the
    /// model's frame 0 is moved to the XZ origin, facing +Z: DESIGN section 2 says a
    /// text-only motion starts there (as the training clips do), and the model's
    /// absolute root channels only approximate it. A rigid move: the motion's shape,
    /// path length and heights do not change.
    pub fn placement(&self, has_keyframes: bool, first_frame: &[[f64; 3]; JOINTS]) -> Canonical {
        if has_keyframes {
            *self
        } else {
            Canonical::from_pose(first_frame).inverse()
        }
    }

    #[inline]
    pub fn to_canonical(&self, p: [f64; 3]) -> [f64; 3] {
        rot_y([p[0] - self.shift_x, p[1], p[2] - self.shift_z], -self.yaw)
    }

    #[inline]
    pub fn to_world(&self, p: [f64; 3]) -> [f64; 3] {
        let q = rot_y(p, self.yaw);
        [q[0] + self.shift_x, q[1], q[2] + self.shift_z]
    }
}

fn pose_f64(p: &Pose) -> [[f64; 3]; JOINTS] {
    let mut out = [[0.0; 3]; JOINTS];
    for (o, j) in out.iter_mut().zip(p.iter()) {
        *o = [j[0] as f64, j[1] as f64, j[2] as f64];
    }
    out
}

/// Mean and std of the 267 dims (from the bundle manifest).
#[derive(Debug, Clone)]
pub struct Normalizer {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

impl Normalizer {
    pub fn new(mean: Vec<f32>, std: Vec<f32>) -> Normalizer {
        assert_eq!(mean.len(), FEATURE_DIM);
        assert_eq!(std.len(), FEATURE_DIM);
        Normalizer { mean, std }
    }

    /// `norm = (raw - mean) / std`, in place over whole frames.
    pub fn normalize(&self, frames: &mut [f32]) {
        for f in frames.chunks_exact_mut(FEATURE_DIM) {
            for ((v, m), s) in f.iter_mut().zip(&self.mean).zip(&self.std) {
                *v = (*v - m) / s;
            }
        }
    }

    /// One frame normalized in f64 (the keyframe path, as the Python encoder does it).
    pub fn normalize_f64_into(&self, raw: &[f64; FEATURE_DIM], out: &mut [f32]) {
        for (d, o) in out.iter_mut().enumerate().take(FEATURE_DIM) {
            *o = ((raw[d] - self.mean[d] as f64) / self.std[d] as f64) as f32;
        }
    }

    /// `raw = norm * std + mean`, in place over whole frames.
    pub fn denormalize(&self, frames: &mut [f32]) {
        for f in frames.chunks_exact_mut(FEATURE_DIM) {
            for ((v, m), s) in f.iter_mut().zip(&self.mean).zip(&self.std) {
                *v = *v * s + m;
            }
        }
    }
}

/// Zero every dim a given frame does not carry (in normalized space).
pub fn mask_given(frame: &mut [f32]) {
    for (v, keep) in frame.iter_mut().zip(GIVEN_MASK.iter()) {
        if !keep {
            *v = 0.0;
        }
    }
}

/// Raw (de-normalized) 267 of one pose already in canonical space, in f64. Dims 4..8
/// and the rotation/velocity dims stay 0: they are masked in normalized space anyway.
pub fn raw_frame_from_canonical(
    p: &[[f64; 3]; JOINTS],
    contact_height: &[f32; 4],
) -> [f64; FEATURE_DIM] {
    let mut f = [0.0f64; FEATURE_DIM];
    let phi = facing_yaw(p);
    let root = p[0];
    f[0] = phi;
    f[1] = root[0];
    f[2] = root[1];
    f[3] = root[2];
    for (pj, ric) in p[1..]
        .iter()
        .zip(f[RIC..RIC + 3 * (JOINTS - 1)].chunks_exact_mut(3))
    {
        let local = [pj[0] - root[0], pj[1], pj[2] - root[2]];
        ric.copy_from_slice(&rot_y(local, -phi));
    }
    for (i, &j) in CONTACT_JOINTS.iter().enumerate() {
        f[CONTACTS + i] = if p[j][1] < contact_height[i] as f64 {
            1.0
        } else {
            0.0
        };
    }
    f
}

/// Keyframes encoded for the model.
#[derive(Debug, Clone)]
pub struct EncodedKeyframes {
    pub canonical: Canonical,
    /// `[frames * 267]` row-major, normalized and masked; zero rows where not given.
    pub given: Vec<f32>,
    /// Given frame indices, increasing.
    pub frames: Vec<usize>,
}

/// Encode the keyframes of a request (contract section 1, steps 1-4).
///
/// `keyframes` need not be sorted; every `frame` must be `< n_frames` (the front ends
/// check this; a frame out of range is skipped here rather than panicking).
pub fn encode_keyframes(
    keyframes: &[Keyframe],
    n_frames: usize,
    norm: &Normalizer,
    contact_height: &[f32; 4],
) -> EncodedKeyframes {
    let canonical = Canonical::from_keyframes(keyframes);
    let mut given = vec![0.0f32; n_frames * FEATURE_DIM];
    let mut frames = Vec::with_capacity(keyframes.len());
    for k in keyframes {
        if k.frame >= n_frames {
            continue;
        }
        let w = pose_f64(&k.joints);
        let mut c = [[0.0f64; 3]; JOINTS];
        for (cj, wj) in c.iter_mut().zip(w.iter()) {
            *cj = canonical.to_canonical(*wj);
        }
        let raw = raw_frame_from_canonical(&c, contact_height);
        let out = &mut given[k.frame * FEATURE_DIM..(k.frame + 1) * FEATURE_DIM];
        norm.normalize_f64_into(&raw, out);
        mask_given(out);
        frames.push(k.frame);
    }
    frames.sort_unstable();
    frames.dedup();
    EncodedKeyframes {
        canonical,
        given,
        frames,
    }
}

/// Canonical-space joints of one raw (de-normalized) 267 frame from its absolute
/// channels (yaw, root, ric; contract section 1): exact for a given frame.
pub fn joints_from_raw(f: &[f32]) -> [[f64; 3]; JOINTS] {
    let phi = f[0] as f64;
    let (rx, ry, rz) = (f[1] as f64, f[2] as f64, f[3] as f64);
    let mut out = [[0.0f64; 3]; JOINTS];
    out[0] = [rx, ry, rz];
    for (o, r) in out[1..]
        .iter_mut()
        .zip(f[RIC..RIC + 3 * (JOINTS - 1)].chunks_exact(3))
    {
        let p = rot_y([r[0] as f64, r[1] as f64, r[2] as f64], phi);
        *o = [p[0] + rx, p[1], p[2] + rz];
    }
    out
}

/// Values per joint (`points`: `(frame, value)` in increasing frame order, at least one)
/// at frame `t`: linear per component between consecutive points, held before the first
/// and after the last (numpy's `interp`, whose arithmetic it follows). The per-frame
/// skeleton's offsets and the self-check's interpolation of the keyframes.
pub fn interpolate_held(points: &[(f64, [[f64; 3]; JOINTS])], t: f64) -> [[f64; 3]; JOINTS] {
    let (first, last) = (&points[0], &points[points.len() - 1]);
    if t <= first.0 {
        return first.1;
    }
    if t >= last.0 {
        return last.1;
    }
    // the segment fa <= t < fb
    let i = points.iter().rposition(|(f, _)| *f <= t).unwrap_or(0);
    let ((fa, a), (fb, b)) = (&points[i], &points[i + 1]);
    if *fa == t {
        return *a;
    }
    std::array::from_fn(|j| {
        std::array::from_fn(|k| {
            let slope = (b[j][k] - a[j][k]) / (fb - fa);
            slope * (t - fa) + a[j][k]
        })
    })
}

/// Values per joint at frame `t` on a cubic Hermite spline through `points` (`(frame,
/// value)` in increasing frame order, at least one), held before the first and after the
/// last: the tangent at a point is the slope from the point before it to the one after
/// (at the first and the last, their one segment's slope), so the curve has no kink at a
/// point; with fewer than three points [`interpolate_held`]'s line. Python
/// `pmg.motion.interpolate_smooth`; the self-check's move toward the keyframes.
pub fn interpolate_smooth(points: &[(f64, [[f64; 3]; JOINTS])], t: f64) -> [[f64; 3]; JOINTS] {
    let n = points.len();
    if n < 3 {
        return interpolate_held(points, t);
    }
    let (first, last) = (&points[0], &points[n - 1]);
    if t <= first.0 {
        return first.1;
    }
    if t >= last.0 {
        return last.1;
    }
    // the segment fa <= t < fb
    let i = points.iter().rposition(|(f, _)| *f <= t).unwrap_or(0);
    let tangent = |k: usize, j: usize, c: usize| {
        let (lo, hi) = (&points[k.saturating_sub(1)], &points[(k + 1).min(n - 1)]);
        (hi.1[j][c] - lo.1[j][c]) / (hi.0 - lo.0)
    };
    let ((fa, a), (fb, b)) = (&points[i], &points[i + 1]);
    let h = fb - fa;
    let u = (t - fa) / h;
    let (h00, h10) = (
        (1.0 + 2.0 * u) * (1.0 - u) * (1.0 - u),
        u * (1.0 - u) * (1.0 - u),
    );
    let (h01, h11) = (u * u * (3.0 - 2.0 * u), u * u * (u - 1.0));
    std::array::from_fn(|j| {
        std::array::from_fn(|c| {
            h00 * a[j][c]
                + h10 * h * tangent(i, j, c)
                + h01 * b[j][c]
                + h11 * h * tangent(i + 1, j, c)
        })
    })
}

/// Largest joint distance (metres) between two poses.
pub fn max_joint_error(a: &Pose, b: &Pose) -> f32 {
    a.iter()
        .zip(b.iter())
        .map(|(p, q)| {
            let d = [
                (p[0] - q[0]) as f64,
                (p[1] - q[1]) as f64,
                (p[2] - q[2]) as f64,
            ];
            (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
        })
        .fold(0.0f64, f64::max) as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interpolate_smooth_passes_through_its_points_and_follows_a_parabola() {
        // x = t^2 / 10 on evenly spaced frames: the central slopes are the parabola's own,
        // so the inner segments reproduce it exactly (a line would miss it by up to 2.5)
        let value = |t: f64| -> [[f64; 3]; JOINTS] {
            std::array::from_fn(|j| [t * t / 10.0, j as f64, -t])
        };
        let points: Vec<(f64, [[f64; 3]; JOINTS])> = [0.0, 10.0, 20.0, 30.0]
            .iter()
            .map(|&f| (f, value(f)))
            .collect();
        for t in 10..=20 {
            let got = interpolate_smooth(&points, t as f64);
            let want = value(t as f64);
            for j in 0..JOINTS {
                for c in 0..3 {
                    assert!((got[j][c] - want[j][c]).abs() < 1e-12, "t {t}: {got:?}");
                }
            }
        }
        for (f, v) in &points {
            assert_eq!(interpolate_smooth(&points, *f), *v);
        }
        assert_eq!(interpolate_smooth(&points, -3.0), points[0].1);
        assert_eq!(interpolate_smooth(&points, 31.0), points[3].1);
        // two points: the line
        let two = &points[1..3];
        for t in [12.0, 15.5, 19.0] {
            let (a, b) = (interpolate_smooth(two, t), interpolate_held(two, t));
            for j in 0..JOINTS {
                for c in 0..3 {
                    assert!((a[j][c] - b[j][c]).abs() < 1e-12);
                }
            }
        }
    }

    fn test_pose(yaw: f64, at: [f64; 3]) -> Pose {
        // a T-ish pose facing +Z in its own frame, then rotated by yaw and moved to `at`
        let mut local = [[0.0f64; 3]; JOINTS];
        for (j, p) in local.iter_mut().enumerate() {
            let jf = j as f64;
            *p = [
                0.03 * (jf - 10.0),
                0.9 + 0.02 * jf.sin(),
                0.05 * (jf * 0.7).cos(),
            ];
        }
        local[0] = [0.0, 0.95, 0.0];
        local[1] = [0.1, 0.9, 0.0]; // L hip (+X is the body's left when facing +Z)
        local[2] = [-0.1, 0.9, 0.0];
        local[16] = [0.18, 1.4, 0.0];
        local[17] = [-0.18, 1.4, 0.0];
        local[7] = [0.1, 0.08, 0.0];
        local[10] = [0.1, 0.02, 0.1];
        local[8] = [-0.1, 0.3, 0.0];
        local[11] = [-0.1, 0.2, 0.1];
        let mut out = [[0.0f32; 3]; JOINTS];
        for (o, p) in out.iter_mut().zip(local.iter()) {
            let r = rot_y(*p, yaw);
            *o = [(r[0] + at[0]) as f32, r[1] as f32, (r[2] + at[2]) as f32];
        }
        out
    }

    fn unit_norm() -> Normalizer {
        Normalizer::new(vec![0.0; FEATURE_DIM], vec![1.0; FEATURE_DIM])
    }

    #[test]
    fn given_dims_are_the_contract_list() {
        assert_eq!(GIVEN_DIMS.len(), 71);
        assert_eq!(&GIVEN_DIMS[..4], &[0, 1, 2, 3]);
        assert_eq!(GIVEN_DIMS[4], 8);
        assert_eq!(GIVEN_DIMS[66], 70);
        assert_eq!(&GIVEN_DIMS[67..], &[263, 264, 265, 266]);
        assert_eq!(GIVEN_MASK.iter().filter(|m| **m).count(), 71);
    }

    #[test]
    fn facing_yaw_of_a_pose_facing_plus_z_is_zero() {
        let p = pose_f64(&test_pose(0.0, [0.0; 3]));
        assert!(facing_yaw(&p).abs() < 1e-12);
        for yaw in [0.3, -1.2, 2.9, -3.0] {
            let p = pose_f64(&test_pose(yaw, [1.0, 0.0, -2.0]));
            let got = facing_yaw(&p);
            let d = (got - yaw + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI)
                - std::f64::consts::PI;
            assert!(d.abs() < 1e-6, "yaw {yaw}: got {got}");
        }
    }

    #[test]
    fn canonical_round_trip_and_first_keyframe_at_origin_facing_z() {
        let kf = vec![
            Keyframe {
                frame: 30,
                joints: test_pose(-0.4, [3.0, 0.0, 1.0]),
            },
            Keyframe {
                frame: 5,
                joints: test_pose(1.1, [-2.0, 0.0, 4.0]),
            },
        ];
        let c = Canonical::from_keyframes(&kf);
        assert!((c.yaw - 1.1).abs() < 1e-6);
        let p = [0.3, 1.2, -0.7];
        let q = c.to_world(c.to_canonical(p));
        for i in 0..3 {
            assert!((p[i] - q[i]).abs() < 1e-12);
        }
        let enc = encode_keyframes(&kf, 40, &unit_norm(), &[0.12, 0.05, 0.12, 0.05]);
        assert_eq!(enc.frames, vec![5, 30]);
        let f5 = &enc.given[5 * FEATURE_DIM..6 * FEATURE_DIM];
        assert!(
            f5[0].abs() < 1e-6,
            "earliest keyframe faces +Z: yaw {}",
            f5[0]
        );
        assert!(
            f5[1].abs() < 1e-6 && f5[3].abs() < 1e-6,
            "root at the XZ origin"
        );
        assert!((f5[2] - 0.95).abs() < 1e-6, "root height kept");
        // not-given dims are zero, other frames are zero
        assert_eq!(f5[4..8], [0.0; 4]);
        assert!(f5[71..263].iter().all(|v| *v == 0.0));
        assert!(enc.given[..5 * FEATURE_DIM].iter().all(|v| *v == 0.0));
        // contacts: L ankle 0.08 < 0.12, L toe 0.02 < 0.05, R ankle 0.3, R toe 0.2
        assert_eq!(&f5[263..267], &[1.0, 1.0, 0.0, 0.0]);
    }

    #[test]
    fn inverse_swaps_the_two_directions() {
        let c = Canonical {
            yaw: 0.7,
            shift_x: -1.5,
            shift_z: 2.25,
        };
        let inv = c.inverse();
        for p in [[0.3, 1.2, -0.7], [4.0, 0.0, 1.0], [-2.0, 0.5, -3.0]] {
            let (a, b) = (c.to_canonical(p), inv.to_world(p));
            let (x, y) = (c.to_world(p), inv.to_canonical(p));
            for i in 0..3 {
                assert!((a[i] - b[i]).abs() < 1e-12, "{a:?} vs {b:?}");
                assert!((x[i] - y[i]).abs() < 1e-12, "{x:?} vs {y:?}");
            }
        }
    }

    #[test]
    fn text_only_placement_puts_frame_0_at_the_origin_facing_z() {
        let first = pose_f64(&test_pose(-2.3, [1.7, 0.0, 2.04]));
        let place = Canonical::IDENTITY.placement(false, &first);
        let moved: [[f64; 3]; JOINTS] = std::array::from_fn(|j| place.to_world(first[j]));
        assert!(
            moved[0][0].abs() < 1e-12 && moved[0][2].abs() < 1e-12,
            "root {:?}",
            moved[0]
        );
        assert!((moved[0][1] - first[0][1]).abs() < 1e-12, "height kept");
        assert!(facing_yaw(&moved).abs() < 1e-9, "faces +Z");
        // with keyframes, the keyframes' transform is kept as it is
        let c = Canonical {
            yaw: 0.3,
            shift_x: 1.0,
            shift_z: -1.0,
        };
        assert_eq!(c.placement(true, &first), c);
    }

    #[test]
    fn encoded_keyframes_decode_to_the_given_joints() {
        let kf = vec![
            Keyframe {
                frame: 2,
                joints: test_pose(0.7, [1.5, 0.0, -0.5]),
            },
            Keyframe {
                frame: 9,
                joints: test_pose(-2.5, [0.2, 0.0, 2.0]),
            },
        ];
        let norm = Normalizer::new(
            (0..FEATURE_DIM).map(|i| 0.01 * i as f32).collect(),
            (0..FEATURE_DIM).map(|i| 0.5 + 0.01 * i as f32).collect(),
        );
        let enc = encode_keyframes(&kf, 12, &norm, &[0.12, 0.05, 0.12, 0.05]);
        for k in &kf {
            let mut f = enc.given[k.frame * FEATURE_DIM..(k.frame + 1) * FEATURE_DIM].to_vec();
            norm.denormalize(&mut f);
            let c = joints_from_raw(&f);
            let pose: Pose = std::array::from_fn(|j| {
                let w = enc.canonical.to_world(c[j]);
                [w[0] as f32, w[1] as f32, w[2] as f32]
            });
            assert!(
                max_joint_error(&pose, &k.joints) < 1e-5,
                "frame {}",
                k.frame
            );
        }
    }

    #[test]
    fn joints_from_raw_follows_the_contract_rotation() {
        let mut f = [0.0f32; FEATURE_DIM];
        f[0] = std::f32::consts::FRAC_PI_2; // R_y(pi/2): (x,y,z) -> (-z, y, x)
        f[1] = 1.0;
        f[2] = 0.9;
        f[3] = 2.0;
        f[RIC] = 0.0;
        f[RIC + 1] = 1.0;
        f[RIC + 2] = 1.0; // joint 1: ric (0,1,1) -> (-1,1,0) + root xz
        let j = joints_from_raw(&f);
        assert!((j[0][0] - 1.0).abs() < 1e-6 && (j[0][1] - 0.9).abs() < 1e-6);
        assert!((j[1][0] - 0.0).abs() < 1e-6, "{:?}", j[1]);
        assert!((j[1][1] - 1.0).abs() < 1e-6);
        assert!((j[1][2] - 2.0).abs() < 1e-6);
    }
}
