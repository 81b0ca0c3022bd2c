//! Foot locking (docs/contract.md section 7, step 3; the Python reference is
//! `models/pmg/footlock.py`): a foot the model says is in contact stays where it was
//! planted (unless the body moves too far away from it).
//!
//! The model's foot-contact channels (dims 263..267: left ankle, left foot, right
//! ankle, right foot; 1 = contact) mark when a joint is on the floor, yet the positions
//! it outputs still slide there. Per foot joint (ankle 7/8, ball of the foot 10/11):
//! contact spans are the runs of frames in contact ([`contacts`]: the channel is >
//! [`CONTACT_ON`], or the joint is within the bundle's contact height of the floor, the
//! rule that labels the given frames' contacts; the channel alone left feet that skim
//! the floor unlocked, most of the slide on clips the model never saw), except in the
//! channel's [`swings`]; each span
//! pins the joint's XZ at its mean over the span, or, when the span holds given
//! frames or one lies just before or after it, at their positions (so a keyframe never
//! moves, and a foot planted next to one stays where the keyframe has it): held before
//! the first and after the last, linear from one to the next. A pin the leg cannot
//! reach from the hip at some frame k of its span (farther than thigh + shin for the
//! ankle, plus the foot bone for the ball of the foot) ends the span before k, and the
//! rest becomes a new span from k + 2 [`BLEND`] (a span out of reach at its first
//! frame is halved):
//! where keyframes carry the body away over a planted foot, the foot lets go instead of
//! dragging the leg out straight behind it. The joint's XZ displacement is `pin - p`
//! inside a span and 0 at every given frame; between two such anchors at most 2
//! [`BRIDGE`] frames apart (a step's swing) it goes from one to the other along a
//! smoothstep, and otherwise fades out from the nearer along one over [`BRIDGE`]
//! frames, the weight (1 in a span, 0 at a given frame) alike: a lock that let go over
//! 3 frames, linearly, snapped the foot back onto the model's track after every step.
//! The ball of the foot is locked first; the ankle's spans and pins then come from the
//! track the ball's lock carries it to, and its displacement is added on top (a ball
//! that is not pinned follows its pinned ankle): locked each on its own track, the two
//! pins of one foot were often 25 to 30 cm apart and the re-aimed foot bone flicked the
//! toes up. The ankle is in contact for this only where the ball is not (the heel alone
//! on the floor); where the ball is, the ankle goes where the ball's lock carries it:
//! a heel span of its own, its pin a mean or a keyframe's, set the ankle up to 40 cm
//! from where the foot bone could reach the pinned ball, and the foot flipped. Two-bone IK then puts the ankle on its target with
//! the hip fixed and thigh and shin lengths kept, the knee in the plane of hip, target
//! and the old knee; the foot bone points at its target with its length kept. Heights
//! are left as they are, bones stay rigid, and frames where
//! neither joint of a foot is pinned are not touched. Last, [`lift_swings`] raises each
//! foot in its swings so that the ball clears the floor. The request field `foot_lock`
//! (default true) turns this stage off.

use crate::decode::{runs, Joints};
use crate::motion::CONTACT_JOINTS;
use crate::skeleton::{add, dot, norm, scale, sub, Lengths};

/// A span cut by the reach rule goes on 2 BLEND frames after the cut.
pub const BLEND: usize = 3;
/// Frames over which a lock's displacement fades out beyond a span; two anchors (span
/// frames or given frames) at most 2 BRIDGE frames apart are bridged instead.
pub const BRIDGE: usize = 8;
/// A contact channel above this is contact.
pub const CONTACT_ON: f64 = 0.5;
/// A run of at least this many frames with a contact channel off, between two frames
/// with it on, is a swing: the foot is in the air whatever its height ([`swings`]).
pub const SWING_MIN: usize = 3;
/// In a swing the ball of the foot clears the floor by at least `SWING_CLEARANCE
/// sin(pi u)` metres, u the share of the swing gone ([`lift_swings`]).
pub const SWING_CLEARANCE: f64 = 0.08;
/// A ball in contact at two given frames of one span that stand farther apart than this
/// (XZ, metres) steps from the one to the other ([`steps`]) ...
pub const STEP_MIN: f64 = 0.10;
/// ... in steps of at most this length: a walking stride, one foot's travel per swing ...
pub const STEP_MAX: f64 = 1.5;
/// ... and about one step in this many frames (1 s: a walking stride's period), none of
/// them shorter than [`STEP_LEN_MIN`] (metres) for it;
pub const STEP_CYCLE: usize = 20;
pub const STEP_LEN_MIN: f64 = 0.3;
/// but a glide no faster than this (metres a frame: 0.1 m/s at 20 fps) stays: the real
/// takes' own planted feet drift as fast.
pub const GLIDE_MAX: f64 = 0.005;
/// A step's swing, in frames (0.4 s at 20 fps, a walking swing's).
pub const STEP_FRAMES: i64 = 8;
/// An ankle target is kept within this share of thigh + shin.
pub const REACH: f64 = 1.0 - 1e-6;
/// Per leg: hip, knee, ankle, foot, and the contact columns (of the 4) of ankle and foot.
pub const LEGS: [(usize, usize, usize, usize, usize, usize); 2] =
    [(1, 4, 7, 10, 0, 1), (2, 5, 8, 11, 2, 3)];

/// The given frames of the span lo..hi and of the frames just next to it (lo - 1, hi).
fn given_near(given: &[bool], lo: usize, hi: usize) -> Vec<usize> {
    (lo.saturating_sub(1)..(hi + 1).min(given.len()))
        .filter(|&t| given[t])
        .collect()
}

/// A span's pin per frame (`pmg.footlock._pins`): the mean XZ over the span when it
/// holds no given frame and none is next to it (frame lo - 1 or hi); else those given
/// frames' XZ, held before the first and after the last and linear between two of them.
fn pins_of(p: &[[f64; 3]], given: &[bool], lo: usize, hi: usize) -> Vec<[f64; 2]> {
    let xz = |t: usize| [p[t][0], p[t][2]];
    let g = given_near(given, lo, hi);
    if g.is_empty() {
        let (sx, sz) = p[lo..hi]
            .iter()
            .fold((0.0, 0.0), |(x, z), q| (x + q[0], z + q[2]));
        let k = (hi - lo) as f64;
        return vec![[sx / k, sz / k]; hi - lo];
    }
    (lo..hi)
        .map(|t| match g.iter().position(|&f| f > t) {
            Some(0) => xz(g[0]),
            None => xz(g[g.len() - 1]),
            Some(i) => {
                let (a, b) = (xz(g[i - 1]), xz(g[i]));
                let d = (g[i] - g[i - 1]) as f64;
                let s = (t - g[i - 1]) as f64;
                [(b[0] - a[0]) / d * s + a[0], (b[1] - a[1]) / d * s + a[1]]
            }
        })
        .collect()
}

/// `(lo, hi, pins)` of every contact span of one joint's track, in frame order (pins:
/// one per frame lo..hi), cut where the pin is out of the leg's reach from the hip
/// (`pmg.footlock.spans`): at the first such frame k the span lo..hi becomes lo..k and
/// k + 2 BLEND..hi (k = the middle frame when it is lo), each part checked again with
/// its own pins.
pub fn spans(
    p: &[[f64; 3]],
    contact: &[f64],
    given: &[bool],
    hip: &[[f64; 3]],
    reach: &[f64],
) -> Vec<(usize, usize, Vec<[f64; 2]>)> {
    let on: Vec<bool> = contact.iter().map(|&c| c > CONTACT_ON).collect();
    let mut todo: Vec<(usize, usize)> = runs(&on).into_iter().rev().collect();
    let mut out = Vec::new();
    while let Some((lo, hi)) = todo.pop() {
        if lo >= hi {
            continue;
        }
        let pin = pins_of(p, given, lo, hi);
        let far = (lo..hi).find(|&t| {
            let q = pin[t - lo];
            norm(sub([q[0], p[t][1], q[1]], hip[t])) > reach[t]
        });
        match far {
            None => out.push((lo, hi, pin)),
            Some(k) => {
                // out of reach at its first frame: the span is too long, halve it
                let k = if k > lo { k } else { (lo + hi) / 2 };
                todo.push((k + 2 * BLEND, hi));
                todo.push((lo, k));
            }
        }
    }
    out
}

fn smoothstep(u: f64) -> f64 {
    let u = u.clamp(0.0, 1.0);
    u * u * (3.0 - 2.0 * u)
}

/// `(weight, XZ displacement)` per frame for one joint's track `p` and its contact
/// channel (`pmg.footlock.lock_targets`): the pins before the ankle/foot coupling,
/// bridged or faded between anchors; `hip` and `reach` for the reach rule of `spans`.
pub fn lock_targets(
    p: &[[f64; 3]],
    contact: &[f64],
    given: &[bool],
    hip: &[[f64; 3]],
    reach: &[f64],
) -> (Vec<f64>, Vec<[f64; 2]>) {
    let n = p.len();
    let mut w = vec![0.0f64; n];
    let mut disp = vec![[0.0f64; 2]; n];
    let mut anchor = given.to_vec(); // given frames: displacement 0, weight 0
    for (lo, hi, targets) in spans(p, contact, given, hip, reach) {
        for t in lo..hi {
            if !anchor[t] {
                disp[t] = [targets[t - lo][0] - p[t][0], targets[t - lo][1] - p[t][2]];
                w[t] = 1.0;
            }
            anchor[t] = true;
        }
    }
    if w.iter().all(|&x| x == 0.0) {
        return (w, disp);
    }
    let idx: Vec<usize> = (0..n).filter(|&t| anchor[t]).collect();
    let (mut out_w, mut out_d) = (w.clone(), disp.clone());
    for t in (0..n).filter(|&t| !anchor[t]) {
        // the anchors before and after t
        let j = idx.partition_point(|&a| a < t);
        let a = j.checked_sub(1).map(|i| idx[i]);
        let b = idx.get(j).copied();
        let (ka, kb) = match (a, b) {
            (Some(a), Some(b)) if b - a <= 2 * BRIDGE => {
                let s = smoothstep((t - a) as f64 / (b - a) as f64);
                (1.0 - s, s)
            }
            // faded out from the nearer (at most one is within BRIDGE frames)
            _ => (
                a.map_or(0.0, |a| {
                    1.0 - smoothstep((t - a) as f64 / (BRIDGE + 1) as f64)
                }),
                b.map_or(0.0, |b| {
                    1.0 - smoothstep((b - t) as f64 / (BRIDGE + 1) as f64)
                }),
            ),
        };
        for (k, src) in [(ka, a), (kb, b)] {
            if let (true, Some(s)) = (k > 0.0, src) {
                out_w[t] += k * w[s];
                out_d[t][0] += k * disp[s][0];
                out_d[t][1] += k * disp[s][1];
            }
        }
    }
    (out_w, out_d)
}

/// `(knee, ankle)` with `|knee - hip| = l1`, `|ankle - knee| = l2`, the ankle at
/// `target` (or as near as the leg reaches) and the knee in the plane of hip, target
/// and the old knee.
pub fn two_bone_ik(
    hip: [f64; 3],
    knee: [f64; 3],
    target: [f64; 3],
    l1: f64,
    l2: f64,
) -> ([f64; 3], [f64; 3]) {
    let v = sub(target, hip);
    let d = norm(v);
    if d < 1e-9 {
        return (knee, target);
    }
    let u = scale(v, 1.0 / d);
    let (lo, hi) = ((l1 - l2).abs() * (1.0 + 1e-6) + 1e-9, (l1 + l2) * REACH);
    let d = d.max(lo).min(hi);
    let off_line = |r: [f64; 3]| sub(r, scale(u, dot(r, u)));
    let mut kp = off_line(sub(knee, hip)); // the old knee, off the hip-target line
    let mut nk = norm(kp);
    if nk < 1e-9 {
        // knee on the line: bend towards +Z by default
        let r = if u[2].abs() < 0.9 {
            [0.0, 0.0, 1.0]
        } else {
            [1.0, 0.0, 0.0]
        };
        kp = off_line(r);
        nk = norm(kp);
    }
    let kp = scale(kp, 1.0 / nk);
    let a = (l1 * l1 - l2 * l2 + d * d) / (2.0 * d);
    let h = (l1 * l1 - a * a).max(0.0).sqrt();
    (
        add(add(hip, scale(u, a)), scale(kp, h)),
        add(hip, scale(u, d)),
    )
}

/// The ball of the foot at `length` from `ankle`, toward `target` (along `fallback` when
/// the target is within 1e-9 m of the ankle).
pub fn aim_foot(ankle: [f64; 3], target: [f64; 3], fallback: [f64; 3], length: f64) -> [f64; 3] {
    let mut f = sub(target, ankle);
    if norm(f) < 1e-9 {
        f = fallback;
    }
    add(ankle, scale(f, length / norm(f)))
}

/// One frame's leg (`leg` a row of [`LEGS`]) put on its targets, in place on the pose
/// `p`: the ankle by [`two_bone_ik`] with the hip fixed, then the foot bone aimed at
/// `foot_target` ([`aim_foot`]); `l` the frame's bone lengths.
pub fn place_leg(
    p: &mut Joints,
    leg: (usize, usize, usize, usize, usize, usize),
    ankle_target: [f64; 3],
    foot_target: [f64; 3],
    l: &Lengths,
) {
    let (hip, knee, ankle, foot, _, _) = leg;
    let (k, a) = two_bone_ik(p[hip], p[knee], ankle_target, l[knee], l[ankle]);
    p[foot] = aim_foot(a, foot_target, sub(p[foot], p[ankle]), l[foot]);
    p[knee] = k;
    p[ankle] = a;
}

/// The swings `[lo, hi)` of one contact channel (`pmg.footlock.swings`): runs of at
/// least [`SWING_MIN`] frames with it at most [`CONTACT_ON`], each between two frames
/// with it above.
pub fn swings(channel: &[f64]) -> Vec<(usize, usize)> {
    let off: Vec<bool> = channel.iter().map(|&c| c <= CONTACT_ON).collect();
    runs(&off)
        .into_iter()
        .filter(|&(lo, hi)| lo > 0 && hi < channel.len() && hi - lo >= SWING_MIN)
        .collect()
}

/// `|p[b].xz - p[a].xz|` of one joint's track.
fn xz_distance(p: &[[f64; 3]], a: usize, b: usize) -> f64 {
    let (dx, dz) = (p[b][0] - p[a][0], p[b][2] - p[a][2]);
    (dx * dx + dz * dz).sqrt()
}

/// The first frame of the `length` frames within `s0..s1` over which the track moves
/// farthest (XZ, from the frame before them to the frame after; the first such when
/// several tie).
fn step_at(p: &[[f64; 3]], s0: usize, s1: usize, length: usize) -> usize {
    let (mut best, mut at) = (-1.0, s0);
    for s in s0..=s1 - length {
        let m = xz_distance(p, s - 1, s + length);
        if m > best {
            (best, at) = (m, s);
        }
    }
    at
}

/// How many steps carry a ball `distance` metres over `frames` frames
/// (`pmg.footlock.step_count`): none when that glide is no faster than [`GLIDE_MAX`] a frame,
/// else `max(ceil(distance / STEP_MAX), min(frames / STEP_CYCLE, floor(distance /
/// STEP_LEN_MIN)))`. With one step per 1.5 m only, a foot far from its next keyframe
/// stood still for seconds under a body that walks on; a slow glide made into one step
/// stood the whole way and stepped at the end.
pub fn step_count(distance: f64, frames: usize) -> usize {
    if distance / frames as f64 <= GLIDE_MAX {
        return 0;
    }
    let cadence = (frames / STEP_CYCLE).min((distance / STEP_LEN_MIN).floor() as usize);
    ((distance / STEP_MAX).ceil() as usize).max(cadence)
}

/// Per leg ([`LEGS`] order), the steps `[lo, hi)` cut into its ball's contact spans
/// (`pmg.footlock.steps`): for two given frames a < b in one span of the ball's
/// `contact` (or next to it, as for the pins) whose balls stand more than [`STEP_MIN`]
/// apart (XZ), `n = step_count(d, b - a)` steps, one in each of the n equal parts of a..b,
/// each `min(STEP_FRAMES, s1 - s0)` frames within `s0 = ceil(part start) + 1 .. s1 =
/// floor(part end) - 1` (none under [`SWING_MIN`]), where the model's ball moves
/// farthest. Why: the pins of such a span move on the line from the one keyframe's ball
/// to the other's, and the foot glided along the floor where a real foot steps.
pub fn steps(contact: &[[f64; 4]], joints: &[Joints], given: &[bool]) -> Vec<Vec<(usize, usize)>> {
    LEGS.iter()
        .map(|&(_, _, _, foot, _, cf)| {
            let p: Vec<[f64; 3]> = joints.iter().map(|q| q[foot]).collect();
            let on: Vec<bool> = contact.iter().map(|c| c[cf] > CONTACT_ON).collect();
            let mut found = Vec::new();
            for (lo, hi) in runs(&on) {
                for w in given_near(given, lo, hi).windows(2) {
                    let (a, b) = (w[0], w[1]);
                    let d = xz_distance(&p, a, b);
                    if d <= STEP_MIN {
                        continue;
                    }
                    let n = step_count(d, b - a);
                    let edge = |i: usize| a as f64 + (i * (b - a)) as f64 / n as f64;
                    for i in 0..n {
                        let s0 = edge(i).ceil() as i64 + 1;
                        let s1 = edge(i + 1).floor() as i64 - 1;
                        let length = STEP_FRAMES.min(s1 - s0);
                        if length >= SWING_MIN as i64 {
                            let (s0, s1, length) = (s0 as usize, s1 as usize, length as usize);
                            let at = step_at(&p, s0, s1, length);
                            found.push((at, at + length));
                        }
                    }
                }
            }
            found
        })
        .collect()
}

/// `contact` with both joints of a leg out of contact in its `steps` ([`steps`]).
pub fn carve(contact: &[[f64; 4]], steps: &[Vec<(usize, usize)>]) -> Vec<[f64; 4]> {
    let mut out = contact.to_vec();
    for (&(_, _, _, _, ca, cf), found) in LEGS.iter().zip(steps) {
        for &(lo, hi) in found {
            for c in &mut out[lo..hi] {
                c[ca] = 0.0;
                c[cf] = 0.0;
            }
        }
    }
    out
}

/// Contact of the 4 foot joints per frame (1.0 or the channel): the raw contact
/// `channels`, raised to 1 where the joint of `joints` is less than `contact_height`
/// above `floor`, except in the channel's [`swings`] (`pmg.footlock.contacts`): the
/// model's feet swing low, and the height rule made two steps and the swing between
/// them one contact run, which the reach rule then cut.
pub fn contacts(
    channels: &[[f64; 4]],
    joints: &[Joints],
    floor: f64,
    contact_height: &[f32; 4],
) -> Vec<[f64; 4]> {
    let mut low: Vec<[bool; 4]> = joints
        .iter()
        .map(|p| {
            std::array::from_fn(|i| p[CONTACT_JOINTS[i]][1] - floor < contact_height[i] as f64)
        })
        .collect();
    for i in 0..4 {
        let channel: Vec<f64> = channels.iter().map(|c| c[i]).collect();
        for (lo, hi) in swings(&channel) {
            for l in &mut low[lo..hi] {
                l[i] = false;
            }
        }
    }
    channels
        .iter()
        .zip(&low)
        .map(|(c, l)| std::array::from_fn(|i| if l[i] { 1.0 } else { c[i] }))
        .collect()
}

/// Joints with each foot raised in its swings (`pmg.footlock.lift_swings`): at frame t
/// of a swing lo..hi of the ball's channel ([`swings`]; none holding a given frame) or
/// of one of its leg's `steps` ([`steps`]) the ball and the ankle go up by what the ball
/// lacks of `floor + SWING_CLEARANCE sin(pi u)`, `u = (t - lo + 1) / (hi - lo + 1)`, by
/// the leg IK of the lock. In the swings of text-only walks the balls of the model's
/// feet peak at 1.9 to 8.1 cm (median per prompt), the real Bandai walks' at 9.6: low,
/// a swing reads as a shuffle. `channels[t]`: the raw contact channels.
pub fn lift_swings(
    joints: &mut [Joints],
    channels: &[[f64; 4]],
    given: &[bool],
    lengths: &[Lengths],
    floor: f64,
    steps: &[Vec<(usize, usize)>],
) {
    for (leg, found) in LEGS.into_iter().zip(steps) {
        let (_, _, ankle, foot, _, cf) = leg;
        let channel: Vec<f64> = channels.iter().map(|c| c[cf]).collect();
        for (lo, hi) in swings(&channel).into_iter().chain(found.iter().copied()) {
            if given[lo..hi].iter().any(|&g| g) {
                continue;
            }
            for t in lo..hi {
                let u = (t - lo + 1) as f64 / (hi - lo + 1) as f64;
                let p = &mut joints[t];
                let d = floor + SWING_CLEARANCE * (std::f64::consts::PI * u).sin() - p[foot][1];
                if d > 0.0 {
                    let up = [0.0, d, 0.0];
                    let (ta, tf) = (add(p[ankle], up), add(p[foot], up));
                    place_leg(p, leg, ta, tf, &lengths[t]);
                }
            }
        }
    }
}

/// Joints with the feet locked (module doc). `contact[t]`: the 4 contacts of frame t
/// ([`contacts`]); `lengths[t]`: its bone lengths (those of its offsets,
/// [`skeleton::bone_lengths`](crate::skeleton::bone_lengths)).
pub fn lock_feet(
    joints: &[Joints],
    contact: &[[f64; 4]],
    given: &[bool],
    lengths: &[Lengths],
) -> Vec<Joints> {
    let mut out = joints.to_vec();
    for row in LEGS {
        let (hip, knee, ankle, foot, ca, cf) = row;
        let track = |j: usize, out: &[Joints]| out.iter().map(|p| p[j]).collect::<Vec<_>>();
        let channel = |c: usize| contact.iter().map(|k| k[c]).collect::<Vec<_>>();
        let hips = track(hip, &out);
        let leg: Vec<f64> = lengths.iter().map(|l| l[knee] + l[ankle]).collect();
        let leg_foot: Vec<f64> = lengths.iter().zip(&leg).map(|(l, r)| r + l[foot]).collect();
        let (wf, df) = lock_targets(&track(foot, &out), &channel(cf), given, &hips, &leg_foot);
        // the ankle where the ball's lock carries it: its pins sit where that puts the heel
        let carried: Vec<[f64; 3]> = out
            .iter()
            .zip(&df)
            .map(|(p, d)| [p[ankle][0] + d[0], p[ankle][1], p[ankle][2] + d[1]])
            .collect();
        // the ankle is pinned on its own only where the ball is not in contact (the heel
        // alone on the floor); else it goes where the ball's lock carries it
        let heel: Vec<f64> = contact
            .iter()
            .map(|k| if k[cf] > CONTACT_ON { 0.0 } else { k[ca] })
            .collect();
        let (wa, da) = lock_targets(&carried, &heel, given, &hips, &leg);
        for (t, p) in out.iter_mut().enumerate() {
            if wa[t] <= 0.0 && wf[t] <= 0.0 {
                continue;
            }
            let mut ta = p[ankle];
            let mut tf = p[foot];
            for (i, c) in [(0usize, 0usize), (1, 2)] {
                ta[c] += df[t][i] + da[t][i];
                tf[c] += df[t][i] + (1.0 - wf[t]) * da[t][i];
            }
            place_leg(p, row, ta, tf, &lengths[t]);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::motion::JOINTS;
    use crate::skeleton::tests::rigid_pose;
    use crate::skeleton::{
        bone_lengths, forward_kinematics, inverse_kinematics, pose_bone_lengths, PARENTS,
        REFERENCE_SKELETON,
    };

    /// The test pose of the skeleton tests, its left thigh forward 0.3 rad and knee bent
    /// 0.6 rad (the leg can reach).
    fn bent_pose(at: [f64; 3]) -> Joints {
        let mut q = inverse_kinematics(&rigid_pose(0.0, at));
        let about_x = |a: f64| [(0.5 * a).cos(), (0.5 * a).sin(), 0.0, 0.0];
        q[1] = about_x(-0.3); // the hip's rotation turns the thigh
        q[4] = about_x(0.6); // the knee's the shin
        forward_kinematics(&q, at, &REFERENCE_SKELETON)
    }

    #[test]
    fn two_bone_ik_keeps_the_bones_and_reaches_a_reachable_target() {
        let hip = [0.1, 0.9, 0.0];
        let knee = [0.1, 0.5, 0.05];
        let (l1, l2) = (0.4, 0.42);
        for target in [[0.2, 0.15, 0.2], [0.0, 0.4, -0.1], [0.1, 0.2, 0.0]] {
            let (k, a) = two_bone_ik(hip, knee, target, l1, l2);
            assert!((norm(sub(k, hip)) - l1).abs() < 1e-9);
            assert!((norm(sub(a, k)) - l2).abs() < 1e-9);
            assert!(norm(sub(a, target)) < 1e-9, "reached {target:?}");
            // the knee stays on the old knee's side of the hip-target line
            assert!(dot(sub(k, hip), [0.0, 0.0, 1.0]) > -1e-9 || target[2] < 0.0);
        }
        // out of reach: straight towards it, as far as the leg goes
        let far = [0.1, -1.0, 0.0];
        let (k, a) = two_bone_ik(hip, knee, far, l1, l2);
        assert!((norm(sub(k, hip)) - l1).abs() < 1e-9);
        assert!((norm(sub(a, k)) - l2).abs() < 1e-9);
        assert!((norm(sub(a, hip)) - (l1 + l2) * REACH).abs() < 1e-9);
    }

    #[test]
    fn spans_pin_bridge_and_skip_given_frames() {
        let n = 40;
        let p: Vec<[f64; 3]> = (0..n).map(|t| [0.1 * t as f64, 0.05, 0.0]).collect();
        let mut contact = vec![0.0; n];
        contact[4..7].fill(1.0);
        let mut given = vec![false; n];
        let hip = vec![[0.5, 0.9, 0.0]; n];
        let reach = vec![10.0; n];
        let (w, d) = lock_targets(&p, &contact, &given, &hip, &reach);
        assert_eq!(&w[4..7], &[1.0, 1.0, 1.0]);
        // pinned at the span's mean x = 0.5
        for t in 4..7 {
            assert!((p[t][0] + d[t][0] - 0.5).abs() < 1e-12, "{t}");
        }
        // beyond the span the nearest span frame's displacement fades along a smoothstep
        let fade = |k: usize| {
            let u = k as f64 / (BRIDGE + 1) as f64;
            1.0 - u * u * (3.0 - 2.0 * u)
        };
        for t in 7..6 + BRIDGE + 1 {
            assert!((w[t] - fade(t - 6)).abs() < 1e-12, "{t}");
            assert!((d[t][0] - fade(t - 6) * d[6][0]).abs() < 1e-12, "{t}");
        }
        assert!((w[0] - fade(4)).abs() < 1e-12);
        assert!(w[6 + BRIDGE + 1..].iter().all(|&x| x == 0.0));
        // a second span 5 frames later: the gap is bridged from one to the other
        contact[12..15].fill(1.0);
        let (w, d) = lock_targets(&p, &contact, &given, &hip, &reach);
        for t in 7..12 {
            let u = (t - 6) as f64 / 6.0;
            let s = u * u * (3.0 - 2.0 * u);
            assert!((w[t] - 1.0).abs() < 1e-12, "{t}");
            assert!(
                (d[t][0] - ((1.0 - s) * d[6][0] + s * d[12][0])).abs() < 1e-12,
                "{t}"
            );
        }
        // a given frame inside the span: the pin is there, and it does not move
        given[5] = true;
        let (w, d) = lock_targets(&p, &contact, &given, &hip, &reach);
        assert_eq!(w[5], 0.0);
        assert_eq!(d[5], [0.0, 0.0]);
        assert!((p[4][0] + d[4][0] - 0.5).abs() < 1e-12);
        assert!((p[6][0] + d[6][0] - 0.5).abs() < 1e-12);
        // two given frames in one span: held before the first and after the last,
        // linear between them (x = 0.3 at frame 3, 0.8 at frame 8)
        contact = vec![0.0; n];
        contact[2..10].fill(1.0);
        given[5] = false;
        given[3] = true;
        given[8] = true;
        let (_, d) = lock_targets(&p, &contact, &given, &hip, &reach);
        for (t, pin) in [(2, 0.3), (4, 0.4), (6, 0.6), (7, 0.7), (9, 0.8)] {
            assert!((p[t][0] + d[t][0] - pin).abs() < 1e-12, "{t}");
        }
    }

    #[test]
    fn a_pin_out_of_reach_ends_its_span_and_the_rest_is_pinned_again() {
        // The foot glides 0.1 m a frame under a hip that moves with it; a leg of
        // reach 0.95 m (hip 0.9 m up) reaches 0.3 m from under the hip.
        let n = 40;
        let p: Vec<[f64; 3]> = (0..n).map(|t| [0.1 * t as f64, 0.05, 0.0]).collect();
        let hip: Vec<[f64; 3]> = p.iter().map(|q| [q[0], 0.9, 0.0]).collect();
        let contact = vec![1.0; n];
        let given = vec![false; n];
        let reach = vec![0.95; n];
        let s = spans(&p, &contact, &given, &hip, &reach);
        assert!(s.len() > 2, "{s:?}");
        for (lo, hi, pins) in &s {
            for t in *lo..*hi {
                let pin = pins[t - lo];
                let d = norm(sub([pin[0], p[t][1], pin[1]], hip[t]));
                assert!(
                    d <= reach[t],
                    "frame {t}: pin {pin:?} is {d} m from the hip"
                );
            }
        }
        for pair in s.windows(2) {
            assert!(
                pair[1].0 >= pair[0].1 + 2 * BLEND,
                "{pair:?}: room to blend out and in"
            );
        }
    }

    #[test]
    fn a_planted_foot_stops_sliding_and_given_frames_never_move() {
        let n = 10;
        let reference = bone_lengths(&REFERENCE_SKELETON);
        let lens = vec![reference; n];
        // a pose sliding 2 cm/frame along X
        let joints: Vec<Joints> = (0..n)
            .map(|t| bent_pose([0.02 * t as f64, 0.95, 0.0]))
            .collect();
        let mut contact = vec![[0.0; 4]; n];
        for c in contact.iter_mut().take(8).skip(2) {
            *c = [1.0, 1.0, 0.0, 0.0]; // left ankle and foot planted on frames 2..8
        }
        let mut given = vec![false; n];
        given[0] = true;
        given[4] = true;
        let out = lock_feet(&joints, &contact, &given, &lens);
        assert_eq!(out[0], joints[0], "a given frame is never moved");
        assert_eq!(out[4], joints[4], "a given frame is never moved");
        // pinned at the given frame 4's ankle on the other span frames
        for t in [2, 3, 5, 6, 7] {
            for j in [7usize, 10] {
                let (a, b) = (out[t][j], joints[4][j]);
                assert!(
                    (a[0] - b[0]).abs() < 1e-6 && (a[2] - b[2]).abs() < 1e-6,
                    "{t} {j}"
                );
            }
            // bones kept
            let l = pose_bone_lengths(&out[t]);
            for j in [4usize, 7, 10] {
                assert!((l[j] - reference[j]).abs() < 1e-9, "{t} {j}");
            }
            // the right leg and the rest of the body untouched
            for j in (0..22).filter(|j| ![4usize, 7, 10].contains(j)) {
                assert_eq!(out[t][j], joints[t][j]);
            }
            assert_eq!(PARENTS[10], 7);
        }
        // no contact anywhere: nothing moves
        let none = lock_feet(&joints, &vec![[0.0; 4]; n], &given, &lens);
        assert_eq!(none, joints);
    }

    #[test]
    fn a_heel_in_contact_beside_a_pinned_ball_follows_it_and_alone_is_pinned() {
        let n = 30;
        let reference = bone_lengths(&REFERENCE_SKELETON);
        let lens = vec![reference; n];
        // a pose sliding 5 mm/frame along X, keyframes at frames 4 and 24
        let joints: Vec<Joints> = (0..n)
            .map(|t| bent_pose([0.005 * t as f64, 0.95, 0.0]))
            .collect();
        let mut given = vec![false; n];
        given[4] = true;
        given[24] = true;
        let mut contact = vec![[0.0; 4]; n];
        for c in contact.iter_mut().take(28).skip(2) {
            c[1] = 1.0; // the left ball throughout: its pin is the keyframes' line, its track
        }
        for c in contact.iter_mut().take(20).skip(8) {
            c[0] = 1.0; // and the left heel
        }
        // the heel follows the ball, on its pin already between the keyframes: nothing
        // moves there (pinned on its own, at its mean, it was 3 cm off and the foot turned)
        let out = lock_feet(&joints, &contact, &given, &lens);
        for t in 4..25 {
            for j in 0..JOINTS {
                for c in 0..3 {
                    assert!((out[t][j][c] - joints[t][j][c]).abs() < 1e-9, "{t} {j}");
                }
            }
        }
        // the heel alone on the floor is pinned at its mean XZ over its span
        for c in contact.iter_mut() {
            c[1] = 0.0;
        }
        let out = lock_feet(&joints, &contact, &given, &lens);
        let mean = |c: usize| (8..20).map(|t| joints[t][7][c]).sum::<f64>() / 12.0;
        for (t, p) in out.iter().enumerate().take(20).skip(8) {
            assert!(
                (p[7][0] - mean(0)).abs() < 1e-6 && (p[7][2] - mean(2)).abs() < 1e-6,
                "{t}"
            );
            let l = pose_bone_lengths(p);
            for j in [4usize, 7, 10] {
                assert!((l[j] - reference[j]).abs() < 1e-9, "{t} {j}");
            }
        }
    }

    #[test]
    fn a_span_next_to_a_given_frame_is_pinned_where_the_keyframe_has_the_foot() {
        let n = 30;
        let lens = vec![bone_lengths(&REFERENCE_SKELETON); n];
        let joints: Vec<Joints> = (0..n)
            .map(|t| bent_pose([0.005 * t as f64, 0.95, 0.0]))
            .collect();
        let mut contact = vec![[0.0; 4]; n];
        for c in contact.iter_mut().take(12).skip(6) {
            c[1] = 1.0; // the left ball on frames 6..12, no keyframe among them
        }
        // a keyframe just before the span (5), then just after it (12): the ball stays
        // where the keyframe has it, not at the span's mean
        for k in [5usize, 12] {
            let given: Vec<bool> = (0..n).map(|t| t == k).collect();
            let out = lock_feet(&joints, &contact, &given, &lens);
            assert_eq!(out[k], joints[k]);
            for (t, p) in out.iter().enumerate().take(12).skip(6) {
                let (a, b) = (p[10], joints[k][10]);
                assert!(
                    (a[0] - b[0]).abs() < 1e-9 && (a[2] - b[2]).abs() < 1e-9,
                    "{k} {t}"
                );
            }
        }
    }

    #[test]
    fn a_swing_the_channel_shows_is_not_contact_however_low_the_foot() {
        let h = [0.12f32, 0.05, 0.12, 0.05];
        let n = 20;
        let mut p = bent_pose([0.0, 0.95, 0.0]);
        for j in [7usize, 8, 10, 11] {
            p[j][1] = 0.02; // every foot joint 2 cm above the floor throughout
        }
        let joints = vec![p; n];
        let mut ch = vec![[0.0, 1.0, 0.0, 1.0]; n];
        for c in &mut ch[6..10] {
            c[1] = 0.1; // a swing of 4 frames
        }
        for c in &mut ch[13..15] {
            c[1] = 0.2; // 2 frames off: too short for a swing
        }
        for c in &mut ch[..3] {
            c[3] = 0.0; // the right ball: off at the start (no contact before it)
        }
        let column = |i: usize| ch.iter().map(|c| c[i]).collect::<Vec<_>>();
        assert_eq!(swings(&column(1)), vec![(6, 10)]);
        assert!(swings(&column(3)).is_empty());
        assert!(swings(&column(0)).is_empty()); // off throughout: no contact on either side
        let c = contacts(&ch, &joints, 0.0, &h);
        for (t, ct) in c.iter().enumerate() {
            let ball = if (6..10).contains(&t) { 0.1 } else { 1.0 };
            assert_eq!(*ct, [1.0, ball, 1.0, 1.0], "frame {t}");
        }
    }

    #[test]
    fn a_foot_in_its_swing_clears_the_floor_and_nothing_else_moves() {
        let n = 24;
        let level = -0.05;
        let mut pose = bent_pose([0.0, 0.95, 0.0]);
        let lift = level + 0.01 - pose[10][1]; // the left ball 1 cm above the floor
        for q in pose.iter_mut() {
            q[1] += lift;
        }
        let joints = vec![pose; n];
        let lens = vec![pose_bone_lengths(&pose); n];
        let mut ch = vec![[1.0; 4]; n];
        for c in &mut ch[4..12] {
            c[1] = 0.0; // the left ball swings over frames 4..11
        }
        for c in &mut ch[15..19] {
            c[3] = 0.0; // the right ball over 15..18, which holds a given frame
        }
        let mut given = vec![false; n];
        given[16] = true;
        let mut out = joints.clone();
        lift_swings(&mut out, &ch, &given, &lens, level, &[vec![], vec![]]);
        for t in 4..12 {
            let u = (t - 3) as f64 / 9.0;
            let want = level + SWING_CLEARANCE * (std::f64::consts::PI * u).sin();
            assert!(joints[t][10][1] < want, "frame {t}");
            assert!(
                (out[t][10][1] - want).abs() < 1e-6,
                "frame {t}: {}",
                out[t][10][1]
            );
            assert!(
                out[t][7][1] > joints[t][7][1] + 0.01,
                "frame {t}: the ankle goes up too"
            );
            let got = pose_bone_lengths(&out[t]);
            for j in 1..JOINTS {
                assert!((got[j] - lens[t][j]).abs() < 1e-9, "frame {t}, bone {j}");
            }
        }
        for t in (0..4).chain(12..n) {
            assert_eq!(out[t], joints[t], "frame {t}");
        }
        for t in 0..n {
            for j in [2usize, 5, 8, 11] {
                assert_eq!(out[t][j], joints[t][j], "the right leg, frame {t}");
            }
        }
        // every foot far above the floor: nothing to lift
        let high: Vec<Joints> = joints
            .iter()
            .map(|p| p.map(|q| [q[0], q[1] + 1.0, q[2]]))
            .collect();
        let mut same = high.clone();
        lift_swings(&mut same, &ch, &given, &lens, level, &[vec![], vec![]]);
        assert_eq!(same, high);
    }

    /// The Python reference's case (`test_output.py::
    /// test_steps_are_cut_between_two_keyframes_whose_feet_stand_apart`): its ball track
    /// and its windows.
    #[test]
    fn steps_are_cut_between_two_keyframes_whose_feet_stand_apart() {
        let n = 60;
        let bump = |t: f64, c: f64| (-0.5 * ((t - c) / 2.0).powi(2)).exp();
        let speed: Vec<f64> = (0..n)
            .map(|t| bump(t as f64, 17.2) + bump(t as f64, 41.3))
            .collect();
        let total: f64 = speed.iter().sum();
        let mut joints = vec![[[0.0; 3]; JOINTS]; n];
        let mut run = 0.0;
        for (t, v) in speed.iter().enumerate() {
            run += v;
            joints[t][10][0] = 2.0 * run / total; // the left ball: 2 m forward in two bursts
        }
        let mut contact = vec![[0.0, 1.0, 0.0, 1.0]; n];
        let mut given = vec![false; n];
        given[5] = true;
        given[55] = true;
        // step_count: the Python test's cases
        for (d, frames, n) in [
            (2.0, 50, 2),
            (2.0, 120, 6),
            (0.9, 120, 3),
            (4.0, 30, 3),
            (0.5, 120, 0),
            (0.17, 169, 0),
        ] {
            assert_eq!(step_count(d, frames), n, "{d} m over {frames} frames");
        }
        let want = vec![vec![(13, 21), (37, 45)], vec![]];
        assert_eq!(steps(&contact, &joints, &given), want);
        // a given frame just next to the span counts
        for t in (0..5).chain(56..n) {
            contact[t][1] = 0.0;
        }
        assert_eq!(steps(&contact, &joints, &given), want);
        // two given frames closer than STEP_MIN: none
        let mut close = vec![false; n];
        close[5] = true;
        close[9] = true;
        assert_eq!(steps(&contact, &joints, &close), vec![vec![], vec![]]);
        // two given frames in two spans: none
        for c in &mut contact[28..32] {
            c[1] = 0.0;
        }
        assert_eq!(steps(&contact, &joints, &given), vec![vec![], vec![]]);
        // carve: both joints of a foot out of contact in its steps
        let carved = carve(&vec![[1.0; 4]; n], &[vec![(13, 21)], vec![(2, 5)]]);
        for (t, c) in carved.iter().enumerate() {
            let left = if (13..21).contains(&t) { 0.0 } else { 1.0 };
            let right = if (2..5).contains(&t) { 0.0 } else { 1.0 };
            assert_eq!(*c, [left, left, right, right], "frame {t}");
        }
    }

    #[test]
    fn a_foot_planted_at_two_keyframes_apart_steps_instead_of_gliding() {
        let n = 41;
        let level = -0.05;
        let reference = bone_lengths(&REFERENCE_SKELETON);
        let lens = vec![reference; n];
        // the bent-leg pose sliding 1 cm/frame along X, its left ball on the floor
        let base = bent_pose([0.0, 0.95, 0.0]);
        let drop = level - base[10][1];
        let joints: Vec<Joints> = (0..n)
            .map(|t| bent_pose([0.01 * t as f64, 0.95 + drop, 0.0]))
            .collect();
        let mut given = vec![false; n];
        given[5] = true;
        given[35] = true;
        let contact = vec![[0.0, 1.0, 0.0, 0.0]; n]; // the left ball in contact throughout
        let found = steps(&contact, &joints, &given);
        assert_eq!(found[0].len(), 1);
        assert!(found[1].is_empty());
        let (lo, hi) = found[0][0];
        assert!(
            hi - lo == STEP_FRAMES as usize && lo >= 6 && hi <= 34,
            "{lo}..{hi}"
        );
        let mut out = lock_feet(&joints, &carve(&contact, &found), &given, &lens);
        lift_swings(&mut out, &contact, &given, &lens, level, &found);
        let held = |t: usize, k: usize| {
            (out[t][10][0] - joints[k][10][0]).abs() < 1e-9
                && (out[t][10][2] - joints[k][10][2]).abs() < 1e-9
        };
        assert!(
            (6..lo).all(|t| held(t, 5)),
            "held at the first keyframe's ball"
        );
        assert!((hi..35).all(|t| held(t, 35)), "held at the second's");
        assert!(
            (lo..=hi).all(|t| out[t][10][0] > out[t - 1][10][0]),
            "the step goes forward all the way"
        );
        for (t, p) in out.iter().enumerate().take(hi).skip(lo) {
            let u = (t - lo + 1) as f64 / (hi - lo + 1) as f64;
            let want = level + SWING_CLEARANCE * (std::f64::consts::PI * u).sin();
            assert!(p[10][1] >= want - 1e-6, "frame {t} lifted");
        }
        for t in [5, 35] {
            assert_eq!(out[t], joints[t], "a given frame is never moved");
        }
        for p in &out[6..35] {
            let l = pose_bone_lengths(p);
            for j in 1..JOINTS {
                assert!((l[j] - reference[j]).abs() < 1e-9, "bone {j}");
            }
        }
        // without the steps the ball glides on the keyframes' line
        let glide = lock_feet(&joints, &contact, &given, &lens);
        let mid = 0.5 * (joints[5][10][0] + joints[35][10][0]);
        assert!((glide[20][10][0] - mid).abs() < 1e-9);
        assert!((6..35).any(|t| (out[t][10][0] - glide[t][10][0]).abs() > 0.1));
    }

    #[test]
    fn a_joint_near_the_floor_is_in_contact_whatever_its_channel() {
        let h = [0.12f32, 0.05, 0.12, 0.05];
        let floor = -0.1;
        let mut p = bent_pose([0.0, 0.95, 0.0]);
        // left ankle 11 cm, left ball 4 cm, right ankle 13 cm, right ball 6 cm above
        for (j, y) in [(7usize, 0.11), (10, 0.04), (8, 0.13), (11, 0.06)] {
            p[j][1] = floor + y;
        }
        let c = contacts(&[[0.2, 0.3, 0.4, 0.7]], &[p], floor, &h);
        assert_eq!(c, vec![[1.0, 1.0, 0.4, 0.7]]);
        // the same pose 1 m higher: only the channels count
        for q in p.iter_mut() {
            q[1] += 1.0;
        }
        assert_eq!(
            contacts(&[[0.2, 0.3, 0.4, 0.7]], &[p], floor, &h),
            vec![[0.2, 0.3, 0.4, 0.7]]
        );
    }
}
