//! The JSON response shapes of `POST /v1/generate` (and of `pmg generate
//! --out FILE.json`), built from the engine's `GenerateResult`.

use super::validate::Formats;
use crate::export::{bvh, glb};
use crate::request::{GenerateResult, Pose, Rotations, SampleResult, StageUpdate, WindowUpdate};
use crate::timeline::Window;
use base64::Engine as _;
use serde::Serialize;

#[derive(Debug, Clone, Serialize)]
pub struct GenerateResponse {
    pub model_id: String,
    pub fps: f64,
    pub frames: usize,
    /// The seed used; sample i was drawn with `seed + i`.
    pub seed: u64,
    pub samples: Vec<SampleResponse>,
    /// How the motion was generated: one window for a request that fits the model,
    /// else the timeline's windows in order (docs/contract.md section 9).
    pub windows: Vec<Window>,
    pub timings: TimingsResponse,
}

#[derive(Debug, Clone, Serialize)]
pub struct SampleResponse {
    /// `[frames][22][3]`, world space, metres; present when "joints" was asked for.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub joints: Option<Vec<Pose>>,
    pub stages: Vec<StageFrames>,
    pub keyframes: Vec<KeyframeReport>,
    /// The self-check's trust in the model's motion, 0..=1 (`crate::selfcheck`): the
    /// motion is the keyframes' interpolation plus this share of the model's difference
    /// from it; 1 when the check did not run; in a timeline, the lowest of its windows'.
    pub trust: f64,
    /// `[frames][feature_dim]`, de-normalized; present when "features" was asked for.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub features: Option<Vec<Vec<f32>>>,
    /// `[frames][22][4]` unit quaternions (w, x, y, z), docs/motion.md "Rotations";
    /// present when "rotations" was asked for.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rotations: Option<Vec<Rotations>>,
    /// The BVH file's text (docs/motion.md "BVH"), when "bvh" was asked for.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bvh: Option<String>,
    /// The binary glTF file, base64 (standard alphabet, padded), when "glb" was asked for.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub glb: Option<String>,
    /// The same without skin and mesh (the joints' node hierarchy), for "glb_bones".
    #[serde(skip_serializing_if = "Option::is_none")]
    pub glb_bones: Option<String>,
}

#[derive(Debug, Clone, Serialize)]
pub struct StageFrames {
    pub stage: usize,
    pub frames: Vec<usize>,
}

#[derive(Debug, Clone, Serialize)]
pub struct KeyframeReport {
    pub frame: usize,
    pub max_joint_error: f32,
}

#[derive(Debug, Clone, Serialize)]
pub struct TimingsResponse {
    pub queue_ms: f64,
    pub text_ms: f64,
    pub stage_ms: Vec<f64>,
    pub total_ms: f64,
}

/// The data of an SSE `stage` event.
#[derive(Debug, Clone, Serialize)]
pub struct StageEvent {
    pub sample: usize,
    pub stage: usize,
    pub stages: usize,
    pub window: usize,
    pub windows: usize,
    pub frames: Vec<usize>,
    pub joints: Vec<Pose>,
}

/// The data of an SSE `window` event: a timeline window's final frames.
#[derive(Debug, Clone, Serialize)]
pub struct WindowEvent {
    pub sample: usize,
    pub window: usize,
    pub windows: usize,
    pub frames: Vec<usize>,
    pub joints: Vec<Pose>,
}

impl From<WindowUpdate> for WindowEvent {
    fn from(u: WindowUpdate) -> WindowEvent {
        WindowEvent {
            sample: u.sample,
            window: u.window,
            windows: u.windows,
            frames: u.frames,
            joints: u.joints,
        }
    }
}

impl From<StageUpdate> for StageEvent {
    fn from(u: StageUpdate) -> StageEvent {
        StageEvent {
            sample: u.sample,
            stage: u.stage,
            stages: u.stages,
            window: u.window,
            windows: u.windows,
            frames: u.frames,
            joints: u.joints,
        }
    }
}

/// One file of a sample: the bytes of `format` (one of `validate::FILE_FORMATS`).
/// Fails only when the sample lacks rotations (the request did not ask the engine
/// for them: a bug, reported as an internal error).
pub fn sample_file(s: &SampleResult, format: &str, fps: f64) -> Result<Vec<u8>, String> {
    let (Some(rotations), Some(offsets)) = (&s.rotations, &s.offsets) else {
        return Err(format!("{format}: the engine returned no rotations"));
    };
    match format {
        "bvh" => bvh::write_bvh(&s.joints, rotations, offsets, fps).map(String::into_bytes),
        "glb" => glb::write_glb(&s.joints, rotations, offsets, true, fps),
        "glb_bones" => glb::write_glb(&s.joints, rotations, offsets, false, fps),
        other => Err(format!("{other:?} is not a file format")),
    }
}

impl GenerateResponse {
    /// The response to a request that asked for `formats`.
    pub fn new(
        result: GenerateResult,
        fps: f64,
        frames: usize,
        windows: &[Window],
        formats: &Formats,
    ) -> Result<GenerateResponse, String> {
        let b64 = |bytes: Vec<u8>| base64::engine::general_purpose::STANDARD.encode(bytes);
        let samples = result
            .samples
            .into_iter()
            .map(|s| -> Result<SampleResponse, String> {
                let file =
                    |on: bool, format: &str| on.then(|| sample_file(&s, format, fps)).transpose();
                let bvh = file(formats.bvh, "bvh")?
                    .map(|b| String::from_utf8(b).map_err(|e| format!("bvh: {e}")))
                    .transpose()?;
                let glb = file(formats.glb, "glb")?.map(b64);
                let glb_bones = file(formats.glb_bones, "glb_bones")?.map(b64);
                Ok(SampleResponse {
                    joints: formats.joints.then_some(s.joints),
                    stages: s
                        .stage_frames
                        .into_iter()
                        .enumerate()
                        .map(|(k, frames)| StageFrames {
                            stage: k + 1,
                            frames,
                        })
                        .collect(),
                    keyframes: s
                        .keyframes
                        .into_iter()
                        .map(|k| KeyframeReport {
                            frame: k.frame,
                            max_joint_error: k.max_joint_error,
                        })
                        .collect(),
                    trust: s.trust,
                    features: s.features,
                    rotations: if formats.rotations { s.rotations } else { None },
                    bvh,
                    glb,
                    glb_bones,
                })
            })
            .collect::<Result<_, _>>()?;
        let t = result.timings;
        Ok(GenerateResponse {
            model_id: result.model_id,
            fps,
            frames,
            seed: result.seed,
            samples,
            windows: windows.to_vec(),
            timings: TimingsResponse {
                queue_ms: t.queue_ms,
                text_ms: t.text_ms,
                stage_ms: t.stage_ms,
                total_ms: t.total_ms,
            },
        })
    }
}
