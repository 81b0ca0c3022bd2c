//! Loading and checking a model bundle (docs/contract.md section 4; the Python side
//! is `models/pmg/bundle.py`, whose checks this mirrors).
//!
//! A bundle is refused at load, never half-used: every problem (a missing key, a wrong
//! dim, a hash mismatch, a graph whose inputs are not the contract's) is a
//! [`BundleError`] naming the file (or `manifest.json:<key>`) and the problem, so a
//! broken deploy fails at start-up with a message an operator can act on. Graph
//! signatures are read from ONNX Runtime session metadata, which also proves the
//! files load in the runtime the engine will use.

use std::collections::BTreeMap;
use std::fmt;
use std::io::Read;
use std::path::{Component, Path, PathBuf};

use serde::Deserialize;
use serde_json::Value;
use sha2::{Digest, Sha256};

use crate::graph::{self, Graph};
use crate::motion::{Normalizer, FEATURE_DIM, JOINTS};
use crate::unipc;

pub const FORMAT: &str = "pmg-bundle/1";
pub const MANIFEST: &str = "manifest.json";

/// A bundle problem: `file` is a bundle-relative path or `manifest.json:<key>`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{file}: {problem}")]
pub struct BundleError {
    pub file: String,
    pub problem: String,
}

impl BundleError {
    pub fn new(file: impl Into<String>, problem: impl Into<String>) -> BundleError {
        BundleError {
            file: file.into(),
            problem: problem.into(),
        }
    }

    fn key(key: &str, problem: impl Into<String>) -> BundleError {
        BundleError::new(format!("{MANIFEST}:{key}"), problem)
    }
}

/// Why a text cannot be tokenized for this bundle.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TokenizeError {
    #[error("text has {tokens} tokens, more than the text encoder's max_tokens {max} (special tokens included; texts are never truncated)")]
    TooLong { tokens: usize, max: usize },
    #[error("text gives no tokens")]
    Empty,
    #[error("tokenizer failed: {0}")]
    Tokenizer(String),
}

#[derive(Debug, Clone, Deserialize)]
pub struct MotionInfo {
    pub fps: f64,
    pub joints: usize,
    pub feature_dim: usize,
    pub min_frames: usize,
    pub max_frames: usize,
}

#[derive(Debug, Clone, Deserialize)]
pub struct Defaults {
    pub stages: usize,
    pub steps: usize,
    pub guidance: f32,
}

#[derive(Debug, Clone, Deserialize)]
pub struct DiffusionInfo {
    pub num_train_timesteps: usize,
    pub beta_schedule: String,
    pub beta_start: f64,
    pub beta_end: f64,
    pub prediction_type: String,
}

#[derive(Debug, Clone, Deserialize)]
pub struct SamplerInfo {
    pub name: String,
    pub solver_order: usize,
    pub solver_type: String,
    pub predict_x0: bool,
    pub lower_order_final: bool,
    pub timestep_spacing: String,
    #[serde(default)]
    pub final_sigmas_type: Option<String>,
}

#[derive(Debug, Clone, Deserialize)]
pub struct TextEncoderInfo {
    pub kind: String,
    pub tokenizer: String,
    pub max_tokens: usize,
    pub dim: usize,
    /// Padding id of batched input_ids (padded positions are masked out).
    #[serde(default)]
    pub pad_id: i64,
    #[serde(default)]
    pub source: Value,
}

#[derive(Debug, Clone, Deserialize)]
pub struct ModelInfo {
    pub d_model: usize,
    pub fsd_layers: usize,
    pub tgb_layers: usize,
    pub heads: usize,
    pub ffn: usize,
    pub max_position: usize,
    #[serde(flatten)]
    pub extra: BTreeMap<String, Value>,
}

#[derive(Debug, Clone, Deserialize)]
pub struct Normalization {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

#[derive(Debug, Clone, Deserialize)]
pub struct KeyframeInfo {
    /// `[ankle, toe, ankle, toe]` metres (dims 263..267: L ankle, L toe, R ankle, R toe).
    pub contact_height: [f32; 4],
}

#[derive(Debug, Clone, Deserialize)]
pub struct GraphEntry {
    pub file: String,
    #[serde(default)]
    pub int8: Option<String>,
}

#[derive(Debug, Clone, Deserialize)]
pub struct Graphs {
    pub text_encoder: GraphEntry,
    pub fsd: GraphEntry,
    pub denoiser: GraphEntry,
    /// The denoiser split at the stage boundary: both or neither.
    #[serde(default)]
    pub prepare: Option<GraphEntry>,
    #[serde(default)]
    pub step: Option<GraphEntry>,
}

impl Graphs {
    /// A graph's entry; `None` for a stage graph the bundle does not have.
    pub fn get(&self, g: Graph) -> Option<&GraphEntry> {
        match g {
            Graph::TextEncoder => Some(&self.text_encoder),
            Graph::Fsd => Some(&self.fsd),
            Graph::Denoiser => Some(&self.denoiser),
            Graph::Prepare => self.prepare.as_ref(),
            Graph::Step => self.step.as_ref(),
        }
    }

    /// The graphs this bundle has, with their entries.
    pub fn present(&self) -> impl Iterator<Item = (Graph, &GraphEntry)> {
        Graph::ALL
            .into_iter()
            .chain(Graph::STAGE)
            .filter_map(|g| self.get(g).map(|e| (g, e)))
    }

    /// Whether the bundle has the stage graphs (`prepare` and `step`).
    pub fn has_stage(&self) -> bool {
        self.prepare.is_some() && self.step.is_some()
    }
}

/// `manifest.json`, typed. Unknown keys are allowed (and ignored).
#[derive(Debug, Clone, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub model_id: String,
    pub description: String,
    pub motion: MotionInfo,
    pub defaults: Defaults,
    pub diffusion: DiffusionInfo,
    pub sampler: SamplerInfo,
    pub text_encoder: TextEncoderInfo,
    pub model: ModelInfo,
    pub normalization: Normalization,
    pub keyframe: KeyframeInfo,
    pub graphs: Graphs,
    pub files: BTreeMap<String, String>,
    pub data: Value,
    pub training: Value,
    #[serde(default)]
    pub evaluation: Value,
}

impl Manifest {
    /// The UniPC configuration this bundle asks for.
    pub fn unipc_config(&self) -> unipc::Config {
        unipc::Config {
            num_train_timesteps: self.diffusion.num_train_timesteps,
            beta_start: self.diffusion.beta_start,
            beta_end: self.diffusion.beta_end,
            solver_order: self.sampler.solver_order,
            solver_type: if self.sampler.solver_type == "bh1" {
                unipc::SolverType::Bh1
            } else {
                unipc::SolverType::Bh2
            },
            lower_order_final: self.sampler.lower_order_final,
            prediction: if self.diffusion.prediction_type == "epsilon" {
                unipc::Prediction::Epsilon
            } else {
                unipc::Prediction::Sample
            },
            disable_corrector: Vec::new(),
        }
    }
}

/// What [`Bundle::load_with`] checks.
#[derive(Debug, Clone)]
pub struct LoadOptions {
    /// Check the sha256 of every file listed in `files`.
    pub verify_hashes: bool,
    /// Open every graph (and int8 variant) in ONNX Runtime and check its signature.
    pub check_graphs: bool,
    /// The ONNX Runtime library; `None`: `ORT_DYLIB_PATH`, else the system's.
    pub ort_dylib: Option<PathBuf>,
}

impl Default for LoadOptions {
    fn default() -> LoadOptions {
        LoadOptions {
            verify_hashes: true,
            check_graphs: true,
            ort_dylib: None,
        }
    }
}

/// A checked bundle.
pub struct Bundle {
    pub dir: PathBuf,
    pub manifest: Manifest,
    /// Truncation and padding off (texts are never truncated; the engine pads).
    pub tokenizer: tokenizers::Tokenizer,
    pub normalizer: Normalizer,
}

impl fmt::Debug for Bundle {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Bundle")
            .field("dir", &self.dir)
            .field("model_id", &self.manifest.model_id)
            .finish_non_exhaustive()
    }
}

// Required keys of each section (contract section 4), as pmg/bundle.py REQUIRED.
const REQUIRED: &[(&str, &[&str])] = &[
    ("format", &[]),
    ("model_id", &[]),
    ("description", &[]),
    (
        "motion",
        &["fps", "joints", "feature_dim", "min_frames", "max_frames"],
    ),
    ("defaults", &["stages", "steps", "guidance"]),
    (
        "diffusion",
        &[
            "num_train_timesteps",
            "beta_schedule",
            "beta_start",
            "beta_end",
            "prediction_type",
        ],
    ),
    (
        "sampler",
        &[
            "name",
            "solver_order",
            "solver_type",
            "predict_x0",
            "lower_order_final",
            "timestep_spacing",
        ],
    ),
    ("text_encoder", &["kind", "tokenizer", "max_tokens", "dim"]),
    (
        "model",
        &[
            "d_model",
            "fsd_layers",
            "tgb_layers",
            "heads",
            "ffn",
            "max_position",
        ],
    ),
    ("normalization", &["mean", "std"]),
    ("keyframe", &["contact_height"]),
    ("graphs", &["text_encoder", "fsd", "denoiser"]),
    ("files", &[]),
    ("data", &["name", "license", "attribution"]),
    ("training", &[]),
];

pub const TEXT_KINDS: &[&str] = &["minilm-l6-v2", "clip-vit-b32", "tiny-random"];

/// sha256 of a file, lowercase hex.
pub fn sha256_file(path: &Path) -> std::io::Result<String> {
    let mut f = std::fs::File::open(path)?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf)?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(hex::encode(h.finalize()))
}

fn safe_rel(rel: &str, key: &str) -> Result<(), BundleError> {
    if rel.is_empty() {
        return Err(BundleError::key(key, "must be a non-empty relative path"));
    }
    let p = Path::new(rel);
    let ok = !rel.contains('\\')
        && rel != MANIFEST
        && p.components().all(|c| matches!(c, Component::Normal(_)));
    if ok {
        Ok(())
    } else {
        Err(BundleError::new(
            rel,
            format!("not a valid bundle-relative path (in {MANIFEST}:{key})"),
        ))
    }
}

fn check_structure(v: &Value) -> Result<(), BundleError> {
    let m = v
        .as_object()
        .ok_or_else(|| BundleError::new(MANIFEST, "must be a JSON object"))?;
    match m.get("format") {
        None => return Err(BundleError::key("format", "missing")),
        Some(f) if f.as_str() != Some(FORMAT) => {
            return Err(BundleError::key(
                "format",
                format!("must be {FORMAT:?}, got {f}"),
            ))
        }
        _ => {}
    }
    for (sec, keys) in REQUIRED {
        let s = m
            .get(*sec)
            .ok_or_else(|| BundleError::key(sec, "missing required key"))?;
        if keys.is_empty() {
            continue;
        }
        let o = s
            .as_object()
            .ok_or_else(|| BundleError::key(sec, "must be an object"))?;
        for k in *keys {
            if !o.contains_key(*k) {
                return Err(BundleError::key(
                    &format!("{sec}.{k}"),
                    "missing required key",
                ));
            }
        }
    }
    for k in ["files", "training"] {
        if !m[k].is_object() {
            return Err(BundleError::key(k, "must be an object"));
        }
    }
    Ok(())
}

fn check_values(m: &Manifest) -> Result<(), BundleError> {
    if m.model_id.is_empty() {
        return Err(BundleError::key("model_id", "must be a non-empty string"));
    }
    let mo = &m.motion;
    if mo.feature_dim != FEATURE_DIM {
        return Err(BundleError::key(
            "motion.feature_dim",
            format!("must be {FEATURE_DIM}, got {}", mo.feature_dim),
        ));
    }
    if mo.joints != JOINTS {
        return Err(BundleError::key(
            "motion.joints",
            format!("must be {JOINTS}, got {}", mo.joints),
        ));
    }
    if !(mo.fps.is_finite() && mo.fps > 0.0) {
        return Err(BundleError::key(
            "motion.fps",
            format!("must be a positive number, got {}", mo.fps),
        ));
    }
    if mo.min_frames < 1 || mo.min_frames > mo.max_frames {
        return Err(BundleError::key(
            "motion.min_frames",
            format!(
                "must be in 1..=max_frames ({}), got {}",
                mo.max_frames, mo.min_frames
            ),
        ));
    }
    if mo.max_frames > m.model.max_position {
        return Err(BundleError::key(
            "motion.max_frames",
            format!(
                "{} is more than model.max_position {}",
                mo.max_frames, m.model.max_position
            ),
        ));
    }
    if m.model.heads == 0 || !m.model.d_model.is_multiple_of(m.model.heads) {
        return Err(BundleError::key("model.heads", "must divide model.d_model"));
    }
    let d = &m.defaults;
    if d.stages < 1 {
        return Err(BundleError::key("defaults.stages", "must be >= 1"));
    }
    if d.steps < 1 || d.steps > m.diffusion.num_train_timesteps {
        return Err(BundleError::key(
            "defaults.steps",
            "must be in 1..=num_train_timesteps",
        ));
    }
    if !d.guidance.is_finite() {
        return Err(BundleError::key(
            "defaults.guidance",
            "must be a finite number",
        ));
    }

    // the only diffusion/sampler settings implemented (as pmg/bundle.py)
    let df = &m.diffusion;
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-12 * b.abs().max(a.abs());
    let checks: [(&str, bool, String); 11] = [
        (
            "diffusion.num_train_timesteps",
            df.num_train_timesteps == 1000,
            df.num_train_timesteps.to_string(),
        ),
        (
            "diffusion.beta_schedule",
            df.beta_schedule == "linear",
            df.beta_schedule.clone(),
        ),
        (
            "diffusion.beta_start",
            close(df.beta_start, 1e-4),
            df.beta_start.to_string(),
        ),
        (
            "diffusion.beta_end",
            close(df.beta_end, 0.02),
            df.beta_end.to_string(),
        ),
        (
            "diffusion.prediction_type",
            df.prediction_type == "sample",
            df.prediction_type.clone(),
        ),
        (
            "sampler.name",
            m.sampler.name == "unipc",
            m.sampler.name.clone(),
        ),
        (
            "sampler.solver_order",
            m.sampler.solver_order == 2,
            m.sampler.solver_order.to_string(),
        ),
        (
            "sampler.solver_type",
            m.sampler.solver_type == "bh2",
            m.sampler.solver_type.clone(),
        ),
        (
            "sampler.predict_x0",
            m.sampler.predict_x0,
            m.sampler.predict_x0.to_string(),
        ),
        (
            "sampler.lower_order_final",
            m.sampler.lower_order_final,
            m.sampler.lower_order_final.to_string(),
        ),
        (
            "sampler.timestep_spacing",
            m.sampler.timestep_spacing == "linspace",
            m.sampler.timestep_spacing.clone(),
        ),
    ];
    for (key, ok, got) in checks {
        if !ok {
            return Err(BundleError::key(
                key,
                format!("{got} is not implemented (docs/contract.md section 3 fixes this setting)"),
            ));
        }
    }
    if let Some(f) = &m.sampler.final_sigmas_type {
        if f != "zero" {
            return Err(BundleError::key(
                "sampler.final_sigmas_type",
                format!("must be \"zero\", got {f:?}"),
            ));
        }
    }

    let te = &m.text_encoder;
    if !TEXT_KINDS.contains(&te.kind.as_str()) {
        return Err(BundleError::key(
            "text_encoder.kind",
            format!(
                "must be one of {}, got {:?}",
                TEXT_KINDS.join(", "),
                te.kind
            ),
        ));
    }
    if te.max_tokens < 2 {
        return Err(BundleError::key("text_encoder.max_tokens", "must be >= 2"));
    }
    if te.dim == 0 {
        return Err(BundleError::key("text_encoder.dim", "must be >= 1"));
    }
    safe_rel(&te.tokenizer, "text_encoder.tokenizer")?;

    let n = &m.normalization;
    for (key, v) in [
        ("normalization.mean", &n.mean),
        ("normalization.std", &n.std),
    ] {
        if v.len() != FEATURE_DIM {
            return Err(BundleError::key(
                key,
                format!("must have {FEATURE_DIM} values, got {}", v.len()),
            ));
        }
        if let Some(i) = v.iter().position(|x| !x.is_finite()) {
            return Err(BundleError::key(
                key,
                format!("dim {i} is not a finite float32"),
            ));
        }
    }
    if let Some(i) = n.std.iter().position(|x| x.is_nan() || *x <= 0.0) {
        return Err(BundleError::key(
            "normalization.std",
            format!("must be > 0 everywhere (dim {i} is not)"),
        ));
    }
    if m.keyframe.contact_height.iter().any(|h| !h.is_finite()) {
        return Err(BundleError::key(
            "keyframe.contact_height",
            "must be 4 finite numbers",
        ));
    }

    if m.graphs.prepare.is_some() != m.graphs.step.is_some() {
        let (has, lacks) = if m.graphs.prepare.is_some() {
            ("prepare", "step")
        } else {
            ("step", "prepare")
        };
        return Err(BundleError::key(
            "graphs",
            format!("has {has:?} without {lacks:?}: the stage graphs come as a pair"),
        ));
    }
    for (g, e) in m.graphs.present() {
        safe_rel(&e.file, &format!("graphs.{}.file", g.name()))?;
        if let Some(i8) = &e.int8 {
            safe_rel(i8, &format!("graphs.{}.int8", g.name()))?;
        }
    }
    for (rel, h) in &m.files {
        safe_rel(rel, "files")?;
        if h.len() != 64
            || !h
                .bytes()
                .all(|c| c.is_ascii_digit() || (b'a'..=b'f').contains(&c))
        {
            return Err(BundleError::new(
                rel.as_str(),
                format!("sha256 in {MANIFEST}:files is not 64 lowercase hex digits"),
            ));
        }
    }
    for k in ["name", "license", "attribution"] {
        if !m.data.get(k).is_some_and(Value::is_string) {
            return Err(BundleError::key(&format!("data.{k}"), "must be a string"));
        }
    }
    Ok(())
}

impl Bundle {
    /// Load and check a bundle with every check on ([`LoadOptions::default`]).
    pub fn load(dir: &Path) -> Result<Bundle, BundleError> {
        Bundle::load_with(dir, &LoadOptions::default())
    }

    pub fn load_with(dir: &Path, opts: &LoadOptions) -> Result<Bundle, BundleError> {
        if !dir.is_dir() {
            return Err(BundleError::new(
                dir.display().to_string(),
                "bundle directory does not exist",
            ));
        }
        let mpath = dir.join(MANIFEST);
        let text = std::fs::read_to_string(&mpath).map_err(|e| {
            BundleError::new(MANIFEST, format!("cannot read {}: {e}", mpath.display()))
        })?;
        let value: Value = serde_json::from_str(&text)
            .map_err(|e| BundleError::new(MANIFEST, format!("not valid JSON: {e}")))?;
        check_structure(&value)?;
        let manifest: Manifest = serde_json::from_value(value)
            .map_err(|e| BundleError::new(MANIFEST, format!("bad value: {e}")))?;
        check_values(&manifest)?;

        // every named file is listed, every listed file exists (and matches its hash)
        let mut needed: Vec<(String, String)> = vec![(
            manifest.text_encoder.tokenizer.clone(),
            "text_encoder.tokenizer".into(),
        )];
        for (g, e) in manifest.graphs.present() {
            needed.push((e.file.clone(), format!("graphs.{}.file", g.name())));
            if let Some(i8) = &e.int8 {
                needed.push((i8.clone(), format!("graphs.{}.int8", g.name())));
            }
        }
        for (rel, key) in &needed {
            if !manifest.files.contains_key(rel) {
                return Err(BundleError::new(
                    rel.as_str(),
                    format!("named by {MANIFEST}:{key} but not listed in {MANIFEST}:files"),
                ));
            }
        }
        for (rel, want) in &manifest.files {
            let p = dir.join(rel);
            if !p.is_file() {
                return Err(BundleError::new(
                    rel.as_str(),
                    "listed in manifest.json:files but missing from the bundle",
                ));
            }
            if opts.verify_hashes {
                let got = sha256_file(&p)
                    .map_err(|e| BundleError::new(rel.as_str(), format!("cannot read: {e}")))?;
                if &got != want {
                    return Err(BundleError::new(
                        rel.as_str(),
                        format!("sha256 mismatch: manifest says {want}, file has {got}"),
                    ));
                }
            }
        }

        let mut tokenizer = tokenizers::Tokenizer::from_file(
            dir.join(&manifest.text_encoder.tokenizer),
        )
        .map_err(|e| {
            BundleError::new(
                manifest.text_encoder.tokenizer.as_str(),
                format!("not a tokenizer: {e}"),
            )
        })?;
        tokenizer.with_truncation(None).map_err(|e| {
            BundleError::new(manifest.text_encoder.tokenizer.as_str(), e.to_string())
        })?;
        tokenizer.with_padding(None);

        let normalizer = Normalizer::new(
            manifest.normalization.mean.clone(),
            manifest.normalization.std.clone(),
        );
        let bundle = Bundle {
            dir: dir.to_path_buf(),
            manifest,
            tokenizer,
            normalizer,
        };

        // the empty text (the unconditional branch) must tokenize
        bundle.tokenize("").map_err(|e| {
            BundleError::new(
                bundle.manifest.text_encoder.tokenizer.as_str(),
                format!("the empty text: {e}"),
            )
        })?;

        if opts.check_graphs {
            let env = graph::ort_environment(opts.ort_dylib.as_deref())
                .map_err(|e| BundleError::new("onnxruntime", e.to_string()))?;
            let dims = bundle.graph_dims();
            for (g, e) in bundle.manifest.graphs.present() {
                for rel in std::iter::once(&e.file).chain(e.int8.iter()) {
                    graph::check_graph_file(env, g, &bundle.dir.join(rel), &dims)
                        .map_err(|problem| BundleError::new(rel.as_str(), problem))?;
                }
            }
        }
        Ok(bundle)
    }

    pub fn model_id(&self) -> &str {
        &self.manifest.model_id
    }

    /// The static dims the graphs must agree with.
    pub fn graph_dims(&self) -> graph::GraphDims {
        graph::GraphDims {
            text_dim: self.manifest.text_encoder.dim,
            d_model: self.manifest.model.d_model,
            tgb_layers: self.manifest.model.tgb_layers,
        }
    }

    /// Path of a graph file (`int8`: its int8 variant, when the manifest lists one).
    pub fn graph_path(&self, g: Graph, int8: bool) -> Option<PathBuf> {
        let e = self.manifest.graphs.get(g)?;
        if int8 {
            e.int8.as_ref().map(|f| self.dir.join(f))
        } else {
            Some(self.dir.join(&e.file))
        }
    }

    /// Token ids of `text` (special tokens included), at most `max_tokens` of them.
    pub fn tokenize(&self, text: &str) -> Result<Vec<i64>, TokenizeError> {
        let enc = self
            .tokenizer
            .encode(text, true)
            .map_err(|e| TokenizeError::Tokenizer(e.to_string()))?;
        let ids = enc.get_ids();
        let max = self.manifest.text_encoder.max_tokens;
        if ids.len() > max {
            return Err(TokenizeError::TooLong {
                tokens: ids.len(),
                max,
            });
        }
        if ids.is_empty() {
            return Err(TokenizeError::Empty);
        }
        Ok(ids.iter().map(|&i| i as i64).collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn safe_paths() {
        assert!(safe_rel("a/b.onnx", "k").is_ok());
        assert!(safe_rel("golden/x.npy", "k").is_ok());
        for bad in [
            "",
            "/abs",
            "../up",
            "a/../b",
            "a\\b",
            "manifest.json",
            "./x",
        ] {
            assert!(safe_rel(bad, "k").is_err(), "{bad}");
        }
    }

    #[test]
    fn structure_errors_name_the_key() {
        let e = check_structure(&serde_json::json!({"format": "pmg-bundle/1"})).unwrap_err();
        assert_eq!(e.file, "manifest.json:model_id");
        let e = check_structure(&serde_json::json!({"format": "x"})).unwrap_err();
        assert_eq!(e.file, "manifest.json:format");
    }
}
