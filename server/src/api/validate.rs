//! Request parsing and validation: turns what a client sent (JSON over HTTP,
//! protobuf over gRPC, flags in the CLI) into a `request::GenerateRequest` the
//! engine can trust, or an `ApiError` naming the field and the rule.
//!
//! Every transport builds a `GenerateBody` and calls `validate`, so the rules
//! and their messages are the same everywhere.

use super::error::ApiError;
use crate::bundle::{Bundle, TokenizeError};
use crate::motion;
use crate::request::{GenerateRequest, Keyframe, Pose, Segment};
use crate::timeline;
use serde::Deserialize;
use std::ops::RangeInclusive;

/// Joints per pose (HumanML3D order).
pub const JOINTS: usize = 22;
pub const STAGES: RangeInclusive<i64> = 1..=8;
pub const STEPS: RangeInclusive<i64> = 1..=50;
pub const GUIDANCE: RangeInclusive<f64> = 0.0..=10.0;
pub const SAMPLES: RangeInclusive<i64> = 1..=8;
/// Largest |coordinate| of a keyframe joint, metres. Far beyond any capture
/// volume; it only keeps absurd numbers out of the float math.
pub const MAX_ABS_COORDINATE: f64 = 1000.0;
/// Largest distance of any joint from the root (joint 0) within one pose,
/// metres. A human body spans about 2 m; 5 m leaves room for odd rigs but
/// rejects poses that are not a body.
pub const MAX_JOINT_SPREAD: f64 = 5.0;
/// The output formats a request may ask for (`bvh`, `glb` and `glb_bones` are files:
/// `crate::export`).
pub const FORMATS: [&str; 6] = ["joints", "features", "rotations", "bvh", "glb", "glb_bones"];
/// The formats that are files, which `?format=` or the Accept header may ask for alone.
pub const FILE_FORMATS: [&str; 3] = ["bvh", "glb", "glb_bones"];
/// Whether the feet are locked when a request does not say (`foot_lock`).
pub const DEFAULT_FOOT_LOCK: bool = true;
/// Whether the keyframes check the model (`crate::selfcheck`) when a request does not
/// say (`self_check`).
pub const DEFAULT_SELF_CHECK: bool = true;
/// Longest motion a request may ask for by default, frames (120 s at 20 fps): the
/// windows of a timeline run one after another, so its cost grows with its length
/// (`pmg serve --max-request-frames` changes it).
pub const MAX_TIMELINE_FRAMES: usize = 2400;
/// Segments of one timeline at most.
pub const MAX_SEGMENTS: usize = 64;

/// The request as sent. Integers are signed and wide so that out-of-range
/// values (a negative frame, say) get the range rule's message instead of a
/// serde type error.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GenerateBody {
    /// One text for the whole motion; or `timeline` instead.
    #[serde(default)]
    pub text: Option<String>,
    /// The whole motion's length; with `timeline`, the sum of its frames (or absent).
    #[serde(default)]
    pub frames: Option<i64>,
    /// Segments in time order, each with its own text and frames.
    #[serde(default)]
    pub timeline: Option<Vec<SegmentBody>>,
    #[serde(default)]
    pub keyframes: Option<Vec<KeyframeBody>>,
    #[serde(default)]
    pub stages: Option<i64>,
    #[serde(default)]
    pub steps: Option<i64>,
    #[serde(default)]
    pub guidance: Option<f64>,
    #[serde(default)]
    pub seed: Option<u64>,
    #[serde(default)]
    pub samples: Option<i64>,
    #[serde(default)]
    pub formats: Option<Vec<String>>,
    /// Pin planted feet (the output's foot lock); absent or null means true. A value
    /// that is not a boolean is a schema error naming `foot_lock`.
    #[serde(default)]
    pub foot_lock: Option<bool>,
    /// From 3 keyframes on, check the model on them first (`crate::selfcheck`) and move
    /// the motion toward their interpolation as far as it missed them; absent or null
    /// means true. A value that is not a boolean is a schema error naming `self_check`.
    #[serde(default)]
    pub self_check: Option<bool>,
}

#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SegmentBody {
    pub text: String,
    pub frames: i64,
}

#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct KeyframeBody {
    pub frame: i64,
    /// Rows of coordinates; the shape is checked by `validate` so that a
    /// wrong count gets a message with the expected shape.
    pub joints: Vec<Vec<f64>>,
}

/// What the model allows, from the bundle manifest.
#[derive(Debug, Clone, PartialEq)]
pub struct Limits {
    pub min_frames: usize,
    /// The model's window: longer requests run in windows (`timeline`).
    pub max_frames: usize,
    /// Context frames each later window takes from the motion before it.
    pub context_frames: usize,
    /// Longest motion a request may ask for (the server's `--max-request-frames`).
    pub max_request_frames: usize,
    pub max_tokens: usize,
    pub default_stages: usize,
    pub default_steps: usize,
    pub default_guidance: f32,
}

impl Limits {
    pub fn of(bundle: &Bundle) -> Limits {
        let m = &bundle.manifest;
        Limits {
            min_frames: m.motion.min_frames,
            max_frames: m.motion.max_frames,
            context_frames: timeline::context_frames(m.motion.fps, m.motion.max_frames),
            max_request_frames: MAX_TIMELINE_FRAMES,
            max_tokens: m.text_encoder.max_tokens,
            default_stages: m.defaults.stages,
            default_steps: m.defaults.steps,
            default_guidance: m.defaults.guidance,
        }
    }
}

/// Why a text was refused by the tokenizer step of `validate`.
#[derive(Debug, Clone, PartialEq)]
pub enum TextError {
    /// More tokens than the text encoder takes; `tokens` is the full count.
    TooLong {
        tokens: usize,
    },
    Other(String),
}

/// The tokenizer `validate` needs, from a bundle. The bundle refuses long texts
/// itself; its error carries the count, which the message reports.
pub fn bundle_tokenizer(bundle: &Bundle) -> impl FnMut(&str) -> Result<Vec<i64>, TextError> + '_ {
    move |text| {
        bundle.tokenize(text).map_err(|e| match e {
            TokenizeError::TooLong { tokens, .. } => TextError::TooLong { tokens },
            other => TextError::Other(other.to_string()),
        })
    }
}

/// A request that passed every rule.
#[derive(Debug, Clone)]
pub struct Validated {
    /// The whole request: `frames` is the whole motion's (it may exceed the model's
    /// `max_frames`), `text` the first segment's, keyframes anywhere on the motion.
    pub request: GenerateRequest,
    /// The texts in time order (one, holding `text` and `frames`, without a timeline).
    pub segments: Vec<Segment>,
    /// How the motion is generated: one window unless it is longer than the model's
    /// or has several segments.
    pub windows: Vec<timeline::Window>,
    /// What the client asked for (the engine always computes joints).
    pub formats: Formats,
}

/// Parses a JSON body. Syntax errors are `MalformedJson` (400); wrong types,
/// missing and unknown fields are `Schema` (422) and name the field.
pub fn parse_json(bytes: &[u8]) -> Result<GenerateBody, ApiError> {
    let value: serde_json::Value =
        serde_json::from_slice(bytes).map_err(|e| ApiError::MalformedJson {
            message: format!("malformed JSON: {e}"),
        })?;
    require_objects(&value)?;
    serde_path_to_error::deserialize(value).map_err(json_error)
}

/// serde's derived structs also accept a JSON array of the field values in
/// order; the API documents objects only, so anything else is refused here.
fn require_objects(value: &serde_json::Value) -> Result<(), ApiError> {
    let not_object = |field: Option<String>, what: &str| ApiError::Schema {
        message: format!(
            "{} must be a JSON object, got {what}",
            field.as_deref().unwrap_or("the request body")
        ),
        field,
    };
    let Some(root) = value.as_object() else {
        return Err(not_object(None, kind_of(value)));
    };
    if let Some(serde_json::Value::Array(keyframes)) = root.get("keyframes") {
        for (i, kf) in keyframes.iter().enumerate() {
            if !kf.is_object() {
                return Err(not_object(Some(format!("keyframes[{i}]")), kind_of(kf)));
            }
        }
    }
    Ok(())
}

fn kind_of(value: &serde_json::Value) -> &'static str {
    match value {
        serde_json::Value::Null => "null",
        serde_json::Value::Bool(_) => "a boolean",
        serde_json::Value::Number(_) => "a number",
        serde_json::Value::String(_) => "a string",
        serde_json::Value::Array(_) => "an array",
        serde_json::Value::Object(_) => "an object",
    }
}

fn json_error(err: serde_path_to_error::Error<serde_json::Error>) -> ApiError {
    let path = err.path().to_string();
    let inner = err.into_inner();
    match inner.classify() {
        serde_json::error::Category::Data => {
            let text = inner.to_string();
            let missing = text.starts_with("missing field");
            let unknown = text.starts_with("unknown field");
            // serde names a missing field inside its message ("missing field
            // `frames`") while the path is the enclosing object, so join the
            // two; for an unknown field the path already ends with its key.
            if unknown && backticked(&text) == Some("") {
                // a key with an empty name: there is no field to name, so say where it is
                let at = path.trim_end_matches('.');
                let whose = if at.is_empty() {
                    "the request body".to_owned()
                } else {
                    format!("the request body at {at}")
                };
                return ApiError::Schema {
                    field: None,
                    message: format!("{whose} has a key with an empty name: {text}"),
                };
            }
            let field = match (path.as_str(), backticked(&text)) {
                (".", Some(name)) if missing || unknown => Some(name.to_owned()),
                (parent, Some(name)) if missing => Some(format!("{parent}.{name}")),
                (".", _) => None,
                (at, _) => Some(at.to_owned()),
            };
            let message = match &field {
                Some(f) if !missing && !unknown => format!("{f}: {text}"),
                _ => text,
            };
            ApiError::Schema { field, message }
        }
        _ => ApiError::MalformedJson {
            message: format!("malformed JSON: {inner}"),
        },
    }
}

/// The first `quoted` name in a serde message.
fn backticked(text: &str) -> Option<&str> {
    let start = text.find('`')? + 1;
    let len = text[start..].find('`')?;
    Some(&text[start..start + len])
}

/// Checks every rule, tokenizes the text, and builds the engine's request.
/// A missing seed becomes a random one, reported back in the response.
pub fn validate<T>(
    body: GenerateBody,
    limits: &Limits,
    mut tokenize: T,
) -> Result<Validated, ApiError>
where
    T: FnMut(&str) -> Result<Vec<i64>, TextError>,
{
    let segments = segments(&body, limits, &mut tokenize)?;
    let frames: usize = segments.iter().map(|s| s.frames).sum();
    if frames > limits.max_request_frames {
        return Err(ApiError::invalid(
            "timeline",
            format!(
                "the timeline's frames add up to {frames}; a request may have at most {} frames",
                limits.max_request_frames
            ),
        ));
    }
    let keyframes = keyframes(body.keyframes.unwrap_or_default(), frames)?;

    let stages = in_range("stages", body.stages, STAGES, limits.default_stages)?;
    let steps = in_range("steps", body.steps, STEPS, limits.default_steps)?;
    let samples = in_range("samples", body.samples, SAMPLES, 1)?;
    let guidance = match body.guidance {
        None => limits.default_guidance,
        Some(g) if g.is_finite() && GUIDANCE.contains(&g) => g as f32,
        Some(g) => {
            return Err(ApiError::invalid(
                "guidance",
                format!(
                    "guidance must be a number in {}..={}, got {g}",
                    GUIDANCE.start(),
                    GUIDANCE.end()
                ),
            ))
        }
    };
    let formats = formats(body.formats)?;

    let shape = timeline::Shape {
        min_frames: limits.min_frames,
        max_frames: limits.max_frames,
        context: limits.context_frames,
    };
    let key_frames: Vec<usize> = keyframes.iter().map(|k| k.frame).collect();
    let lengths: Vec<usize> = segments.iter().map(|s| s.frames).collect();
    // the segment rules above are the layout's own, so this cannot fail; say so if it does
    let windows = timeline::lay_out(&lengths, &key_frames, shape)
        .map_err(|e| ApiError::invalid("timeline", e.to_string()))?;

    Ok(Validated {
        request: GenerateRequest {
            text: segments[0].text.clone(),
            token_ids: segments[0].token_ids.clone(),
            frames,
            keyframes,
            stages,
            steps,
            guidance,
            seed: body.seed.unwrap_or_else(random_seed),
            samples,
            want_features: formats.features,
            // the files are written from the rotations
            want_rotations: formats.rotations || formats.bvh || formats.glb || formats.glb_bones,
            foot_lock: body.foot_lock.unwrap_or(DEFAULT_FOOT_LOCK),
            stage_events: true,
            self_check: body.self_check.unwrap_or(DEFAULT_SELF_CHECK),
            trust: Vec::new(),
        },
        segments,
        windows,
        formats,
    })
}

/// The texts and lengths of a request: `text` and `frames`, or `timeline`.
fn segments<T>(
    body: &GenerateBody,
    limits: &Limits,
    tokenize: &mut T,
) -> Result<Vec<Segment>, ApiError>
where
    T: FnMut(&str) -> Result<Vec<i64>, TextError>,
{
    let max = limits.max_request_frames;
    let Some(timeline) = &body.timeline else {
        let Some(text) = &body.text else {
            return Err(ApiError::Schema {
                field: Some("text".into()),
                message: "missing field `text` (give text and frames, or timeline)".into(),
            });
        };
        let Some(frames) = body.frames else {
            return Err(ApiError::Schema {
                field: Some("frames".into()),
                message: "missing field `frames`".into(),
            });
        };
        let token_ids = text_tokens("text", text, limits, tokenize)?;
        if !(limits.min_frames as i64..=max as i64).contains(&frames) {
            return Err(ApiError::invalid(
                "frames",
                format!(
                    "frames must be in {}..={max} (the model's min_frames, and the server's \
                     max_request_frames; more than the model's max_frames {} run in windows), got {frames}",
                    limits.min_frames, limits.max_frames
                ),
            ));
        }
        return Ok(vec![Segment {
            text: text.trim().to_owned(),
            token_ids,
            frames: frames as usize,
        }]);
    };
    if body.text.is_some() {
        return Err(ApiError::invalid(
            "text",
            "give either text (one text for the whole motion) or timeline, not both",
        ));
    }
    if timeline.is_empty() || timeline.len() > MAX_SEGMENTS {
        return Err(ApiError::invalid(
            "timeline",
            format!(
                "timeline must have 1..={MAX_SEGMENTS} segments, got {}",
                timeline.len()
            ),
        ));
    }
    let mut out = Vec::with_capacity(timeline.len());
    let mut total: i64 = 0;
    for (i, seg) in timeline.iter().enumerate() {
        let at = format!("timeline[{i}]");
        let token_ids = text_tokens(&format!("{at}.text"), &seg.text, limits, tokenize)?;
        // the first window has no earlier frames to fill it up to the model's minimum
        let min = if i == 0 { limits.min_frames } else { 1 };
        if !(min as i64..=max as i64).contains(&seg.frames) {
            let why = if i == 0 {
                "the model's min_frames"
            } else {
                "a later segment's window takes earlier frames as context"
            };
            return Err(ApiError::invalid(
                format!("{at}.frames"),
                format!(
                    "{at}.frames must be in {min}..={max} ({why}), got {}",
                    seg.frames
                ),
            ));
        }
        total += seg.frames;
        out.push(Segment {
            text: seg.text.trim().to_owned(),
            token_ids,
            frames: seg.frames as usize,
        });
    }
    if let Some(frames) = body.frames {
        if frames != total {
            return Err(ApiError::invalid(
                "frames",
                format!(
                    "frames must equal the sum of the timeline's frames ({total}) or be left out, got {frames}"
                ),
            ));
        }
    }
    Ok(out)
}

/// The token ids of a text (`field` names it in errors).
fn text_tokens<T>(
    field: &str,
    text: &str,
    limits: &Limits,
    tokenize: &mut T,
) -> Result<Vec<i64>, ApiError>
where
    T: FnMut(&str) -> Result<Vec<i64>, TextError>,
{
    let text = text.trim();
    if text.is_empty() {
        return Err(ApiError::invalid(
            field,
            format!("{field} must not be empty (after trimming whitespace)"),
        ));
    }
    let too_long = |tokens: usize| {
        ApiError::invalid(
            field,
            format!(
                "{field} is {tokens} tokens long (special tokens included); the text encoder takes at most {} (max_tokens), and texts are never truncated",
                limits.max_tokens
            ),
        )
    };
    match tokenize(text) {
        Ok(ids) if ids.len() > limits.max_tokens => Err(too_long(ids.len())),
        Ok(ids) => Ok(ids),
        Err(TextError::TooLong { tokens }) => Err(too_long(tokens)),
        Err(TextError::Other(e)) => Err(ApiError::invalid(
            field,
            format!("{field} could not be tokenized: {e}"),
        )),
    }
}

fn in_range(
    field: &str,
    value: Option<i64>,
    range: RangeInclusive<i64>,
    default: usize,
) -> Result<usize, ApiError> {
    match value {
        None => Ok(default),
        Some(v) if range.contains(&v) => Ok(v as usize),
        Some(v) => Err(ApiError::invalid(
            field,
            format!(
                "{field} must be in {}..={}, got {v}",
                range.start(),
                range.end()
            ),
        )),
    }
}

fn keyframes(given: Vec<KeyframeBody>, frames: usize) -> Result<Vec<Keyframe>, ApiError> {
    let mut out: Vec<(usize, Keyframe)> = Vec::with_capacity(given.len());
    for (i, kf) in given.into_iter().enumerate() {
        let field = format!("keyframes[{i}]");
        if kf.frame < 0 || kf.frame >= frames as i64 {
            return Err(ApiError::invalid(
                format!("{field}.frame"),
                format!(
                    "{field}.frame must be in 0..{frames} (0-based, below frames), got {}",
                    kf.frame
                ),
            ));
        }
        let frame = kf.frame as usize;
        if let Some((j, _)) = out.iter().find(|(_, k)| k.frame == frame) {
            return Err(ApiError::invalid(
                format!("{field}.frame"),
                format!("{field}.frame must be unique: frame {frame} is also keyframes[{j}]"),
            ));
        }
        let joints = pose(&kf.joints, &format!("{field}.joints"))?;
        out.push((i, Keyframe { frame, joints }));
    }
    let mut keyframes: Vec<Keyframe> = out.into_iter().map(|(_, k)| k).collect();
    keyframes.sort_by_key(|k| k.frame);
    Ok(keyframes)
}

/// Checks one pose: 22 x 3, finite, bounded, and body-sized.
fn pose(rows: &[Vec<f64>], field: &str) -> Result<Pose, ApiError> {
    if rows.len() != JOINTS {
        return Err(ApiError::invalid(
            field,
            format!(
                "{field} must have {JOINTS} joints (HumanML3D order) of 3 coordinates, got {} joints",
                rows.len()
            ),
        ));
    }
    let mut pose: Pose = [[0.0; 3]; JOINTS];
    for (j, row) in rows.iter().enumerate() {
        let at = format!("{field}[{j}]");
        if row.len() != 3 {
            return Err(ApiError::invalid(
                &at,
                format!(
                    "{at} must have 3 coordinates (x, y, z in metres), got {}",
                    row.len()
                ),
            ));
        }
        for (c, &v) in row.iter().enumerate() {
            if !v.is_finite() {
                return Err(ApiError::invalid(
                    &at,
                    format!("{at} coordinates must be finite numbers, got {v} at index {c}"),
                ));
            }
            if v.abs() > MAX_ABS_COORDINATE {
                return Err(ApiError::invalid(
                    &at,
                    format!(
                        "{at} coordinates must satisfy |value| <= {MAX_ABS_COORDINATE} m, got {v}"
                    ),
                ));
            }
            pose[j][c] = v as f32;
        }
    }
    let root = &rows[0];
    for (j, row) in rows.iter().enumerate().skip(1) {
        let d =
            ((row[0] - root[0]).powi(2) + (row[1] - root[1]).powi(2) + (row[2] - root[2]).powi(2))
                .sqrt();
        if d > MAX_JOINT_SPREAD {
            return Err(ApiError::invalid(
                field,
                format!(
                    "{field} joint spread: every joint must be within {MAX_JOINT_SPREAD} m of the root (joint 0), but joint {j} is {d:.2} m away"
                ),
            ));
        }
    }
    if !motion::facing_defined(&pose) {
        return Err(ApiError::invalid(
            field,
            format!(
                "{field} has no facing direction: (right hip - left hip) + (right shoulder - left shoulder), joints 2-1 + 17-16, must not be vertical or zero"
            ),
        ));
    }
    Ok(pose)
}

/// Which outputs a request asked for.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Formats {
    pub joints: bool,
    pub features: bool,
    pub rotations: bool,
    pub bvh: bool,
    pub glb: bool,
    pub glb_bones: bool,
}

impl Formats {
    /// The flag of format `name` (one of `FORMATS`).
    fn flag(&mut self, name: &str) -> Option<&mut bool> {
        Some(match name {
            "joints" => &mut self.joints,
            "features" => &mut self.features,
            "rotations" => &mut self.rotations,
            "bvh" => &mut self.bvh,
            "glb" => &mut self.glb,
            "glb_bones" => &mut self.glb_bones,
            _ => return None,
        })
    }
}

/// `names` as the messages list them: `"joints", "features", ...`.
pub fn quoted_list(names: &[&str]) -> String {
    names
        .iter()
        .map(|f| format!("{f:?}"))
        .collect::<Vec<_>>()
        .join(", ")
}

fn format_list() -> String {
    quoted_list(&FORMATS)
}

fn formats(formats: Option<Vec<String>>) -> Result<Formats, ApiError> {
    let mut out = Formats::default();
    let Some(formats) = formats else {
        out.joints = true;
        return Ok(out);
    };
    if formats.is_empty() {
        return Err(ApiError::invalid(
            "formats",
            format!(
                "formats must list at least one of {} (omit it for joints only)",
                format_list()
            ),
        ));
    }
    for (i, f) in formats.iter().enumerate() {
        let Some(flag) = out.flag(f) else {
            return Err(ApiError::invalid(
                format!("formats[{i}]"),
                format!("formats[{i}] must be one of {}, got {f:?}", format_list()),
            ));
        };
        let seen = std::mem::replace(flag, true);
        if seen {
            return Err(ApiError::invalid(
                format!("formats[{i}]"),
                format!("formats[{i}] must not repeat a format: {f:?} is listed twice"),
            ));
        }
    }
    Ok(out)
}

/// Adds file format `format` to `body.formats` for a response that is that file
/// (`?format=` or the Accept header): the file holds one motion, so `samples` must be 1.
pub fn ask_for_file(body: &mut GenerateBody, format: &str) -> Result<(), ApiError> {
    if body.samples.is_some_and(|n| n != 1) {
        return Err(ApiError::invalid(
            "samples",
            format!(
                "a {format} file holds one motion: samples must be 1, got {} \
                 (ask for formats: [{format:?}] in JSON for several)",
                body.samples.unwrap_or(1)
            ),
        ));
    }
    let formats = body.formats.get_or_insert_with(Vec::new);
    if !formats.iter().any(|f| f == format) {
        formats.push(format.to_owned());
    }
    Ok(())
}

/// A seed for requests that did not give one. Not cryptographic; it only
/// needs to differ between requests. `RandomState` is keyed from the OS's
/// randomness once per thread and advanced on every call.
pub fn random_seed() -> u64 {
    use std::hash::{BuildHasher, Hasher};
    let mut hasher = std::collections::hash_map::RandomState::new().build_hasher();
    hasher.write_u128(
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos())
            .unwrap_or_default(),
    );
    hasher.finish()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits() -> Limits {
        Limits {
            min_frames: 40,
            max_frames: 196,
            context_frames: 20,
            max_request_frames: 2400,
            max_tokens: 8,
            default_stages: 3,
            default_steps: 10,
            default_guidance: 3.0,
        }
    }

    /// One token per word, plus two special tokens.
    fn words(text: &str) -> Result<Vec<i64>, TextError> {
        Ok((0..text.split_whitespace().count() as i64 + 2).collect())
    }

    fn standing() -> Vec<Vec<f64>> {
        (0..JOINTS)
            .map(|j| vec![0.1 * j as f64, 0.9, 0.0])
            .collect()
    }

    fn body() -> GenerateBody {
        GenerateBody {
            text: Some("a person walks".into()),
            frames: Some(60),
            ..Default::default()
        }
    }

    fn check(body: GenerateBody) -> Result<Validated, ApiError> {
        validate(body, &limits(), words)
    }

    /// Asserts the error is a 400 on `field` whose message contains `rule`.
    fn rejects(body: GenerateBody, field: &str, rule: &str) {
        match check(body) {
            Ok(_) => panic!("accepted; expected an error on {field}"),
            Err(err) => {
                assert_eq!(err.kind(), "invalid_request", "{err:?}");
                assert_eq!(err.field(), Some(field), "{err:?}");
                assert!(
                    err.to_string().contains(rule),
                    "message {:?} lacks {rule:?}",
                    err.to_string()
                );
            }
        }
    }

    #[test]
    fn defaults_fill_in() {
        let v = check(body()).unwrap();
        let r = v.request;
        assert_eq!((r.frames, r.stages, r.steps, r.samples), (60, 3, 10, 1));
        assert_eq!(r.guidance, 3.0);
        assert!(v.formats.joints && !r.want_features && !r.want_rotations);
        assert!(r.foot_lock, "feet are locked by default");
        assert_eq!(r.token_ids.len(), 5);
        assert_eq!(r.text, "a person walks");
    }

    #[test]
    fn keyframes_are_sorted() {
        let mut b = body();
        b.keyframes = Some(vec![
            KeyframeBody {
                frame: 30,
                joints: standing(),
            },
            KeyframeBody {
                frame: 5,
                joints: standing(),
            },
        ]);
        let r = check(b).unwrap().request;
        assert_eq!(
            r.keyframes.iter().map(|k| k.frame).collect::<Vec<_>>(),
            [5, 30]
        );
        assert_eq!(r.keyframes[0].joints[3], [0.3f64 as f32, 0.9, 0.0]);
    }

    #[test]
    fn text_rules() {
        rejects(
            GenerateBody {
                text: Some("  \n".into()),
                ..body()
            },
            "text",
            "must not be empty",
        );
        rejects(
            GenerateBody {
                text: Some("one two three four five six seven".into()),
                ..body()
            },
            "text",
            "9 tokens long",
        );
        let refuse = |_: &str| Err(TextError::TooLong { tokens: 40 });
        let err = validate(body(), &limits(), refuse).unwrap_err();
        assert_eq!(err.field(), Some("text"));
        assert!(err.to_string().contains("40 tokens long"), "{err}");
    }

    #[test]
    fn frames_rule() {
        rejects(
            GenerateBody {
                frames: Some(39),
                ..body()
            },
            "frames",
            "frames must be in 40..=2400",
        );
        rejects(
            GenerateBody {
                frames: Some(2401),
                ..body()
            },
            "frames",
            "got 2401",
        );
        rejects(
            GenerateBody {
                frames: Some(-1),
                ..body()
            },
            "frames",
            "40..=2400",
        );
        for frames in [40, 196] {
            let v = check(GenerateBody {
                frames: Some(frames),
                ..body()
            })
            .unwrap();
            assert_eq!(v.windows.len(), 1);
        }
        // longer than the model's window: several windows, one segment
        let v = check(GenerateBody {
            frames: Some(2400),
            ..body()
        })
        .unwrap();
        assert_eq!((v.request.frames, v.segments.len()), (2400, 1));
        assert!(v.windows.len() > 1);
        let missing = check(GenerateBody {
            frames: None,
            ..body()
        })
        .unwrap_err();
        assert_eq!(
            (missing.kind(), missing.field()),
            ("schema_mismatch", Some("frames"))
        );
    }

    fn segment(text: &str, frames: i64) -> SegmentBody {
        SegmentBody {
            text: text.into(),
            frames,
        }
    }

    fn timeline(segments: Vec<SegmentBody>) -> GenerateBody {
        GenerateBody {
            text: None,
            frames: None,
            timeline: Some(segments),
            ..Default::default()
        }
    }

    #[test]
    fn timeline_rules() {
        let v = check(timeline(vec![
            segment(" walk ", 100),
            segment("wave", 3),
            segment("run", 700),
        ]))
        .unwrap();
        assert_eq!(v.request.frames, 803);
        assert_eq!(
            v.segments
                .iter()
                .map(|s| s.text.as_str())
                .collect::<Vec<_>>(),
            ["walk", "wave", "run"]
        );
        assert_eq!((v.request.text.as_str(), v.segments[1].frames), ("walk", 3));
        assert!(v.windows.iter().all(|w| w.frames <= 196 && w.frames >= 40));
        let with_frames = GenerateBody {
            frames: Some(803),
            ..timeline(vec![
                segment("walk", 100),
                segment("wave", 3),
                segment("run", 700),
            ])
        };
        assert!(check(with_frames).is_ok());

        rejects(timeline(vec![]), "timeline", "1..=64 segments");
        rejects(
            timeline(vec![segment("walk", 10)]),
            "timeline[0].frames",
            "40..=2400",
        );
        rejects(
            timeline(vec![segment("walk", 100), segment("run", 0)]),
            "timeline[1].frames",
            "1..=2400",
        );
        rejects(
            timeline(vec![segment("walk", 100), segment("  ", 50)]),
            "timeline[1].text",
            "must not be empty",
        );
        rejects(
            timeline(vec![
                segment("walk", 100),
                segment("one two three four five six seven", 50),
            ]),
            "timeline[1].text",
            "9 tokens long",
        );
        rejects(
            timeline(vec![segment("walk", 2000), segment("run", 401)]),
            "timeline",
            "add up to 2401",
        );
        rejects(
            GenerateBody {
                frames: Some(99),
                ..timeline(vec![segment("walk", 100)])
            },
            "frames",
            "sum of the timeline's frames (100)",
        );
        rejects(
            GenerateBody {
                text: Some("walk".into()),
                ..timeline(vec![segment("walk", 100)])
            },
            "text",
            "not both",
        );
        let missing = check(GenerateBody::default()).unwrap_err();
        assert_eq!(
            (missing.kind(), missing.field()),
            ("schema_mismatch", Some("text"))
        );
        // keyframes anywhere on the whole timeline
        let mut b = timeline(vec![segment("walk", 100), segment("run", 700)]);
        b.keyframes = Some(vec![KeyframeBody {
            frame: 799,
            joints: standing(),
        }]);
        assert!(check(b.clone()).is_ok());
        b.keyframes.as_mut().unwrap()[0].frame = 800;
        rejects(b, "keyframes[0].frame", "must be in 0..800");
    }

    #[test]
    fn keyframe_rules() {
        let with = |frame: i64, joints: Vec<Vec<f64>>| GenerateBody {
            keyframes: Some(vec![KeyframeBody { frame, joints }]),
            ..body()
        };
        rejects(
            with(60, standing()),
            "keyframes[0].frame",
            "must be in 0..60",
        );
        rejects(
            with(-3, standing()),
            "keyframes[0].frame",
            "must be in 0..60",
        );
        rejects(
            with(0, standing()[..21].to_vec()),
            "keyframes[0].joints",
            "must have 22 joints",
        );
        let mut short = standing();
        short[4].pop();
        rejects(
            with(0, short),
            "keyframes[0].joints[4]",
            "must have 3 coordinates",
        );
        let mut nan = standing();
        nan[2][1] = f64::NAN;
        rejects(with(0, nan), "keyframes[0].joints[2]", "must be finite");
        let mut far = standing();
        for row in &mut far {
            row[0] += 2000.0;
        }
        rejects(with(0, far), "keyframes[0].joints[0]", "|value| <= 1000");
        let mut spread = standing();
        spread[15][1] = 7.0;
        rejects(
            with(0, spread),
            "keyframes[0].joints",
            "joint 15 is 6.28 m away",
        );

        let dup = GenerateBody {
            keyframes: Some(vec![
                KeyframeBody {
                    frame: 7,
                    joints: standing(),
                },
                KeyframeBody {
                    frame: 7,
                    joints: standing(),
                },
            ]),
            ..body()
        };
        rejects(dup, "keyframes[1].frame", "must be unique");

        // every joint on one vertical line: hips and shoulders give no facing
        let column: Vec<Vec<f64>> = (0..JOINTS)
            .map(|j| vec![0.0, 0.05 * j as f64, 0.0])
            .collect();
        rejects(
            with(0, column),
            "keyframes[0].joints",
            "no facing direction",
        );
    }

    #[test]
    fn option_rules() {
        rejects(
            GenerateBody {
                stages: Some(0),
                ..body()
            },
            "stages",
            "stages must be in 1..=8",
        );
        rejects(
            GenerateBody {
                stages: Some(9),
                ..body()
            },
            "stages",
            "1..=8, got 9",
        );
        rejects(
            GenerateBody {
                steps: Some(51),
                ..body()
            },
            "steps",
            "steps must be in 1..=50",
        );
        rejects(
            GenerateBody {
                samples: Some(0),
                ..body()
            },
            "samples",
            "samples must be in 1..=8",
        );
        rejects(
            GenerateBody {
                guidance: Some(10.5),
                ..body()
            },
            "guidance",
            "0..=10",
        );
        rejects(
            GenerateBody {
                guidance: Some(f64::NAN),
                ..body()
            },
            "guidance",
            "0..=10",
        );
        rejects(
            GenerateBody {
                guidance: Some(-0.1),
                ..body()
            },
            "guidance",
            "0..=10",
        );
        let v = check(GenerateBody {
            stages: Some(8),
            steps: Some(1),
            guidance: Some(0.0),
            seed: Some(7),
            samples: Some(8),
            ..body()
        })
        .unwrap();
        assert_eq!(
            (
                v.request.stages,
                v.request.steps,
                v.request.samples,
                v.request.seed
            ),
            (8, 1, 8, 7)
        );
    }

    #[test]
    fn format_rules() {
        let f = |list: &[&str]| GenerateBody {
            formats: Some(list.iter().map(|s| s.to_string()).collect()),
            ..body()
        };
        rejects(f(&[]), "formats", "at least one");
        rejects(f(&["joints", "fbx"]), "formats[1]", "must be one of");
        rejects(f(&["joints", "joints"]), "formats[1]", "listed twice");
        let err = check(f(&["BVH"])).unwrap_err().to_string();
        for name in FORMATS {
            assert!(err.contains(&format!("{name:?}")), "{err}");
        }
        let v = check(f(&["features"])).unwrap();
        assert!(!v.formats.joints && v.request.want_features);
        let v = check(f(&["rotations", "joints"])).unwrap();
        assert!(v.formats.joints && v.request.want_rotations && !v.request.want_features);
        // a file is written from the rotations, which the response then leaves out
        let v = check(f(&["glb_bones"])).unwrap();
        assert!(v.formats.glb_bones && !v.formats.rotations && v.request.want_rotations);
    }

    #[test]
    fn the_switches_are_booleans_defaulting_to_true() {
        type Field = fn(&GenerateBody) -> Option<bool>;
        type Value = fn(&GenerateRequest) -> bool;
        let switches: [(&str, GenerateBody, Field, Value); 2] = [
            (
                "foot_lock",
                GenerateBody {
                    foot_lock: Some(false),
                    ..body()
                },
                |b| b.foot_lock,
                |r| r.foot_lock,
            ),
            (
                "self_check",
                GenerateBody {
                    self_check: Some(false),
                    ..body()
                },
                |b| b.self_check,
                |r| r.self_check,
            ),
        ];
        let parsed = |json: &str| parse_json(json.as_bytes());
        for (name, off, field, value) in switches {
            assert!(!value(&check(off).unwrap().request), "{name}: false");
            let on = parsed(&format!(r#"{{"text": "a", "frames": 60, "{name}": null}}"#)).unwrap();
            assert_eq!(field(&on), None, "{name}");
            assert!(
                value(&check(on).unwrap().request),
                "{name}: null means true"
            );
            assert!(
                value(&check(body()).unwrap().request),
                "{name}: absent means true"
            );
            for bad in [r#""yes""#, "1", "[true]"] {
                let json = format!(r#"{{"text": "a", "frames": 60, "{name}": {bad}}}"#);
                let err = parsed(&json).unwrap_err();
                assert_eq!(err.kind(), "schema_mismatch", "{bad}: {err:?}");
                assert_eq!(err.field(), Some(name), "{bad}: {err:?}");
                assert!(err.to_string().contains("expected a boolean"), "{err}");
            }
        }
    }

    #[test]
    fn json_errors_name_the_field() {
        let schema = |json: &str, field: Option<&str>, rule: &str| {
            let err = parse_json(json.as_bytes()).unwrap_err();
            assert_eq!(err.kind(), "schema_mismatch", "{err:?}");
            assert_eq!(err.field(), field, "{err:?}");
            assert!(err.to_string().contains(rule), "{err}");
        };
        // text and frames are optional in the schema (a timeline replaces them), so
        // validation names the missing one, with the same kind
        let missing = check(parse_json(br#"{"frames": 60}"#).unwrap()).unwrap_err();
        assert_eq!(
            (missing.kind(), missing.field()),
            ("schema_mismatch", Some("text"))
        );
        assert!(
            missing.to_string().contains("missing field `text`"),
            "{missing}"
        );
        schema(
            r#"{"text": "a", "frames": 60, "colour": 1}"#,
            Some("colour"),
            "unknown field `colour`",
        );
        schema(
            r#"{"text": "a", "frames": "60"}"#,
            Some("frames"),
            "invalid type: string",
        );
        schema(
            r#"{"text": "a", "frames": 60, "keyframes": [{"frame": 1.5, "joints": []}]}"#,
            Some("keyframes[0].frame"),
            "invalid type: floating point",
        );
        schema(
            r#"{"text": "a", "frames": 60, "keyframes": [{"joints": []}]}"#,
            Some("keyframes[0].frame"),
            "missing field `frame`",
        );
        schema(r#"[1, 2]"#, None, "must be a JSON object, got an array");
        schema(
            r#"{"text": "a", "frames": 60, "keyframes": [[3, []]]}"#,
            Some("keyframes[0]"),
            "keyframes[0] must be a JSON object",
        );

        for bad in [
            r#"{"text": "a", "#,
            "not json",
            r#"{"text": "a", "frames": 60} x"#,
        ] {
            let err = parse_json(bad.as_bytes()).unwrap_err();
            assert_eq!(err.kind(), "malformed_json", "{bad}: {err:?}");
            assert_eq!(err.field(), None);
        }
        assert!(parse_json(br#"{"text": "a", "frames": 60, "seed": null}"#).is_ok());
    }

    #[test]
    fn random_seeds_differ() {
        assert_ne!(random_seed(), random_seed());
    }
}
