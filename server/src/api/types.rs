//! The JSON response shapes of `POST /v1/generate` (and of `pmg generate
//! --out FILE.json`), built from the engine's `GenerateResult`.

use crate::request::{GenerateResult, Pose, Rotations, StageUpdate};
use serde::Serialize;

#[derive(Debug, Clone, Serialize)]
pub struct GenerateResponse {
    pub model_id: String,
    pub fps: f64,
    pub frames: usize,
    /// The seed used; sample i was drawn with `seed + i`.
    pub seed: u64,
    pub samples: Vec<SampleResponse>,
    pub timings: TimingsResponse,
}

#[derive(Debug, Clone, Serialize)]
pub struct SampleResponse {
    /// `[frames][22][3]`, world space, metres; present when "joints" was asked for.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub joints: Option<Vec<Pose>>,
    pub stages: Vec<StageFrames>,
    pub keyframes: Vec<KeyframeReport>,
    /// `[frames][feature_dim]`, de-normalized; present when "features" was asked for.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub features: Option<Vec<Vec<f32>>>,
    /// `[frames][22][4]` unit quaternions (w, x, y, z), docs/motion.md "Rotations";
    /// present when "rotations" was asked for.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rotations: Option<Vec<Rotations>>,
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
    pub frames: Vec<usize>,
    pub joints: Vec<Pose>,
}

impl From<StageUpdate> for StageEvent {
    fn from(u: StageUpdate) -> StageEvent {
        StageEvent {
            sample: u.sample,
            stage: u.stage,
            stages: u.stages,
            frames: u.frames,
            joints: u.joints,
        }
    }
}

impl GenerateResponse {
    /// `want_joints`: whether the client asked for the joints format.
    pub fn new(
        result: GenerateResult,
        fps: f64,
        frames: usize,
        want_joints: bool,
    ) -> GenerateResponse {
        let samples = result
            .samples
            .into_iter()
            .map(|s| SampleResponse {
                joints: want_joints.then_some(s.joints),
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
                features: s.features,
                rotations: s.rotations,
            })
            .collect();
        let t = result.timings;
        GenerateResponse {
            model_id: result.model_id,
            fps,
            frames,
            seed: result.seed,
            samples,
            timings: TimingsResponse {
                queue_ms: t.queue_ms,
                text_ms: t.text_ms,
                stage_ms: t.stage_ms,
                total_ms: t.total_ms,
            },
        }
    }
}
