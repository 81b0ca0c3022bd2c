//! File formats a motion is returned in besides JSON arrays: BVH (`bvh`) for
//! Blender, Maya and MotionBuilder, binary glTF (`glb`, `glb_bones`) for Unity, Unreal
//! and the web. Each writer turns a sample's joints, rotations and skeleton offsets
//! (`crate::skeleton`'s layout) into the file's bytes.

pub mod bvh;
pub mod glb;
