//! Binary glTF 2.0 (`formats: ["glb"]` / `["glb_bones"]`) of the service's motions, for
//! Unity, Unreal, Blender and three.js. The twin of Python's `pmg.gltf_writer`, which
//! says why each choice was made.
//!
//! The joints are a node hierarchy (BVH names) in the rest pose, where every rotation is
//! identity and a node's translation is its offset; one animation carries each joint's
//! local rotation and the root's translation, one key per frame, `LINEAR` (and every
//! joint's translation when the skeleton changes over the motion). `glb` adds a skin and a
//! box per bone bound to the joint that moves it, so that any viewer shows a figure.

use super::bvh::BVH_NAMES;
use crate::request::{Offsets, Pose, Rotations};
use crate::skeleton::{PARENTS, REST_DIRECTIONS};
use serde_json::{json, Value};

const BONE_HALF_WIDTH: f64 = 0.025;
const HEAD_HALF_WIDTH: f64 = 0.06;
const HEAD: usize = 15;
const LEAVES: [usize; 5] = [10, 11, 15, 20, 21];

const FLOAT: u32 = 5126;
const USHORT: u32 = 5123;
const UBYTE: u32 = 5121;
const ARRAY_BUFFER: u32 = 34962;
const ELEMENT_ARRAY_BUFFER: u32 = 34963;

/// The BIN chunk with its bufferViews and accessors, each view 4-byte aligned.
#[derive(Default)]
struct Buffer {
    data: Vec<u8>,
    views: Vec<Value>,
    accessors: Vec<Value>,
}

impl Buffer {
    /// Adds `count` elements of `kind` (`bytes` already little-endian); `minmax` gives
    /// the per-component bounds of float data (glTF requires them for POSITION and times).
    fn add(
        &mut self,
        bytes: &[u8],
        count: usize,
        component: u32,
        kind: &str,
        target: Option<u32>,
        minmax: Option<(Vec<f32>, Vec<f32>)>,
    ) -> usize {
        while !self.data.len().is_multiple_of(4) {
            self.data.push(0);
        }
        let mut view =
            json!({"buffer": 0, "byteOffset": self.data.len(), "byteLength": bytes.len()});
        if let Some(t) = target {
            view["target"] = json!(t);
        }
        self.data.extend_from_slice(bytes);
        self.views.push(view);
        let mut acc = json!({
            "bufferView": self.views.len() - 1,
            "componentType": component,
            "count": count,
            "type": kind,
        });
        if let Some((lo, hi)) = minmax {
            acc["min"] = json!(lo.iter().map(|&v| f64::from(v)).collect::<Vec<_>>());
            acc["max"] = json!(hi.iter().map(|&v| f64::from(v)).collect::<Vec<_>>());
        }
        self.accessors.push(acc);
        self.accessors.len() - 1
    }

    fn add_floats(
        &mut self,
        rows: &[Vec<f32>],
        kind: &str,
        target: Option<u32>,
        minmax: bool,
    ) -> usize {
        let width = rows.first().map_or(0, Vec::len);
        let bytes: Vec<u8> = rows
            .iter()
            .flatten()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let bounds = minmax.then(|| {
            let mut lo = vec![f32::INFINITY; width];
            let mut hi = vec![f32::NEG_INFINITY; width];
            for r in rows {
                for (c, &v) in r.iter().enumerate() {
                    lo[c] = lo[c].min(v);
                    hi[c] = hi[c].max(v);
                }
            }
            (lo, hi)
        });
        self.add(&bytes, rows.len(), FLOAT, kind, target, bounds)
    }
}

fn add3(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

/// World positions of the rest pose, root at the origin.
fn rest_positions(offsets: &Offsets) -> [[f64; 3]; 22] {
    let mut p = [[0.0; 3]; 22];
    for j in 1..22 {
        p[j] = add3(p[PARENTS[j]], offsets[j].map(f64::from));
    }
    p
}

/// (vertex positions, joint of each vertex, triangle indices) of one box per bone.
fn bone_mesh(offsets: &Offsets, at: [f64; 3]) -> (Vec<Vec<f32>>, Vec<u8>, Vec<u16>) {
    let rest = rest_positions(offsets);
    let mut segs: Vec<(usize, [f64; 3], [f64; 3], f64)> = (1..22)
        .map(|c| (PARENTS[c], rest[PARENTS[c]], rest[c], BONE_HALF_WIDTH))
        .collect();
    for leaf in LEAVES {
        let o = offsets[leaf].map(f64::from);
        let len =
            (o[0] * o[0] + o[1] * o[1] + o[2] * o[2]).sqrt() * if leaf == HEAD { 1.0 } else { 0.5 };
        let w = if leaf == HEAD {
            HEAD_HALF_WIDTH
        } else {
            BONE_HALF_WIDTH
        };
        let end = add3(rest[leaf], REST_DIRECTIONS[leaf].map(|d| d * len));
        segs.push((leaf, rest[leaf], end, w));
    }
    let (mut pos, mut jnt, mut idx) = (Vec::new(), Vec::new(), Vec::new());
    let quads = [
        [0, 3, 2, 1],
        [4, 5, 6, 7],
        [0, 1, 5, 4],
        [1, 2, 6, 5],
        [2, 3, 7, 6],
        [3, 0, 4, 7],
    ];
    for (joint, a, b, w) in segs {
        let d = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
        let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        let d = if len > 1e-9 {
            d.map(|x| x / len)
        } else {
            [0.0, 1.0, 0.0]
        };
        let r = if d[2].abs() < 0.9 {
            [0.0, 0.0, 1.0]
        } else {
            [1.0, 0.0, 0.0]
        };
        let u = crate::skeleton::cross(d, r);
        let un = crate::skeleton::norm(u);
        let u = u.map(|x| x / un);
        let v = crate::skeleton::cross(d, u);
        let base = pos.len() as u16;
        for end in [a, b] {
            for (su, sv) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
                let p: Vec<f32> = (0..3)
                    .map(|c| (at[c] + end[c] + w * (su * u[c] + sv * v[c])) as f32)
                    .collect();
                pos.push(p);
                jnt.push(joint as u8);
            }
        }
        for q in quads {
            idx.extend([q[0], q[1], q[2], q[0], q[2], q[3]].map(|i| base + i));
        }
    }
    (pos, jnt, idx)
}

/// The `.glb` bytes of one motion (world `joints`, only the root read; local
/// `rotations` (w, x, y, z); `offsets`), with the skin and mesh when `mesh`.
pub fn write_glb(
    joints: &[Pose],
    rotations: &[Rotations],
    offsets: &[Offsets],
    mesh: bool,
    fps: f64,
) -> Result<Vec<u8>, String> {
    let moving = super::check_motion("write_glb", joints, rotations, offsets)?;
    let n = joints.len();
    let mut buf = Buffer::default();
    let mut nodes: Vec<Value> = (0..22)
        .map(|j| {
            let t = if j == 0 { joints[0][0] } else { offsets[0][j] };
            let mut node = json!({"name": BVH_NAMES[j], "translation": t.map(f64::from)});
            let kids: Vec<usize> = (1..22).filter(|&c| PARENTS[c] == j).collect();
            if !kids.is_empty() {
                node["children"] = json!(kids);
            }
            node
        })
        .collect();

    let times: Vec<Vec<f32>> = (0..n).map(|t| vec![(t as f32) / (fps as f32)]).collect();
    let input = buf.add_floats(&times, "SCALAR", None, true);
    let mut samplers = Vec::new();
    let mut channels = Vec::new();
    let mut animate =
        |buf: &mut Buffer, node: usize, path: &str, rows: Vec<Vec<f32>>, kind: &str| {
            let output = buf.add_floats(&rows, kind, None, false);
            samplers.push(json!({"input": input, "output": output, "interpolation": "LINEAR"}));
            channels.push(
                json!({"sampler": samplers.len() - 1, "target": {"node": node, "path": path}}),
            );
        };
    for j in 0..22 {
        let rows = rotations
            .iter()
            .map(|r| vec![r[j][1], r[j][2], r[j][3], r[j][0]])
            .collect();
        animate(&mut buf, j, "rotation", rows, "VEC4");
    }
    animate(
        &mut buf,
        0,
        "translation",
        joints.iter().map(|p| p[0].to_vec()).collect(),
        "VEC3",
    );
    if moving {
        for j in 1..22 {
            animate(
                &mut buf,
                j,
                "translation",
                offsets.iter().map(|o| o[j].to_vec()).collect(),
                "VEC3",
            );
        }
    }

    let mut gltf = json!({
        "asset": {"version": "2.0", "generator": "pmg"},
        "scene": 0,
        "scenes": [{"name": "pmg motion", "nodes": [0]}],
        "animations": [{"name": "motion", "samplers": samplers, "channels": channels}],
    });
    if mesh {
        let root = joints[0][0].map(f64::from);
        let rest = rest_positions(&offsets[0]);
        // column-major 4x4: identity with the translation -rest in the last column
        let ibm: Vec<Vec<f32>> = rest
            .iter()
            .map(|p| {
                let mut m = vec![0.0f32; 16];
                for d in 0..4 {
                    m[d * 5] = 1.0;
                }
                for c in 0..3 {
                    m[12 + c] = -((p[c] + root[c]) as f32);
                }
                m
            })
            .collect();
        let ibm_acc = buf.add_floats(&ibm, "MAT4", None, false);
        let (pos, jnt, idx) = bone_mesh(&offsets[0], root);
        let joints4: Vec<u8> = jnt.iter().flat_map(|&j| [j, 0, 0, 0]).collect();
        let weights: Vec<Vec<f32>> = jnt.iter().map(|_| vec![1.0, 0.0, 0.0, 0.0]).collect();
        let position = buf.add_floats(&pos, "VEC3", Some(ARRAY_BUFFER), true);
        let joints0 = buf.add(&joints4, jnt.len(), UBYTE, "VEC4", Some(ARRAY_BUFFER), None);
        let weights0 = buf.add_floats(&weights, "VEC4", Some(ARRAY_BUFFER), false);
        let index_bytes: Vec<u8> = idx.iter().flat_map(|i| i.to_le_bytes()).collect();
        let indices = buf.add(
            &index_bytes,
            idx.len(),
            USHORT,
            "SCALAR",
            Some(ELEMENT_ARRAY_BUFFER),
            None,
        );
        gltf["materials"] = json!([{"name": "bone", "pbrMetallicRoughness": {
            "baseColorFactor": [0.85, 0.55, 0.25, 1.0], "metallicFactor": 0.0, "roughnessFactor": 0.8}}]);
        gltf["meshes"] = json!([{"name": "bones", "primitives": [{
            "attributes": {"POSITION": position, "JOINTS_0": joints0, "WEIGHTS_0": weights0},
            "indices": indices, "material": 0}]}]);
        gltf["skins"] = json!([{"name": "pmg skeleton", "joints": (0..22).collect::<Vec<_>>(),
            "skeleton": 0, "inverseBindMatrices": ibm_acc}]);
        nodes.push(json!({"name": "body", "mesh": 0, "skin": 0}));
        gltf["scenes"][0]["nodes"] = json!([0, 22]);
    }
    while !buf.data.len().is_multiple_of(4) {
        buf.data.push(0);
    }
    gltf["nodes"] = json!(nodes);
    gltf["buffers"] = json!([{"byteLength": buf.data.len()}]);
    gltf["bufferViews"] = json!(buf.views);
    gltf["accessors"] = json!(buf.accessors);
    let mut js = serde_json::to_vec(&gltf).map_err(|e| format!("write_glb: {e}"))?;
    while !js.len().is_multiple_of(4) {
        js.push(b' ');
    }
    let total = 12 + 8 + js.len() + 8 + buf.data.len();
    let mut out = Vec::with_capacity(total);
    for word in [
        0x4654_6C67u32,
        2,
        total as u32,
        js.len() as u32,
        0x4E4F_534A,
    ] {
        out.extend_from_slice(&word.to_le_bytes());
    }
    out.extend_from_slice(&js);
    for word in [buf.data.len() as u32, 0x004E_4942] {
        out.extend_from_slice(&word.to_le_bytes());
    }
    out.extend_from_slice(&buf.data);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_and_chunks_are_well_formed() {
        let offsets = [crate::skeleton::REFERENCE_SKELETON.map(|o| o.map(|x| x as f32)); 3];
        let joints = [[[0.0f32, 0.9, 0.0]; 22]; 3];
        let rotations = [[[1.0f32, 0.0, 0.0, 0.0]; 22]; 3];
        for mesh in [true, false] {
            let b = write_glb(&joints, &rotations, &offsets, mesh, 20.0).unwrap();
            assert_eq!(&b[0..4], b"glTF");
            assert_eq!(
                u32::from_le_bytes(b[8..12].try_into().unwrap()) as usize,
                b.len()
            );
            assert_eq!(b.len() % 4, 0);
            let jlen = u32::from_le_bytes(b[12..16].try_into().unwrap()) as usize;
            let gltf: Value = serde_json::from_slice(&b[20..20 + jlen]).unwrap();
            assert_eq!(gltf["skins"].is_array(), mesh);
            assert_eq!(
                gltf["animations"][0]["channels"].as_array().unwrap().len(),
                23
            );
        }
    }
}
