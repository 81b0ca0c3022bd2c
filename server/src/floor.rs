//! Floor (docs/contract.md section 7, step 4; the Python reference is
//! `models/pmg/floor.py`): generated feet do not sink below the floor.
//!
//! The root height comes from the model's height channel, shifted to meet the
//! keyframes ([`decode`](crate::decode)); the legs come from the model's pose. When the
//! two disagree (a keyframe crouches deeper than the model does, a character stands on
//! bent knees where the model's legs are straight) the feet go through the floor. This
//! stage lifts the whole body by what the lowest foot joint lacks, smoothly:
//!
//! 1. the floor is y = 0, or the lowest foot joint of the given frames when that is
//!    lower (a user's character on a lower floor is not lifted onto ours);
//! 2. per frame of a run, the sink `d[t] = max(0, floor - min y of the ankles and balls
//!    of the feet)`;
//! 3. its running maximum over `t - WINDOW ..= t + WINDOW` (cut at the run), then the
//!    running mean of that over the same window: a lift that covers the sink and
//!    changes slowly;
//! 4. the lift fades in from the given frames, `min(1, distance to the nearest given
//!    frame / FADE)`, so keyframes stay where they are and the motion does not jump
//!    next to them; every joint's y is raised by the faded lift.
//!
//! 5. ([`plant`]) a generated frame's foot still under the floor (next to a given frame,
//!    where the lift fades out) is raised by leg IK: the ankle to the floor
//!    ([`two_bone_ik`], the knee bending in its own plane), the ball of the foot
//!    re-aimed at its own point raised to the floor, at its bone's length and no lower
//!    than the floor while the bone reaches it (the figures are in `pmg.floor.plant`).
//!
//! It runs last, after the rigid skeleton and the foot lock: the lock re-aims a foot
//! bone when it pins the ankle and the ball of the foot apart, and that can take the
//! ball under the floor. A lift is vertical, so a pinned foot stays pinned.

use crate::decode::{Joints, FADE};
use crate::footlock::{aim_foot, two_bone_ik, LEGS};
use crate::skeleton::{add, sub, Lengths};
use crate::smooth::{self, windowed};

/// The ankles and balls of the feet.
pub const FEET: [usize; 4] = [7, 8, 10, 11];
/// Frames each side of the lift's running maximum and mean.
pub const WINDOW: usize = 5;

/// The lowest foot joint of a pose.
fn lowest_foot(p: &Joints) -> f64 {
    FEET.iter().map(|&j| p[j][1]).fold(f64::INFINITY, f64::min)
}

/// The floor's height: 0, or the lowest foot joint of the given poses when that is lower.
pub fn floor_level<'a>(keyframes: impl IntoIterator<Item = &'a Joints>) -> f64 {
    keyframes.into_iter().map(lowest_foot).fold(0.0, f64::min)
}

/// Raises the joints of one run where a foot is below `floor`; given frames (weight
/// 0) do not move.
pub fn lift(joints: &mut [Joints], given: &[bool], floor: f64) {
    let sink: Vec<f64> = joints
        .iter()
        .map(|p| (floor - lowest_foot(p)).max(0.0))
        .collect();
    let envelope = windowed(&sink, WINDOW, |w| {
        w.iter().copied().fold(f64::NEG_INFINITY, f64::max)
    });
    let up = windowed(&envelope, WINDOW, smooth::mean);
    let anchors: Vec<usize> = (0..given.len()).filter(|&t| given[t]).collect();
    for (t, p) in joints.iter_mut().enumerate() {
        let fade = anchors
            .iter()
            .map(|&a| a.abs_diff(t))
            .min()
            .map_or(1.0, |d| (d as f64 / FADE as f64).min(1.0));
        for joint in p.iter_mut() {
            joint[1] += up[t] * fade;
        }
    }
}

/// The ball of the foot at `length` from `ankle`, aimed at `target`, and no lower than
/// `floor` while the bone reaches it (the foot then lies flat on the floor, its heading
/// that of the aim, else of the `old` foot bone, else +Z).
fn ball(ankle: [f64; 3], target: [f64; 3], old: [f64; 3], length: f64, floor: f64) -> [f64; 3] {
    let f = sub(aim_foot(ankle, target, sub(old, ankle), length), ankle);
    if ankle[1] + f[1] >= floor {
        return add(ankle, f);
    }
    let h = (floor - ankle[1]).clamp(-length, length);
    let o = sub(old, ankle);
    let xz = [[f[0], f[2]], [o[0], o[2]]]
        .into_iter()
        .find(|d| d[0].hypot(d[1]) > 1e-9)
        .unwrap_or([0.0, 1.0]);
    let r = (length * length - h * h).max(0.0).sqrt() / xz[0].hypot(xz[1]);
    [ankle[0] + xz[0] * r, ankle[1] + h, ankle[2] + xz[1] * r]
}

/// Raises by leg IK each generated frame's foot that is still below `floor` after
/// [`lift`]: the ankle to the floor, the ball of the foot re-aimed (module doc, step 5).
/// `lengths`: the bone lengths per frame. Given frames, and feet on or above the floor,
/// do not move.
pub fn plant(joints: &mut [Joints], given: &[bool], floor: f64, lengths: &[Lengths]) {
    for (t, p) in joints.iter_mut().enumerate() {
        if given[t] {
            continue;
        }
        for (hip, knee, ankle, foot, _, _) in LEGS {
            if p[ankle][1].min(p[foot][1]) >= floor {
                continue;
            }
            let (mut ta, mut tf) = (p[ankle], p[foot]);
            ta[1] = ta[1].max(floor);
            tf[1] = tf[1].max(floor);
            let l = &lengths[t];
            let (k, a) = two_bone_ik(p[hip], p[knee], ta, l[knee], l[ankle]);
            p[foot] = ball(a, tf, p[foot], l[foot], floor);
            p[knee] = k;
            p[ankle] = a;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn standing(n: usize) -> Vec<Joints> {
        (0..n)
            .map(|_| std::array::from_fn(|j| [0.1 * j as f64, 0.2 - 0.05 * j as f64, 0.0]))
            .collect()
    }

    #[test]
    fn sinking_feet_are_lifted_and_keyframes_stay() {
        let n = 40;
        let mut p = standing(n);
        let floor_at = lowest_foot(&p[0]);
        for f in p.iter_mut() {
            for j in f.iter_mut() {
                j[1] -= floor_at;
            }
        }
        for f in &mut p[10..25] {
            for j in f.iter_mut() {
                j[1] -= 0.08;
            }
        }
        let before = p.clone();
        let mut given = vec![false; n];
        given[0] = true;
        lift(&mut p, &given, 0.0);
        assert_eq!(p[0], before[0]);
        for (t, f) in p.iter().enumerate().take(25).skip(FADE) {
            assert!(lowest_foot(f) > -1e-9, "frame {t}: {}", lowest_foot(f));
        }
        for t in 0..n {
            let d = p[t][0][1] - before[t][0][1];
            assert!((0.0..=0.08 + 1e-12).contains(&d));
            for j in 0..22 {
                assert!((p[t][j][1] - before[t][j][1] - d).abs() < 1e-12);
                assert_eq!(p[t][j][0], before[t][j][0]);
                assert_eq!(p[t][j][2], before[t][j][2]);
            }
        }
        // above the floor nothing moves
        let mut high = before.clone();
        for f in high.iter_mut() {
            for j in f.iter_mut() {
                j[1] += 0.1;
            }
        }
        let want = high.clone();
        lift(&mut high, &given, 0.0);
        assert_eq!(high, want);
    }

    #[test]
    fn a_foot_still_under_the_floor_next_to_a_keyframe_is_raised_by_leg_ik() {
        use crate::footlock::LEGS;
        use crate::skeleton::tests::rigid_pose;
        use crate::skeleton::{pose_bone_lengths, skeleton_offsets};
        let n = 30;
        let mut pose = rigid_pose(0.4, [0.0, 0.0, 0.0]);
        let low = pose.iter().map(|j| j[1]).fold(f64::INFINITY, f64::min);
        for j in pose.iter_mut() {
            j[1] -= low;
        }
        let mut p = vec![pose; n];
        for f in &mut p[10..25] {
            for j in f.iter_mut() {
                j[1] -= 0.08; // the body sinks 8 cm right after the keyframe at frame 9
            }
        }
        let mut given = vec![false; n];
        given[0] = true;
        given[9] = true;
        let lengths = vec![pose_bone_lengths(&pose); n];
        lift(&mut p, &given, 0.0);
        let lifted = p.clone();
        assert!(lowest_foot(&lifted[11]) < -0.03); // where the lift fades in
        plant(&mut p, &given, 0.0, &lengths);
        let legs: Vec<usize> = LEGS.iter().flat_map(|l| [l.1, l.2, l.3]).collect();
        for t in 0..n {
            assert!(
                lowest_foot(&p[t]) > -1e-9,
                "frame {t}: {}",
                lowest_foot(&p[t])
            );
            let (a, b) = (skeleton_offsets(&p[t]), skeleton_offsets(&pose));
            for j in 0..22 {
                for c in 0..3 {
                    assert!((a[j][c] - b[j][c]).abs() < 1e-9, "frame {t} joint {j}");
                }
                if !legs.contains(&j) || given[t] || lowest_foot(&lifted[t]) >= 0.0 {
                    assert_eq!(p[t][j], lifted[t][j], "frame {t} joint {j} moved");
                }
            }
        }
    }

    #[test]
    fn the_floor_is_zero_or_the_keyframes_lowest_foot() {
        let p = standing(2);
        let low = lowest_foot(&p[0]);
        assert!(low < 0.0);
        assert_eq!(floor_level(&p), low);
        assert_eq!(floor_level(&[] as &[Joints]), 0.0);
        let mut up = p[0];
        for j in up.iter_mut() {
            j[1] += 5.0;
        }
        assert_eq!(floor_level([&up]), 0.0);
    }
}
