//! Output decoding (docs/contract.md section 7, step 1; the Python reference is
//! `models/pmg/decode.py`): where each generated frame's root is, and its joints.
//!
//! The model's absolute root channels (dims 0..4: yaw, root x, y, z) exist so that
//! given frames can say where they are; they are the worst-learned part of the output
//! and jitter from frame to frame. The paper discards them at test time (section IV-A)
//! and so does this module:
//!
//! - yaw and root XZ are integrated from the HumanML3D root angular velocity (dim 4)
//!   and root linear velocity in the facing frame (dims 5..7), as HumanML3D does;
//! - between two consecutive given frames the path is integrated forward from the
//!   first and its mismatch at the second is spread linearly over the span (yaw first,
//!   the shortest way round, then XZ with the corrected yaw, eased by [`ease`] at a
//!   given frame of a consecutive pair), so the motion leaves one
//!   given frame and arrives at the next exactly; before the first given frame it is
//!   integrated backwards from it, after the last forwards;
//! - the steps between two given frames are scaled by the travel ratio
//!   ([`travel_ratio`]: the given frames' displacement projected on the model's, as a
//!   share of it, in [0, 1])
//!   before the mismatch is spread, and beyond the first (last) given frame the steps
//!   and the turn by the ratio of the first (last) span with a generated frame inside,
//!   lowered where the model's mean step there is longer than that span's pace
//!   ([`beyond_ratio`]: its keyframe displacement per frame), and to nothing where
//!   that pace is a body shifting its weight rather than travelling ([`travelling`]).
//!   On motion it does not know the model walks where the keyframes stand (the
//!   figures are in `pmg.decode`'s docstring);
//! - the XZ velocity and height channels jitter from frame to frame as the poses do:
//!   both go through the poses' Gaussian ([`smooth::gaussian`]) before anything else
//!   uses them (the figures are in `pmg.decode`'s docstring);
//! - root height is the HumanML3D root-height channel (dim 7), shifted to meet the
//!   given frames: linear between two, held beyond the first and the last (the mismatch
//!   is mostly the user's character against the reference skeleton: a taller one keeps
//!   its feet on the floor only if the shift stays);
//! - the root's change of pace at each keyframe is spread over up to `KINK_REACH`
//!   frames on either side ([`ease_kinks`]), the keyframe still met;
//! - with no given frame, frame 0 is at the XZ origin with yaw 0;
//! - the root-relative pose (ric) of generated frames is smoothed over time
//!   ([`smooth`]: the channels jitter from frame to frame), then moved by each given
//!   frame's mismatch (its pose minus the mean of its two generated neighbours', or
//!   minus its one neighbour's), easing between two given frames and fading out over
//!   `POSE_FADE_OUT` frames beyond the ends, so that the motion runs through each
//!   keyframe with the model's velocity instead of jumping to it or stopping on it.
//!
//! A given frame's velocity and height dims are not part of what it carries, so it
//! uses those of its nearest generated neighbour (the next frame first). Two
//! consecutive given frames (a timeline window's context, or a user's) do say how the
//! motion moves: the generated frames next to them take that velocity over, for the
//! root (`carry_velocity`, fading out over `FADE` frames, and [`ease`]) and the pose
//! (`anchored_ric`). `known`
//! restricts decoding to the frames obtained so far (a stage event): each maximal run
//! of known frames is decoded on its own. Everything runs in f64 on the de-normalized
//! f32 features.

use crate::motion::{self, rot_y, FEATURE_DIM, JOINTS};
use crate::smooth;

/// Joint positions of one frame, f64.
pub type Joints = [[f64; 3]; JOINTS];

/// Dim of the HumanML3D root angular velocity (half the yaw change per frame).
pub const ROOT_ROT_VEL: usize = 4;
/// First of the two dims of the root XZ velocity in the facing frame (m/frame).
pub const ROOT_LIN_VEL: usize = 5;
/// Dim of the HumanML3D root height.
pub const ROOT_HEIGHT: usize = 7;
/// First dim of ric (joints 1..21, 3 each).
const RIC: usize = 8;
/// Frames over which a given pair's velocity fades out (0.5 s at 20 fps).
pub const FADE: usize = 10;
/// Frames on each side of a keyframe over which the root's change of pace there is
/// spread ([`ease_kinks`]; 0.5 s at 20 fps).
pub const KINK_REACH: usize = 10;
/// Frames over which a keyframe's pose mismatch fades out beyond the first and the last
/// given frame (1 s at 20 fps); between two given frames it is spread over the span.
pub const POSE_FADE_OUT: usize = 20;
/// The features' frame rate (HumanML3D's 20 fps).
const FPS: f64 = 20.0;
/// Keyframe paces (m/s) of the span next to the first (last) given frame: at or below
/// `STILL_PACE` the keyframes show a body that shifts its weight or steps about, not one
/// that travels, and beyond them the root stays where they leave it; from `WALK_PACE` (a
/// slow walk) on the model's travel is kept; linear in between ([`travelling`]).
pub const STILL_PACE: f64 = 0.2;
pub const WALK_PACE: f64 = 0.5;

/// Root-relative poses (ric, joints 1..21) of one frame, f64.
pub type Ric = [[f64; 3]; JOINTS - 1];

/// Frame t's ric, as the features carry it.
pub fn ric_of(raw: &[f32], t: usize) -> Ric {
    std::array::from_fn(|j| std::array::from_fn(|c| at(raw, t, RIC + 3 * j + c)))
}

/// A given frame a's nearest generated neighbour in one run's mask: a+1, else a-1
/// (`pmg.decode.neighbour`).
pub fn neighbour(given: &[bool], a: usize) -> Option<usize> {
    if a + 1 < given.len() && !given[a + 1] {
        Some(a + 1)
    } else if a > 0 && !given[a - 1] {
        Some(a - 1)
    } else {
        None
    }
}

/// The smoothstep `u^2 (3 - 2u)` of u clipped to [0, 1].
fn smoothstep(u: f64) -> f64 {
    let u = u.clamp(0.0, 1.0);
    u * u * (3.0 - 2.0 * u)
}

/// The ric of every frame with each run's generated frames smoothed ([`smooth`]), then
/// moved by its given frames' mismatches (`pmg.decode.anchor_poses`): a given frame's
/// pose minus the mean of its two generated neighbours' (both move alike, so the motion
/// passes through it with the model's velocity), or minus its one neighbour's; weight
/// `1 - smoothstep(|t - a| / L)`, `L` = the distance to the next / previous given
/// frame, `POSE_FADE_OUT` beyond the last / first (flat at a: no kink there).
fn anchored_ric(raw: &[f32], given: &[bool], known: &[bool]) -> Vec<Ric> {
    let mut ric: Vec<Ric> = (0..given.len()).map(|t| ric_of(raw, t)).collect();
    for (lo, hi) in runs(known) {
        smooth::smooth_poses(&mut ric[lo..hi], &given[lo..hi]);
        let anchors: Vec<usize> = (lo..hi).filter(|&t| given[t]).collect();
        let generated = |t: usize| (lo..hi).contains(&t) && !given[t];
        let err: Vec<Ric> = anchors
            .iter()
            .map(|&a| {
                if a > 0 && generated(a - 1) && generated(a + 1) {
                    let (l, r) = (&ric[a - 1], &ric[a + 1]);
                    return std::array::from_fn(|j| {
                        std::array::from_fn(|c| ric[a][j][c] - 0.5 * (l[j][c] + r[j][c]))
                    });
                }
                let Some(nb) = neighbour(&given[lo..hi], a - lo).map(|nb| nb + lo) else {
                    return [[0.0; 3]; JOINTS - 1];
                };
                // a given frame on a's other side gives the motion's velocity: the
                // neighbour should continue it, not stop at a's pose
                let other = (2 * a)
                    .checked_sub(nb)
                    .filter(|&o| o < hi && o >= lo && given[o]);
                std::array::from_fn(|j| {
                    std::array::from_fn(|c| {
                        let carry = other.map_or(0.0, |o| ric[a][j][c] - ric[o][j][c]);
                        ric[a][j][c] + carry - ric[nb][j][c]
                    })
                })
            })
            .collect();
        for t in (lo..hi).filter(|&t| !given[t]) {
            let mut corr = [[0.0f64; 3]; JOINTS - 1];
            for (i, &a) in anchors.iter().enumerate() {
                // to the next / previous anchor, POSE_FADE_OUT beyond the ends
                let after = anchors.get(i + 1).map_or(POSE_FADE_OUT, |&b| b - a);
                let before = if i > 0 {
                    a - anchors[i - 1]
                } else {
                    POSE_FADE_OUT
                };
                let u = if t >= a {
                    (t - a) as f64 / after as f64
                } else {
                    (a - t) as f64 / before as f64
                };
                let w = 1.0 - smoothstep(u);
                for (cj, ej) in corr.iter_mut().zip(&err[i]) {
                    for (c, e) in cj.iter_mut().zip(ej) {
                        *c += w * e;
                    }
                }
            }
            for (rj, cj) in ric[t].iter_mut().zip(&corr) {
                for (r, c) in rj.iter_mut().zip(cj) {
                    *r += c;
                }
            }
        }
    }
    ric
}

/// `a` wrapped into `[-pi, pi)` (floored modulo, as Python's `%`).
pub fn wrap(a: f64) -> f64 {
    use std::f64::consts::PI;
    (a + PI).rem_euclid(2.0 * PI) - PI
}

/// Maximal runs `[start, end)` of true in `mask`.
pub fn runs(mask: &[bool]) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut start = None;
    for (i, &m) in mask.iter().chain(std::iter::once(&false)).enumerate() {
        match (m, start) {
            (true, None) => start = Some(i),
            (false, Some(s)) => {
                out.push((s, i));
                start = None;
            }
            _ => {}
        }
    }
    out
}

/// How much of the model's travel between two given frames the given frames confirm:
/// the projection of their XZ displacement on the model's integrated one, as a share of
/// the model's (`k . m / |m|^2`), clipped to [0, 1] (`pmg.decode.travel_ratio`). On
/// motion the model does not know it walks where the keyframes stand, or the wrong way;
/// scaled by this, its steps keep their shape and lose the part of the distance the
/// keyframes do not show (all of it across or against their displacement). A model that
/// does not move (`|m|` below 1 micrometre) keeps its steps.
pub fn travel_ratio(keyed: [f64; 2], model: [f64; 2]) -> f64 {
    let mm = model[0] * model[0] + model[1] * model[1];
    if mm < 1e-12 {
        return 1.0;
    }
    ((keyed[0] * model[0] + keyed[1] * model[1]) / mm).clamp(0.0, 1.0)
}

/// How much the keyframes next to the first (last) given frame travel, in [0, 1]
/// (`pmg.decode.travelling`): 0 at a pace (m/frame) of `STILL_PACE` m/s or less, 1 from
/// `WALK_PACE` m/s, linear between.
pub fn travelling(pace: f64) -> f64 {
    ((pace * FPS - STILL_PACE) / (WALK_PACE - STILL_PACE)).clamp(0.0, 1.0)
}

/// The scale of the turn and the steps before the first (after the last) given frame
/// (`pmg.decode.beyond_ratio`): the nearest span's travel ratio `r`, lowered to
/// `pace / s` when that is smaller, where `pace` is the span's keyframe displacement per
/// frame and `s` the mean length of the model's steps `v` there, and times
/// [`travelling`]`(pace)`. Past the keyframes the model goes back to its training walks'
/// pace; the keyframes say how fast this motion moves, and whether it travels at all.
/// No steps, or steps under 1 nanometre: `r travelling(pace)`.
pub fn beyond_ratio(r: f64, pace: f64, v: &[[f64; 2]]) -> f64 {
    let s = if v.is_empty() {
        0.0
    } else {
        v.iter().map(|d| d[0].hypot(d[1])).sum::<f64>() / v.len() as f64
    };
    if s < 1e-9 {
        return r * travelling(pace);
    }
    r.min(pace / s) * travelling(pace)
}

/// The share `f(u)` of a span's XZ mismatch added at `u = (t - a) / (b - a)`: linear,
/// except that it leaves a given frame that ends a consecutive given pair (`paired.0`)
/// and arrives at one that starts one (`paired.1`) with zero slope, so the motion keeps
/// the pair's velocity there (`pmg.decode.ease`).
pub fn ease(u: f64, paired: (bool, bool)) -> f64 {
    match paired {
        (false, false) => u,
        (true, false) => u * u,
        (false, true) => u * (2.0 - u),
        (true, true) => u * u * (3.0 - 2.0 * u),
    }
}

/// `(vx, 0, vz) @ R_y(phi)`, XZ only.
#[inline]
fn step(v: [f64; 2], phi: f64) -> [f64; 2] {
    let (s, c) = phi.sin_cos();
    [v[0] * c - v[1] * s, v[0] * s + v[1] * c]
}

#[inline]
fn at(raw: &[f32], t: usize, d: usize) -> f64 {
    raw[t * FEATURE_DIM + d] as f64
}

/// The decoded root of every frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Root {
    /// Yaw per frame (0 outside `known`).
    pub phi: Vec<f64>,
    /// Root position per frame: XZ integrated, Y the model's height plus `shift`
    /// (0 outside `known`).
    pub root: Vec<[f64; 3]>,
    /// Height shift per frame (0 outside `known`).
    pub shift: Vec<f64>,
}

/// The HumanML3D root channels (yaw rate w, XZ velocity v, height h) of every frame (v
/// and h smoothed over the generated frames of `[lo, hi)`), a given frame in the run
/// taking those of its nearest generated neighbour inside it (next first); with none,
/// w = v = 0 and its own root height.
fn root_channels(
    raw: &[f32],
    given: &[bool],
    lo: usize,
    hi: usize,
) -> (Vec<f64>, Vec<[f64; 2]>, Vec<f64>) {
    let n = given.len();
    let mut w: Vec<f64> = (0..n).map(|t| at(raw, t, ROOT_ROT_VEL)).collect();
    let mut v: Vec<[f64; 2]> = (0..n)
        .map(|t| [at(raw, t, ROOT_LIN_VEL), at(raw, t, ROOT_LIN_VEL + 1)])
        .collect();
    let mut h: Vec<f64> = (0..n).map(|t| at(raw, t, ROOT_HEIGHT)).collect();
    // the velocity and height channels jitter from frame to frame, as the poses do (most
    // of the root's acceleration): the poses' Gaussian over the generated frames (a
    // given frame's dims 4..8 are only the mean)
    let generated: Vec<bool> = given[lo..hi].iter().map(|&g| !g).collect();
    for c in 0..2 {
        let vc: Vec<f64> = v[lo..hi].iter().map(|q| q[c]).collect();
        for (q, s) in v[lo..hi].iter_mut().zip(smooth::gaussian(&vc, &generated)) {
            q[c] = s;
        }
    }
    let hs = smooth::gaussian(&h[lo..hi], &generated);
    h[lo..hi].copy_from_slice(&hs);
    for t in lo..hi {
        if !given[t] {
            continue;
        }
        let next = (t + 1 < hi && !given[t + 1]).then_some(t + 1);
        let prev = (t > lo && !given[t - 1]).then(|| t - 1);
        match next.or(prev) {
            None => {
                w[t] = 0.0;
                v[t] = [0.0, 0.0];
                h[t] = at(raw, t, 2);
            }
            Some(s) => {
                w[t] = w[s];
                v[t] = v[s];
                h[t] = h[s];
            }
        }
    }
    carry_velocity(raw, given, lo, hi, &mut v);
    (w, v, h)
}

/// Two consecutive given frames say how the root moves (a timeline window's context
/// does): the generated frames next to them take that over. For a given frame a with a
/// given frame on one side and a generated one on the other, the pair's XZ velocity
/// (in the channels' convention) minus the channel of the first generated step is added
/// to the generated steps going away from a, fading linearly over `FADE` steps (weight
/// `1 - k / FADE` for the k-th step); `pmg.decode.carry_velocity`. The yaw rate is not
/// carried: a given frame's yaw is its own pose's facing, which moves with the pose.
fn carry_velocity(raw: &[f32], given: &[bool], lo: usize, hi: usize, v: &mut [[f64; 2]]) {
    let inside = |t: isize| t >= lo as isize && t < hi as isize;
    for a in (lo..hi).filter(|&a| given[a]) {
        for side in [1isize, -1] {
            let (nb, other) = (a as isize + side, a as isize - side);
            if !(inside(nb) && !given[nb as usize] && inside(other) && given[other as usize]) {
                continue;
            }
            // the pair's step, from the earlier frame p to the later q (index p)
            let (p, q) = (a.min(other as usize), a.max(other as usize));
            let d = [at(raw, q, 1) - at(raw, p, 1), at(raw, q, 3) - at(raw, p, 3)];
            let (s, c) = at(raw, q, 0).sin_cos();
            let pair_v = [d[0] * c + d[1] * s, -d[0] * s + d[1] * c]; // `step` inverted
            let first = if side == 1 { a } else { a - 1 };
            let dv = [pair_v[0] - v[first][0], pair_v[1] - v[first][1]];
            for k in 0..FADE {
                let t = first as isize + side * k as isize;
                if !inside(t) || (given[t as usize] && (side == -1 || k > 0)) {
                    break;
                }
                let (t, f) = (t as usize, 1.0 - k as f64 / FADE as f64);
                v[t][0] += dv[0] * f;
                v[t][1] += dv[1] * f;
            }
        }
    }
}

/// The root's XZ path of one run with its change of pace at each given frame a that
/// has generated frames on both sides spread over the R frames on either side
/// (`pmg.decode.ease_kinks`): R = [`KINK_REACH`] or fewer, short of the given frames next
/// to a; with `dv = xz[a+1] - 2 xz[a] + xz[a-1]` (from the path before any is spread),
/// frames a - d and a + d (d = 1..=R) move by `-dv/2 d (1 - smoothstep((d - 1) / R))`.
/// The path still meets every keyframe; each span scales the model's steps and spreads
/// its own mismatch, so the pace changed in one frame at every keyframe.
pub fn ease_kinks(xz: &mut [[f64; 2]], given: &[bool]) {
    let n = xz.len();
    let path = xz.to_vec();
    let anchors: Vec<usize> = (0..n).filter(|&t| given[t]).collect();
    for (i, &a) in anchors.iter().enumerate() {
        if a == 0 || a == n - 1 || given[a - 1] || given[a + 1] {
            continue;
        }
        let before = if i > 0 { a - anchors[i - 1] } else { a + 1 };
        let after = anchors.get(i + 1).map_or(n, |&b| b) - a;
        let reach = before.min(after).min(KINK_REACH + 1) - 1;
        let dv: [f64; 2] =
            std::array::from_fn(|c| path[a + 1][c] - 2.0 * path[a][c] + path[a - 1][c]);
        for d in 1..=reach {
            let k = -0.5 * d as f64 * (1.0 - smoothstep((d - 1) as f64 / reach as f64));
            for t in [a - d, a + d] {
                for c in 0..2 {
                    xz[t][c] += k * dv[c];
                }
            }
        }
    }
}

/// The decoded root of raw (de-normalized) canonical features `[n * 267]`. `given`:
/// the given frames (their dims 0..4 are exact); `known`: the frames to decode (every
/// given frame must be known).
pub fn decode_root(raw: &[f32], given: &[bool], known: &[bool]) -> Root {
    let n = given.len();
    assert_eq!(raw.len(), n * FEATURE_DIM, "raw features are [n * 267]");
    assert_eq!(known.len(), n);
    debug_assert!(
        given.iter().zip(known).all(|(g, k)| !g || *k),
        "every given frame must be known"
    );
    let mut phi = vec![0.0f64; n];
    let mut xz = vec![[0.0f64; 2]; n];
    let mut shift = vec![0.0f64; n];
    let mut height = vec![0.0f64; n];
    // one step from t - 1 to t, turn and steps scaled by r (the travel ratio, or 1)
    let forward =
        |phi: &mut [f64], xz: &mut [[f64; 2]], w: &[f64], v: &[[f64; 2]], t: usize, r: f64| {
            phi[t] = phi[t - 1] + r * 2.0 * w[t - 1];
            let d = step(v[t - 1], phi[t]);
            xz[t] = [xz[t - 1][0] + r * d[0], xz[t - 1][1] + r * d[1]];
        };
    for (lo, hi) in runs(known) {
        let (w, v, h) = root_channels(raw, given, lo, hi);
        height[lo..hi].copy_from_slice(&h[lo..hi]);
        let anchors: Vec<usize> = (lo..hi).filter(|&t| given[t]).collect();
        let (Some(&a0), Some(&last)) = (anchors.first(), anchors.last()) else {
            // text only: start at the origin, yaw 0
            phi[lo] = 0.0;
            xz[lo] = [0.0, 0.0];
            for t in lo + 1..hi {
                forward(&mut phi, &mut xz, &w, &v, t, 1.0);
            }
            continue;
        };
        phi[a0] = at(raw, a0, 0);
        xz[a0] = [at(raw, a0, 1), at(raw, a0, 3)];
        // each span with a generated frame inside: its travel ratio and its pace
        let mut ratios = Vec::new();
        let mut paces = Vec::new();
        for pair in anchors.windows(2) {
            let (a, b) = (pair[0], pair[1]);
            let span = (b - a) as f64;
            // yaw: integrate, then spread the mismatch (shortest way round) over a..b
            for t in a + 1..=b {
                phi[t] = phi[t - 1] + 2.0 * w[t - 1];
            }
            let e = wrap(at(raw, b, 0) - phi[b]);
            for (i, p) in phi[a + 1..=b].iter_mut().enumerate() {
                *p += e * (i + 1) as f64 / span;
            }
            // position, with the corrected yaw: integrate, scale the steps by the
            // travel ratio (the path from a shrinks by r), spread the rest of the mismatch
            for t in a + 1..=b {
                let d = step(v[t - 1], phi[t]);
                xz[t] = [xz[t - 1][0] + d[0], xz[t - 1][1] + d[1]];
            }
            let keyed = [at(raw, b, 1) - at(raw, a, 1), at(raw, b, 3) - at(raw, a, 3)];
            let r = travel_ratio(keyed, [xz[b][0] - xz[a][0], xz[b][1] - xz[a][1]]);
            let from = xz[a];
            for p in &mut xz[a + 1..=b] {
                *p = [
                    from[0] + r * (p[0] - from[0]),
                    from[1] + r * (p[1] - from[1]),
                ];
            }
            let err = [at(raw, b, 1) - xz[b][0], at(raw, b, 3) - xz[b][1]];
            let paired = (a > lo && given[a - 1], b + 1 < hi && given[b + 1]);
            for (i, p) in xz[a + 1..=b].iter_mut().enumerate() {
                let f = ease((i + 1) as f64 / span, paired);
                p[0] += err[0] * f;
                p[1] += err[1] * f;
            }
            if b - a >= 2 {
                ratios.push(r);
                paces.push(keyed[0].hypot(keyed[1]) / span);
            }
        }
        // beyond the given frames the nearest span's ratio scales the travel and the turn,
        // lowered so that the model's mean step there is no longer than that span's pace
        let (r0, r1) = match (ratios.first(), ratios.last()) {
            (Some(&r0), Some(&r1)) => (
                beyond_ratio(r0, paces[0], &v[lo..a0]),
                beyond_ratio(r1, paces[paces.len() - 1], &v[last..hi - 1]),
            ),
            _ => (1.0, 1.0),
        };
        for t in (lo..a0).rev() {
            // backwards from the first given frame
            phi[t] = phi[t + 1] - r0 * 2.0 * w[t];
            let d = step(v[t], phi[t + 1]);
            xz[t] = [xz[t + 1][0] - r0 * d[0], xz[t + 1][1] - r0 * d[1]];
        }
        for t in last + 1..hi {
            // forwards from the last given frame
            forward(&mut phi, &mut xz, &w, &v, t, r1);
        }
        // height: the model's channel, shifted to meet the given frames
        let d = |a: usize| at(raw, a, 2) - h[a];
        let (d0, dl) = (d(a0), d(last));
        for (t, s) in shift.iter_mut().enumerate().take(hi).skip(lo) {
            if t <= a0 {
                *s = d0;
            } else if t >= last {
                *s = dl;
            }
        }
        for pair in anchors.windows(2) {
            let (a, b) = (pair[0], pair[1]);
            let (da, db) = (d(a), d(b));
            for (t, s) in shift.iter_mut().enumerate().take(b).skip(a + 1) {
                *s = da + (db - da) * (t - a) as f64 / (b - a) as f64;
            }
        }
    }
    let root = (0..n)
        .map(|t| {
            if known[t] {
                [xz[t][0], height[t] + shift[t], xz[t][1]]
            } else {
                [0.0; 3]
            }
        })
        .collect();
    for t in 0..n {
        if !known[t] {
            phi[t] = 0.0;
            shift[t] = 0.0;
        }
    }
    Root { phi, root, shift }
}

/// Canonical joints of every frame of raw features `[n * 267]`: joint 0 the decoded
/// root; joint j >= 1 `ric_j @ R_y(phi) + (root.x, shift, root.z)` (ric's y is an
/// absolute height). Given frames come back exactly as they were given (their own yaw,
/// root and ric); frames outside `known` are 0.
pub fn decode_joints(raw: &[f32], given: &[bool], known: &[bool]) -> Vec<Joints> {
    let mut r = decode_root(raw, given, known);
    for (lo, hi) in runs(known) {
        let mut xz: Vec<[f64; 2]> = r.root[lo..hi].iter().map(|p| [p[0], p[2]]).collect();
        ease_kinks(&mut xz, &given[lo..hi]);
        for (p, q) in r.root[lo..hi].iter_mut().zip(&xz) {
            (p[0], p[2]) = (q[0], q[1]);
        }
    }
    let ric = anchored_ric(raw, given, known);
    (0..given.len())
        .map(|t| {
            if !known[t] {
                return [[0.0; 3]; JOINTS];
            }
            if given[t] {
                return motion::joints_from_raw(&raw[t * FEATURE_DIM..(t + 1) * FEATURE_DIM]);
            }
            let (phi, root, shift) = (r.phi[t], r.root[t], r.shift[t]);
            let mut out = [[0.0; 3]; JOINTS];
            out[0] = root;
            for (o, q) in out.iter_mut().skip(1).zip(&ric[t]) {
                let p = rot_y(*q, phi);
                *o = [p[0] + root[0], p[1] + shift, p[2] + root[2]];
            }
            out
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frames(n: usize) -> Vec<f32> {
        vec![0.0; n * FEATURE_DIM]
    }

    fn set(raw: &mut [f32], t: usize, d: usize, v: f64) {
        raw[t * FEATURE_DIM + d] = v as f32;
    }

    #[test]
    fn runs_of_a_mask() {
        assert_eq!(runs(&[]), vec![]);
        assert_eq!(runs(&[true, true, false, true]), vec![(0, 2), (3, 4)]);
        assert_eq!(runs(&[false, true, true, true]), vec![(1, 4)]);
    }

    #[test]
    fn wrap_is_the_floored_modulo() {
        use std::f64::consts::PI;
        assert!((wrap(3.0 * PI / 2.0) + PI / 2.0).abs() < 1e-12);
        assert!((wrap(-3.0 * PI / 2.0) - PI / 2.0).abs() < 1e-12);
        assert!((wrap(0.3) - 0.3).abs() < 1e-15);
        assert!((wrap(PI) + PI).abs() < 1e-12, "pi maps to -pi");
    }

    #[test]
    fn the_root_changes_pace_through_a_keyframe_over_half_a_second() {
        // 5 cm per frame along X up to the keyframe at 20, then 3 cm, and 1 cm sideways
        let n = 50;
        let path: Vec<[f64; 2]> = (0..n)
            .map(|t| {
                let t = t as f64;
                let x = if t <= 20.0 {
                    0.05 * t
                } else {
                    1.0 + 0.03 * (t - 20.0)
                };
                [x, 0.01 * t]
            })
            .collect();
        let moved = |keys: [usize; 3]| {
            let given: Vec<bool> = (0..n).map(|t| keys.contains(&t)).collect();
            let mut xz = path.clone();
            ease_kinks(&mut xz, &given);
            for k in keys {
                assert_eq!(xz[k], path[k], "a keyframe is met");
            }
            let m: Vec<usize> = (0..n)
                .filter(|&t| (0..2).any(|c| (xz[t][c] - path[t][c]).abs() > 1e-12))
                .collect();
            (xz, m)
        };
        let (xz, m) = moved([5, 20, 45]);
        // through the keyframe at the mean pace, spread over KINK_REACH frames each side
        for (a, b) in [(20, 21), (19, 20)] {
            assert!((xz[b][0] - xz[a][0] - 0.04).abs() < 1e-12);
            assert!((xz[b][1] - xz[a][1] - 0.01).abs() < 1e-12);
        }
        assert_eq!((m[0], m[m.len() - 1]), (20 - KINK_REACH, 20 + KINK_REACH));
        for t in 1..n - 1 {
            assert!((xz[t + 1][0] - 2.0 * xz[t][0] + xz[t - 1][0]).abs() < 0.3 * 0.02);
        }
        // a keyframe nearer than KINK_REACH frames bounds the reach on both sides
        let (_, m) = moved([16, 20, 45]);
        assert_eq!((m[0], m[m.len() - 1]), (17, 23));
    }

    #[test]
    fn a_pose_moving_through_a_keyframe_keeps_its_velocity_there() {
        // every ric coordinate moves 1 cm per frame; the keyframe at 20 puts it 5 cm off
        let n = 41;
        let mut raw = frames(n);
        for t in 0..n {
            for d in RIC..RIC + 3 * (JOINTS - 1) {
                let off = if t == 20 { 0.05 } else { 0.0 };
                set(&mut raw, t, d, 0.01 * t as f64 + 0.001 * d as f64 + off);
            }
        }
        let given: Vec<bool> = (0..n).map(|t| t == 10 || t == 20 || t == 30).collect();
        let ric = anchored_ric(&raw, &given, &vec![true; n]);
        for d in 0..3 * (JOINTS - 1) {
            let (j, c) = (d / 3, d % 3);
            // into and out of the keyframe near the model's 1 cm per frame, not fast into
            // it and stopped on it (the rule before: 2.4 and -0.4 cm)
            let into = ric[20][j][c] - ric[19][j][c];
            let out = ric[21][j][c] - ric[20][j][c];
            assert!((into - 0.01).abs() < 0.002, "{j} {c}: {into}");
            assert!((out - 0.01).abs() < 0.002, "{j} {c}: {out}");
            assert_eq!(ric[20][j][c], at(&raw, 20, RIC + d), "a keyframe stays");
        }
    }

    #[test]
    fn constant_velocity_integrates_to_a_straight_line_from_the_origin() {
        let n = 10;
        let mut raw = frames(n);
        for t in 0..n {
            set(&mut raw, t, ROOT_LIN_VEL + 1, 0.05); // 5 cm/frame forward (+Z)
            set(&mut raw, t, ROOT_HEIGHT, 0.9);
            set(&mut raw, t, 0, 1.3); // absolute channels: never read
            set(&mut raw, t, 1, 7.0);
        }
        let r = decode_root(&raw, &[false; 10], &[true; 10]);
        for t in 0..n {
            assert!(r.phi[t].abs() < 1e-12);
            let want = [0.0, 0.9, 0.05 * t as f64];
            for (i, w) in want.iter().enumerate() {
                assert!((r.root[t][i] - w).abs() < 1e-6, "{t}: {:?}", r.root[t]);
            }
        }
    }

    #[test]
    fn a_constant_turn_rate_gives_a_yaw_ramp() {
        let n = 5;
        let mut raw = frames(n);
        for t in 0..n {
            set(&mut raw, t, ROOT_ROT_VEL, 0.1);
        }
        let r = decode_root(&raw, &[false; 5], &[true; 5]);
        for t in 0..n {
            assert!((r.phi[t] - 0.2 * t as f64).abs() < 1e-6);
        }
    }

    #[test]
    fn anchoring_meets_both_given_frames() {
        let n = 12;
        let mut raw = frames(n);
        for t in 0..n {
            set(&mut raw, t, ROOT_ROT_VEL, 0.03);
            set(&mut raw, t, ROOT_LIN_VEL, 0.02);
            set(&mut raw, t, ROOT_LIN_VEL + 1, 0.04);
            set(&mut raw, t, ROOT_HEIGHT, 0.85);
        }
        let mut given = vec![false; n];
        for (t, yaw, x, y, z) in [(2, 0.5, 1.0, 0.95, -1.0), (9, -2.9, 0.2, 0.8, 0.3)] {
            given[t] = true;
            set(&mut raw, t, 0, yaw);
            set(&mut raw, t, 1, x);
            set(&mut raw, t, 2, y);
            set(&mut raw, t, 3, z);
        }
        let r = decode_root(&raw, &given, &[true; 12]);
        for (t, yaw, x, y, z) in [(2, 0.5, 1.0, 0.95, -1.0), (9, -2.9, 0.2, 0.8, 0.3)] {
            assert!(wrap(r.phi[t] - yaw).abs() < 1e-6, "{t}: yaw {}", r.phi[t]);
            let want = [x, y, z];
            for (i, w) in want.iter().enumerate() {
                assert!((r.root[t][i] - w).abs() < 1e-6, "{t}: {:?}", r.root[t]);
            }
        }
        // the yaw goes the short way round: from 0.5 to -2.9 is +2.88 rad, not -3.4
        assert!(r.phi[9] > r.phi[2]);
        // the height keeps the given frames' mismatch beyond the first and the last
        assert!((r.root[0][1] - (0.85 + 0.1)).abs() < 1e-6);
        assert!((r.root[11][1] - (0.85 - 0.05)).abs() < 1e-6);
        // before the first and after the last given frame: integrated from it
        let d = step([0.02, 0.04], r.phi[10]);
        assert!((r.root[10][0] - (0.2 + d[0])).abs() < 1e-6);
    }

    #[test]
    fn the_travel_ratio_keeps_the_model_to_the_travel_the_given_frames_show() {
        let close = |x: f64, y: f64| (x - y).abs() < 1e-15;
        assert!(close(travel_ratio([0.0, 0.5], [0.0, 2.0]), 0.25)); // their way, shorter
        assert!(close(travel_ratio([0.3, 0.4], [0.0, 2.0]), 0.2)); // k . m / |m|^2
        assert_eq!(travel_ratio([0.5, 0.0], [0.0, 2.0]), 0.0); // across them
        assert_eq!(travel_ratio([0.0, -0.5], [0.0, 2.0]), 0.0); // against them
        assert_eq!(travel_ratio([3.0, 4.0], [0.0, 2.0]), 1.0); // never more
        assert_eq!(travel_ratio([0.0; 2], [0.0; 2]), 1.0);
        let n = 40;
        let mut raw = frames(n);
        for t in 0..n {
            set(&mut raw, t, ROOT_LIN_VEL + 1, 0.1); // the model walks 10 cm/frame (+Z)
        }
        let mut given = vec![false; n];
        given[10] = true;
        given[30] = true;
        // the given frames: 0.5 m, forward and sideways, in 20 frames
        set(&mut raw, 30, 1, 0.3);
        set(&mut raw, 30, 3, 0.4);
        let r = decode_root(&raw, &given, &vec![true; n]);
        // between them a straight line; beyond them the model's steps times 0.4 * 2 / 2^2
        for t in 10..=30 {
            let u = (t - 10) as f64 / 20.0;
            assert!((r.root[t][0] - 0.3 * u).abs() < 1e-6);
            assert!(
                (r.root[t][2] - 0.4 * u).abs() < 1e-6,
                "{t}: {:?}",
                r.root[t]
            );
        }
        for t in (1..10).chain(31..n) {
            assert!((r.root[t][2] - r.root[t - 1][2] - 0.02).abs() < 1e-6, "{t}");
        }
        // given frames sideways of the model's walk: beyond them it stands
        set(&mut raw, 30, 1, 0.5);
        set(&mut raw, 30, 3, 0.0);
        let r = decode_root(&raw, &given, &vec![true; n]);
        for t in (0..=10).chain(30..n) {
            let x = if t >= 30 { 0.5 } else { 0.0 };
            assert!(
                (r.root[t][0] - x).abs() < 1e-9 && r.root[t][2].abs() < 1e-9,
                "{t}"
            );
        }
        // given frames that stand still: beyond them the model neither walks nor turns
        set(&mut raw, 30, 1, 0.0);
        for t in 0..n {
            set(&mut raw, t, ROOT_ROT_VEL, 0.01);
        }
        let r = decode_root(&raw, &given, &vec![true; n]);
        for t in (0..=10).chain(30..n) {
            assert!(
                r.phi[t].abs() < 1e-9 && r.root[t][0].abs() < 1e-9 && r.root[t][2].abs() < 1e-9
            );
        }
    }

    #[test]
    fn beyond_the_keyframes_the_model_goes_no_faster_than_they_do() {
        assert!((beyond_ratio(1.0, 0.03, &[[0.0, 0.1]; 5]) - 0.3).abs() < 1e-12);
        assert_eq!(beyond_ratio(0.5, 0.2, &[[0.0, 0.1]; 5]), 0.5); // never above r
        assert_eq!(beyond_ratio(0.7, 0.03, &[[0.0; 2]; 5]), 0.7); // no steps to slow
        assert_eq!(beyond_ratio(0.7, 0.03, &[]), 0.7);
        // the keyframes walk 3 cm per frame (0.6 m/s), the model as fast between them,
        // then 10 cm per frame from 5 frames past the last; before the first it walks 1 cm
        let n = 60;
        let mut raw = frames(n);
        for t in 0..n {
            let vz = if t < 10 {
                0.01
            } else if t < 36 {
                0.03
            } else {
                0.1
            };
            set(&mut raw, t, ROOT_LIN_VEL + 1, vz);
        }
        let mut given = vec![false; n];
        given[10] = true;
        given[30] = true;
        set(&mut raw, 30, 3, 0.6);
        let r = decode_root(&raw, &given, &vec![true; n]);
        let step =
            |t: usize| (r.root[t][0] - r.root[t - 1][0]).hypot(r.root[t][2] - r.root[t - 1][2]);
        // past the last it goes on at the keyframes' pace, its steps keeping their shape
        let mean = (31..n).map(step).sum::<f64>() / (n - 31) as f64;
        assert!((mean - 0.03).abs() < 1e-6, "{mean}");
        assert!(step(n - 1) > 0.029);
        // slower than them, it keeps its own steps
        for t in 1..6 {
            assert!((r.root[t][2] - r.root[t - 1][2] - 0.01).abs() < 1e-6, "{t}");
        }
        // keyframes that walk 10 cm per frame: past them the model walks on at 10 cm
        set(&mut raw, 30, 3, 2.0);
        let r = decode_root(&raw, &given, &vec![true; n]);
        for t in n - 9..n {
            assert!((r.root[t][2] - r.root[t - 1][2] - 0.1).abs() < 1e-6, "{t}");
        }
    }

    #[test]
    fn beyond_keyframes_that_do_not_travel_the_root_stays() {
        // keyframes 20 frames and 10 cm apart (0.1 m/s: a body shifting its weight), a
        // model that walks 5 cm per frame and turns all along
        assert_eq!(travelling(STILL_PACE / FPS), 0.0);
        assert_eq!(travelling(WALK_PACE / FPS), 1.0);
        assert!((travelling(0.35 / FPS) - 0.5).abs() < 1e-12);
        assert_eq!(beyond_ratio(0.7, 0.0, &[[0.0; 2]; 5]), 0.0);
        let n = 60;
        let mut raw = frames(n);
        for t in 0..n {
            set(&mut raw, t, ROOT_ROT_VEL, 0.01);
            set(&mut raw, t, ROOT_LIN_VEL + 1, 0.05);
        }
        let mut given = vec![false; n];
        given[10] = true;
        given[30] = true;
        set(&mut raw, 30, 3, 0.1);
        let r = decode_root(&raw, &given, &vec![true; n]);
        for t in (0..=10).chain(30..n) {
            let z = if t >= 30 { 0.1 } else { 0.0 };
            assert!(r.phi[t].abs() < 1e-12, "{t}");
            assert!(
                r.root[t][0].abs() < 1e-12 && (r.root[t][2] - z).abs() < 1e-6,
                "{t}"
            );
        }
        // 0.35 m in 20 frames (0.35 m/s) and a model that walks straight on: past the
        // last keyframe it goes on at half the keyframes' pace
        for t in 0..n {
            set(&mut raw, t, ROOT_ROT_VEL, 0.0);
        }
        set(&mut raw, 30, 3, 0.35);
        let r = decode_root(&raw, &given, &vec![true; n]);
        for t in 31..n {
            let d = (r.root[t][0] - r.root[t - 1][0]).hypot(r.root[t][2] - r.root[t - 1][2]);
            assert!((d - 0.5 * 0.35 / 20.0).abs() < 1e-6, "{t}: {d}");
        }
    }

    #[test]
    fn ease_keeps_a_pairs_velocity_and_is_linear_elsewhere() {
        for paired in [(false, false), (true, false), (false, true), (true, true)] {
            assert_eq!(ease(0.0, paired), 0.0);
            assert!((ease(1.0, paired) - 1.0).abs() < 1e-15);
        }
        assert_eq!(ease(0.3, (false, false)), 0.3);
        let h = 1e-6;
        assert!(ease(h, (true, false)) / h < 1e-5);
        assert!((1.0 - ease(1.0 - h, (false, true))) / h < 1e-5);
        assert!(ease(h, (true, true)) / h < 1e-5 && (1.0 - ease(1.0 - h, (true, true))) / h < 1e-5);
    }

    #[test]
    fn given_frames_decode_exactly_and_unknown_frames_are_zero() {
        let n = 6;
        let mut raw = frames(n);
        let mut given = vec![false; n];
        given[1] = true;
        set(&mut raw, 1, 0, std::f64::consts::FRAC_PI_2);
        set(&mut raw, 1, 1, 1.0);
        set(&mut raw, 1, 2, 0.9);
        set(&mut raw, 1, 3, 2.0);
        set(&mut raw, 1, RIC + 1, 1.0);
        set(&mut raw, 1, RIC + 2, 1.0); // joint 1: ric (0,1,1) -> (-1,1,0) + root xz
        let known = [true, true, true, false, true, true];
        let j = decode_joints(&raw, &given, &known);
        assert_eq!(j[1][0], [1.0, 0.9f32 as f64, 2.0]);
        assert!((j[1][1][0] - 0.0).abs() < 1e-6 && (j[1][1][2] - 2.0).abs() < 1e-6);
        assert!((j[1][1][1] - 1.0).abs() < 1e-6);
        assert_eq!(j[3], [[0.0; 3]; JOINTS]);
        // the run 4..6 has no given frame: it starts at the origin
        assert_eq!(j[4][0][0], 0.0);
        assert_eq!(j[4][0][2], 0.0);
    }
}
