//! File formats a motion is returned in besides JSON arrays: BVH (`bvh`) for
//! Blender, Maya and MotionBuilder, binary glTF (`glb`, `glb_bones`) for Unity, Unreal
//! and the web. Each writer turns a sample's joints, rotations and skeleton offsets
//! (`crate::skeleton`'s layout) into the file's bytes.

pub mod bvh;
pub mod glb;

use crate::request::{Offsets, Pose, Rotations};

/// Offsets that change by less than this (m) over the motion count as one skeleton.
pub const SKELETON_TOLERANCE: f64 = 1e-6;

/// Whether the skeleton changes over the motion (then every joint's offset is animated
/// too); an error naming `writer` when the three arrays are empty or of different lengths.
fn check_motion(
    writer: &str,
    joints: &[Pose],
    rotations: &[Rotations],
    offsets: &[Offsets],
) -> Result<bool, String> {
    let n = joints.len();
    if n == 0 || rotations.len() != n || offsets.len() != n {
        return Err(format!(
            "{writer}: {n} frames of joints, {} of rotations, {} of offsets",
            rotations.len(),
            offsets.len()
        ));
    }
    Ok(offsets.iter().any(|o| {
        o.iter().zip(offsets[0].iter()).any(|(a, b)| {
            (0..3).any(|c| (f64::from(a[c]) - f64::from(b[c])).abs() > SKELETON_TOLERANCE)
        })
    }))
}
