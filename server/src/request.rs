//! What callers hand the engine and what they get back: the seam between the front
//! ends (HTTP, gRPC, CLI) and the engine (`engine::job` is the engine's own state of
//! one request). Front ends validate before building a `GenerateRequest`; the engine
//! trusts these values.

/// Joints of one pose: 22 joints (HumanML3D order), x y z in metres, +Y up.
pub type Pose = [[f32; 3]; 22];

/// Rotations of one pose: per joint a unit quaternion `(w, x, y, z)`; joint 0 the
/// pelvis's global rotation, every other joint local to its parent's, each moving its
/// joint's children (`skeleton`'s layout, docs/motion.md "Rotations").
pub type Rotations = [[f32; 4]; 22];

/// The skeleton of one frame: per joint its offset from its parent in the parent's
/// frame, metres (`skeleton`'s layout; joint 0's is unused).
pub type Offsets = [[f32; 3]; 22];

/// A user's given pose at a frame index (0-based), in the user's world coordinates.
#[derive(Debug, Clone, PartialEq)]
pub struct Keyframe {
    pub frame: usize,
    pub joints: Pose,
}

/// A validated generation request. The engine runs requests of at most the model's
/// `max_frames` and one text; a longer request, or one of several texts, is laid out
/// in windows by `timeline`, which sends the engine one request per window.
#[derive(Debug, Clone)]
pub struct GenerateRequest {
    pub text: String,
    /// Token ids of `text` from the bundle's tokenizer (special tokens included).
    pub token_ids: Vec<i64>,
    pub frames: usize,
    /// Sorted by frame, unique, all `< frames`.
    pub keyframes: Vec<Keyframe>,
    pub stages: usize,
    pub steps: usize,
    pub guidance: f32,
    pub seed: u64,
    pub samples: usize,
    /// Also return the 267-dim de-normalized features per frame.
    pub want_features: bool,
    /// Also return the joint rotations per frame.
    pub want_rotations: bool,
    /// Pin the feet while the model's contact channels say so (the output's foot lock).
    pub foot_lock: bool,
    /// Send each stage's frames as a `JobEvent::Stage` (the output stages run on the
    /// frames obtained so far for it). The self-check's hidden jobs do not: nobody reads
    /// their stage events, and each costs a pass of the output stages.
    pub stage_events: bool,
    /// Run the keyframes' check on the model (`selfcheck`) before the job: `api::pipeline`
    /// does, and hands the job the trust it found. The engine itself ignores it.
    pub self_check: bool,
    /// Per sample, the self-check's trust (`selfcheck::blend`), used by the output stages;
    /// empty: 1 for every sample (the model's motion as it is).
    pub trust: Vec<f64>,
}

/// A stretch of the timeline with its own text.
#[derive(Debug, Clone, PartialEq)]
pub struct Segment {
    pub text: String,
    pub token_ids: Vec<i64>,
    pub frames: usize,
}

/// Frames that one stage of one sample produced, in world space: the output stages
/// run on the frames obtained so far, so the final result may still move them a
/// little (later frames refine the root path between keyframes and the foot lock).
#[derive(Debug, Clone)]
pub struct StageUpdate {
    pub sample: usize,
    /// 1-based stage number; `stages` is how many stages this request has.
    pub stage: usize,
    pub stages: usize,
    /// 1-based window of the timeline this stage belongs to, of `windows` (1 of 1 for
    /// a request that fits one window).
    pub window: usize,
    pub windows: usize,
    pub frames: Vec<usize>,
    /// One pose per entry of `frames`.
    pub joints: Vec<Pose>,
}

/// The final frames of one window of one sample: what the window added to the
/// timeline (its context frames came from the windows before).
#[derive(Debug, Clone)]
pub struct WindowUpdate {
    pub sample: usize,
    /// 1-based, of `windows`.
    pub window: usize,
    pub windows: usize,
    /// Timeline frame indices, in order.
    pub frames: Vec<usize>,
    /// One pose per entry of `frames`.
    pub joints: Vec<Pose>,
}

/// How closely a given frame was met: the largest joint distance (metres)
/// between the requested pose and the output at that frame.
#[derive(Debug, Clone, PartialEq)]
pub struct KeyframeReport {
    pub frame: usize,
    pub max_joint_error: f32,
}

/// One generated motion.
#[derive(Debug, Clone)]
pub struct SampleResult {
    /// World-space joints, one pose per frame.
    pub joints: Vec<Pose>,
    /// Joint rotations per frame, when asked for.
    pub rotations: Option<Vec<Rotations>>,
    /// The skeleton of each frame, with the rotations (what BVH and glb files are
    /// written from).
    pub offsets: Option<Vec<Offsets>>,
    /// `stage_frames[k]` = the frames stage k+1 produced.
    pub stage_frames: Vec<Vec<usize>>,
    pub keyframes: Vec<KeyframeReport>,
    /// De-normalized 267-dim features per frame, when asked for.
    pub features: Option<Vec<Vec<f32>>>,
    /// The self-check's trust in this sample's motion (1: unchecked, or fully trusted).
    pub trust: f64,
}

/// Wall-clock milliseconds spent in each part of a request.
#[derive(Debug, Clone, Default)]
pub struct Timings {
    pub queue_ms: f64,
    pub text_ms: f64,
    /// Wall time of each stage of the job (its samples step together).
    pub stage_ms: Vec<f64>,
    pub total_ms: f64,
}

#[derive(Debug, Clone)]
pub struct GenerateResult {
    pub samples: Vec<SampleResult>,
    pub seed: u64,
    pub model_id: String,
    pub timings: Timings,
}

/// What the engine sends on a job's channel: zero or more `Stage` updates in
/// order, then exactly one `Done` or `Failed`.
#[derive(Debug, Clone)]
pub enum JobEvent {
    Stage(StageUpdate),
    Done(GenerateResult),
    Failed(String),
}
