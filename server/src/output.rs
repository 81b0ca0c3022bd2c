//! From generated features to the joints and rotations a user gets: the output stages
//! in order (docs/contract.md section 7; the Python reference is `models/pmg/output.py`).
//!
//! 1. [`decode`](crate::decode): root yaw, XZ and height from the velocity channels,
//!    anchored to the given frames; joints from ric, smoothed over time
//!    ([`smooth`](crate::smooth)); then [`trust`](crate::trust): as far as the model
//!    does not carry the keyframes' poses on, its poses give way to the keyframes' (their
//!    interpolation between two, beyond the ends the keyframe's own pose while the body
//!    stays near it); then, with the request's self-check
//!    ([`selfcheck`](crate::selfcheck)), every generated frame moved by `1 - trust`
//!    toward the keyframes' interpolation;
//! 2. [`skeleton`](crate::skeleton): IK to joint rotations, FK on the keyframes'
//!    offsets (the reference skeleton without keyframes);
//! 3. [`footlock`](crate::footlock): feet pinned while in contact: the contact
//!    channels, or a foot joint within the bundle's contact height of the floor outside
//!    the channels' swings (the request's `foot_lock`), on the bone lengths of those
//!    offsets; then each foot raised in its swings to clear the floor;
//! 4. [`floor`](crate::floor): the body lifted where a foot is below the floor, and a
//!    foot still below it next to a given frame (where the lift fades) raised by leg IK;
//! 5. given frames set to the given poses exactly (the stages above reproduce them to
//!    round-off; this makes it exact);
//! 6. the placement ([`Canonical::placement`]) to world space, and the rotations of the
//!    final world joints (IK again).
//!
//! The engine runs this for the result (every frame) and for each stage event (the
//! frames obtained so far, `known`), so both go through one function. The per-frame
//! offsets come out with the joints and rotations: with them the rotations rebuild the
//! joints (FK), which is what a BVH or glTF export needs.

use crate::decode::{self, Joints};
use crate::floor;
use crate::footlock;
use crate::motion::{Canonical, FEATURE_DIM, JOINTS};
use crate::request::{Pose, Rotations};
use crate::selfcheck;
use crate::skeleton;
use crate::trust;

/// First of the 4 foot-contact dims (left ankle, left foot, right ankle, right foot).
const CONTACTS: usize = 263;

/// What the output stages make of a motion's features.
#[derive(Debug, Clone, PartialEq)]
pub struct Output {
    /// World-space joints per frame (frames outside `known` are 0).
    pub joints: Vec<Pose>,
    /// Rotations per frame, the layout of [`skeleton`] (identity outside `known`).
    pub rotations: Vec<Rotations>,
    /// The skeleton of each frame (every frame, `known` or not): per joint its offset
    /// from its parent in the parent's frame, metres, the layout of [`skeleton`].
    pub offsets: Vec<[[f32; 3]; JOINTS]>,
    /// The map from canonical to world joints that was used.
    pub placement: Canonical,
}

/// Canonical joints (stages 1-5) of raw (de-normalized) features `[n * 267]`; `given`
/// marks the given frames, `known` the frames to process (frames outside are 0);
/// `stages` the request's foot lock and self-check trust; `contact_height` is the
/// bundle's (manifest `keyframe.contact_height`).
pub fn canonical_joints(
    raw: &[f32],
    given: &[bool],
    known: &[bool],
    stages: Stages,
    contact_height: &[f32; 4],
) -> Vec<Joints> {
    canonical(raw, given, known, stages, contact_height).0
}

/// `(canonical joints, offsets)` per frame: [`canonical_joints`] and the skeleton it
/// rebuilt them on.
fn canonical(
    raw: &[f32],
    given: &[bool],
    known: &[bool],
    stages: Stages,
    contact_height: &[f32; 4],
) -> (Vec<Joints>, Vec<skeleton::Offsets>) {
    let n = given.len();
    let mut decoded = decode::decode_joints(raw, given, known);
    trust::trust_poses(raw, &mut decoded, given, known);
    selfcheck::blend(&mut decoded, given, known, stages.trust);
    let keyframes: Vec<(usize, Joints)> = (0..n)
        .filter(|&t| given[t])
        .map(|t| (t, decoded[t]))
        .collect();
    let offsets = skeleton::frame_offsets(n, &keyframes);
    let lengths: Vec<skeleton::Lengths> = offsets.iter().map(skeleton::bone_lengths).collect();
    let level = floor::floor_level(keyframes.iter().map(|(_, p)| p));
    let mut out = vec![[[0.0; 3]; JOINTS]; n];
    for (lo, hi) in decode::runs(known) {
        let rigid: Vec<Joints> = (lo..hi)
            .map(|t| skeleton::rebuild(&decoded[t], &offsets[t]).0)
            .collect();
        let mut run = if stages.foot_lock {
            let channels: Vec<[f64; 4]> = (lo..hi)
                .map(|t| {
                    let f = &raw[t * FEATURE_DIM + CONTACTS..t * FEATURE_DIM + CONTACTS + 4];
                    std::array::from_fn(|i| f[i] as f64)
                })
                .collect();
            let contact = footlock::contacts(&channels, &rigid, level, contact_height);
            let steps = footlock::steps(&contact, &rigid, &given[lo..hi]);
            let mut locked = footlock::lock_feet(
                &rigid,
                &footlock::carve(&contact, &steps),
                &given[lo..hi],
                &lengths[lo..hi],
            );
            footlock::lift_swings(
                &mut locked,
                &channels,
                &given[lo..hi],
                &lengths[lo..hi],
                level,
                &steps,
            );
            locked
        } else {
            rigid
        };
        floor::lift(&mut run, &given[lo..hi], level);
        floor::plant(&mut run, &given[lo..hi], level, &lengths[lo..hi]);
        out[lo..hi].copy_from_slice(&run);
    }
    for (t, &g) in given.iter().enumerate() {
        if g {
            out[t] = decoded[t];
        }
    }
    (out, offsets)
}

fn to_f32(p: &Joints) -> Pose {
    std::array::from_fn(|j| [p[j][0] as f32, p[j][1] as f32, p[j][2] as f32])
}

fn to_f64(p: &Pose) -> Joints {
    std::array::from_fn(|j| [p[j][0] as f64, p[j][1] as f64, p[j][2] as f64])
}

/// What the output stages are asked to do besides the features: the request's
/// `foot_lock` and the self-check's `trust` (1: the model's motion as it is).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stages {
    pub foot_lock: bool,
    pub trust: f64,
}

impl Stages {
    /// The model's motion as it is (no self-check), feet locked or not.
    pub fn as_is(foot_lock: bool) -> Stages {
        Stages {
            foot_lock,
            trust: 1.0,
        }
    }
}

/// World joints, rotations and offsets of raw canonical features `[n * 267]`.
/// `transform` is the keyframes' canonical transform; `placement`, when given, overrides
/// the one derived here (with keyframes `transform`; with none, frame 0 of the canonical
/// joints at the XZ origin facing +Z, so frame 0 must be known then).
pub fn output(
    raw: &[f32],
    given: &[bool],
    known: &[bool],
    transform: &Canonical,
    stages: Stages,
    contact_height: &[f32; 4],
    placement: Option<Canonical>,
) -> Output {
    let (canon, offsets) = canonical(raw, given, known, stages, contact_height);
    let placement = placement.unwrap_or_else(|| {
        // the first frame as the f32 joints it would be returned as
        let first = canon.first().map(|p| to_f64(&to_f32(p)));
        transform.placement(given.contains(&true), &first.unwrap_or([[0.0; 3]; JOINTS]))
    });
    let mut joints = Vec::with_capacity(canon.len());
    let mut rotations = Vec::with_capacity(canon.len());
    for (p, &k) in canon.iter().zip(known) {
        if !k {
            joints.push([[0.0; 3]; JOINTS]);
            rotations.push([[1.0, 0.0, 0.0, 0.0]; JOINTS]);
            continue;
        }
        let world = to_f32(&std::array::from_fn(|j| placement.to_world(p[j])));
        let q = skeleton::inverse_kinematics(&to_f64(&world));
        joints.push(world);
        rotations.push(std::array::from_fn(|j| {
            [
                q[j][0] as f32,
                q[j][1] as f32,
                q[j][2] as f32,
                q[j][3] as f32,
            ]
        }));
    }
    Output {
        joints,
        rotations,
        offsets: offsets.iter().map(to_f32).collect(),
        placement,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::motion::{raw_frame_from_canonical, GIVEN_MASK};
    use crate::skeleton::tests::rigid_pose;
    use crate::skeleton::{
        bone_lengths, forward_kinematics, pose_bone_lengths, skeleton_offsets, REFERENCE_SKELETON,
    };

    /// The default bundle's contact heights (ankle, ball of the foot, per side).
    const H: [f32; 4] = [0.12, 0.05, 0.12, 0.05];

    /// Raw features of `n` frames walking +Z at 3 cm/frame with the reference skeleton,
    /// its ric the pose's, contacts off; the given frames carry only their given dims.
    fn walk(n: usize, given: &[usize]) -> (Vec<f32>, Vec<Joints>) {
        let mut raw = vec![0.0f32; n * FEATURE_DIM];
        let mut poses = Vec::new();
        for t in 0..n {
            let p = rigid_pose(0.0, [0.0, 0.95, 0.03 * t as f64]);
            let f = raw_frame_from_canonical(&p, &[0.0; 4]);
            let row = &mut raw[t * FEATURE_DIM..(t + 1) * FEATURE_DIM];
            for (d, v) in row.iter_mut().enumerate() {
                if given.contains(&t) && !GIVEN_MASK[d] {
                    continue; // a given frame's other dims are the mean, here 0
                }
                *v = f[d] as f32;
            }
            if !given.contains(&t) {
                // 3 cm/frame along +Z, in the facing frame of the pose's own yaw
                let v = crate::motion::rot_y([0.0, 0.0, 0.03], -f[0]);
                row[decode::ROOT_LIN_VEL] = v[0] as f32;
                row[decode::ROOT_LIN_VEL + 1] = v[2] as f32;
                row[decode::ROOT_HEIGHT] = 0.95;
                row[0] = 0.7; // absolute channels of generated frames: never read
                row[1] = -4.0;
            }
            poses.push(p);
        }
        (raw, poses)
    }

    #[test]
    fn given_frames_are_exact_and_bones_rigid() {
        let n = 20;
        let (raw, poses) = walk(n, &[3, 15]);
        let given: Vec<bool> = (0..n).map(|t| t == 3 || t == 15).collect();
        let t = Canonical {
            yaw: 0.4,
            shift_x: 1.0,
            shift_z: -2.0,
        };
        // contact heights 0: with the channels off no foot is locked, every frame is the walk's
        for foot_lock in [true, false] {
            let out = output(
                &raw,
                &given,
                &[true; 20],
                &t,
                Stages::as_is(foot_lock),
                &[0.0; 4],
                None,
            );
            assert_eq!(out.placement, t, "with keyframes, their transform");
            for (f, pose) in poses.iter().enumerate() {
                let want: Pose = to_f32(&std::array::from_fn(|j| t.to_world(pose[j])));
                let e = crate::motion::max_joint_error(&out.joints[f], &want);
                assert!(e < 1e-5, "frame {f}: {e}");
                // the keyframes' skeleton (here the reference one) on every frame
                let off = to_f64(&out.offsets[f]);
                let l = pose_bone_lengths(&to_f64(&out.joints[f]));
                let want = bone_lengths(&REFERENCE_SKELETON);
                for j in 1..JOINTS {
                    assert!((l[j] - want[j]).abs() < 1e-5, "{f} {j}");
                    let d = skeleton::sub(off[j], REFERENCE_SKELETON[j]);
                    assert!(skeleton::norm(d) < 1e-6, "offset {f} {j}");
                }
                let rigid = skeleton_offsets(&to_f64(&out.joints[f]));
                assert!(rigid
                    .iter()
                    .zip(&off)
                    .all(|(a, b)| skeleton::norm(skeleton::sub(*a, *b)) < 1e-5));
                // the rotations rebuild the joints on the offsets
                let q: skeleton::Quats =
                    std::array::from_fn(|j| std::array::from_fn(|i| out.rotations[f][j][i] as f64));
                let back = forward_kinematics(&q, to_f64(&out.joints[f])[0], &off);
                let e = crate::motion::max_joint_error(&to_f32(&back), &out.joints[f]);
                assert!(e < 1e-5, "FK of the rotations, frame {f}: {e}");
            }
        }
    }

    #[test]
    fn text_only_starts_at_the_origin_facing_z() {
        let n = 8;
        let (mut raw, _) = walk(n, &[]);
        for t in 0..n {
            raw[t * FEATURE_DIM + decode::ROOT_ROT_VEL] = 0.05; // turning
        }
        let out = output(
            &raw,
            &[false; 8],
            &[true; 8],
            &Canonical::IDENTITY,
            Stages::as_is(true),
            &H,
            None,
        );
        let root = out.joints[0][0];
        assert!(root[0].abs() < 1e-6 && root[2].abs() < 1e-6, "{root:?}");
        let yaw = crate::motion::facing_yaw(&to_f64(&out.joints[0]));
        assert!(yaw.abs() < 1e-5, "faces +Z: {yaw}");
        // and it travels: 7 steps of 3 cm
        let last = out.joints[n - 1][0];
        let d = (last[0] * last[0] + last[2] * last[2]).sqrt();
        assert!(d > 0.15 && d < 0.22, "{d}");
    }

    #[test]
    fn unknown_frames_are_zero_and_known_runs_decode_alone() {
        let n = 12;
        let (raw, _) = walk(n, &[2]);
        let given: Vec<bool> = (0..n).map(|t| t == 2).collect();
        let known: Vec<bool> = (0..n).map(|t| !(5..9).contains(&t)).collect();
        let t = Canonical::IDENTITY;
        // contact heights 0: no foot is locked (a lock span's pin is its mean, which
        // differs between a run and the whole motion)
        let part = output(
            &raw,
            &given,
            &known,
            &t,
            Stages::as_is(true),
            &[0.0; 4],
            Some(t),
        );
        let full = output(
            &raw,
            &given,
            &[true; 12],
            &t,
            Stages::as_is(true),
            &[0.0; 4],
            Some(t),
        );
        assert_eq!(part.joints[6], [[0.0; 3]; JOINTS]);
        assert_eq!(part.rotations[6], [[1.0, 0.0, 0.0, 0.0]; JOINTS]);
        // frames 0..5 lie on the run that holds the given frame: as in the full motion
        for f in 0..5 {
            assert!(crate::motion::max_joint_error(&part.joints[f], &full.joints[f]) < 1e-5);
        }
        // frames 9..12 have no given frame: they start at the origin
        assert!(part.joints[9][0][0].abs() < 1e-6 && part.joints[9][0][2].abs() < 1e-6);
    }
}
