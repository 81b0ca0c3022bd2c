//! The ONNX Runtime side: one process-wide environment, the three graph sessions,
//! and padded batch calls with the contract's names and dtypes.
//!
//! `Session::run` takes `&mut self`, so a [`Backend`] is owned by one thread (the
//! engine's) and never locked. Inputs are passed as borrowed views of the batch
//! buffers ([`FsdBatch`], [`DenoiseBatch`]), which the engine keeps and refills every
//! tick, so a step allocates nothing on the host beyond what ONNX Runtime does.
//! ort allows one environment per process and cannot build a second one after the
//! first is dropped, so it lives in a static.

use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};

use ort::environment::Environment;
use ort::session::builder::GraphOptimizationLevel;
use ort::session::Session;
use ort::value::{Outlet, TensorElementType, TensorRef, ValueType};

use crate::bundle::Bundle;
use crate::motion::FEATURE_DIM;

#[derive(Debug, thiserror::Error)]
pub enum BackendError {
    #[error("cannot load the ONNX Runtime library {path}: {message}")]
    Dylib { path: String, message: String },
    #[error("ONNX Runtime: {0}")]
    Ort(String),
    #[error("{graph}: {message}")]
    Graph {
        graph: &'static str,
        message: String,
    },
    #[error("graph {graph} has no int8 variant in the bundle")]
    NoInt8 { graph: &'static str },
    /// `--device cuda` asked for, and ONNX Runtime cannot give it: never a silent CPU run.
    #[error("--device {device}: {message}")]
    Device { device: Device, message: String },
}

/// Where the graphs run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Device {
    /// ONNX Runtime's CPU execution provider.
    #[default]
    Cpu,
    /// ONNX Runtime's CUDA execution provider on this GPU (0-based). Needs the
    /// ONNX Runtime library of the `onnxruntime-gpu` wheel and the CUDA/cuDNN
    /// libraries it was built for; when any of that is missing the engine does
    /// not start (it never falls back to the CPU).
    Cuda { device_id: i32 },
}

impl std::fmt::Display for Device {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Device::Cpu => f.write_str("cpu"),
            Device::Cuda { device_id: 0 } => f.write_str("cuda"),
            Device::Cuda { device_id } => write!(f, "cuda:{device_id}"),
        }
    }
}

impl std::str::FromStr for Device {
    type Err = String;

    /// `cpu`, `cuda` (GPU 0) or `cuda:N`.
    fn from_str(s: &str) -> Result<Device, String> {
        let s = s.trim().to_ascii_lowercase();
        match s.as_str() {
            "cpu" => Ok(Device::Cpu),
            "cuda" | "gpu" => Ok(Device::Cuda { device_id: 0 }),
            _ => match s.strip_prefix("cuda:").map(str::parse::<i32>) {
                Some(Ok(device_id)) if device_id >= 0 => Ok(Device::Cuda { device_id }),
                _ => Err(format!(
                    "unknown device {s:?}: expected cpu, cuda or cuda:N"
                )),
            },
        }
    }
}

/// The CUDA execution provider set to fail session creation when it cannot be
/// registered (ort's default is to log and fall back to the CPU).
fn cuda_provider(device_id: i32) -> ort::ep::ExecutionProviderDispatch {
    ort::ep::CUDA::default()
        .with_device_id(device_id)
        .build()
        .error_on_failure()
}

/// Fails unless the loaded ONNX Runtime library was built with `device`'s provider.
/// `dylib` is the library's path, for the message.
pub fn check_device(device: Device, dylib: Option<&Path>) -> Result<(), BackendError> {
    use ort::ep::ExecutionProvider;
    match device {
        Device::Cpu => Ok(()),
        Device::Cuda { .. } => match ort::ep::CUDA::is_available() {
            Ok(true) => Ok(()),
            Ok(false) => Err(BackendError::Device {
                device,
                message: format!(
                    "the ONNX Runtime library{} has no CUDA execution provider (it is a CPU-only \
                     build); install the onnxruntime-gpu wheel and point ORT_DYLIB_PATH or \
                     --ort-dylib at its libonnxruntime.so, or run with --device cpu",
                    dylib
                        .map(|p| format!(" {}", p.display()))
                        .unwrap_or_default()
                ),
            }),
            Err(e) => Err(BackendError::Device {
                device,
                message: format!("cannot list ONNX Runtime's execution providers: {e}"),
            }),
        },
    }
}

fn ort_err(e: impl std::fmt::Display) -> BackendError {
    BackendError::Ort(e.to_string())
}

static ENV: OnceLock<Environment> = OnceLock::new();
static ENV_INIT: Mutex<()> = Mutex::new(());

/// The ONNX Runtime library path the environment is created from: `dylib`, else
/// `ORT_DYLIB_PATH`, else `None` (an error: the library must be named).
pub fn resolve_dylib(dylib: Option<&Path>) -> Option<PathBuf> {
    dylib.map(Path::to_path_buf).or_else(|| {
        std::env::var_os("ORT_DYLIB_PATH")
            .filter(|s| !s.is_empty())
            .map(PathBuf::from)
    })
}

/// The process-wide ONNX Runtime environment, created on first use from
/// [`resolve_dylib`]. Later calls return it whatever `dylib` they pass (the library
/// can be loaded only once per process).
pub fn ort_environment(dylib: Option<&Path>) -> Result<&'static Environment, BackendError> {
    if let Some(env) = ENV.get() {
        return Ok(env);
    }
    let _guard = ENV_INIT.lock().unwrap_or_else(|p| p.into_inner());
    if let Some(env) = ENV.get() {
        return Ok(env);
    }
    let builder = match resolve_dylib(dylib) {
        Some(path) => {
            if !path.exists() {
                return Err(BackendError::Dylib {
                    path: path.display().to_string(),
                    message: "no such file (set ORT_DYLIB_PATH or pass the library path)".into(),
                });
            }
            ort::init_from(&path).map_err(|e| BackendError::Dylib {
                path: path.display().to_string(),
                message: e.to_string(),
            })?
        }
        // ort's own fallback (`ort::init()`) panics when no library loads, so a
        // missing path is reported here instead.
        None => {
            return Err(BackendError::Dylib {
                path: "(none)".into(),
                message: "no ONNX Runtime library given: set ORT_DYLIB_PATH or pass --ort-dylib \
                          (scripts/ort-env.sh installs one from the onnxruntime wheel)"
                    .into(),
            })
        }
    };
    let env = builder.with_name("pmg").build().map_err(ort_err)?;
    Ok(ENV.get_or_init(|| env))
}

/// The bundle's three graphs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Graph {
    TextEncoder,
    Fsd,
    Denoiser,
}

/// Element types the graphs use.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Elem {
    F32,
    I64,
    Bool,
}

impl Elem {
    fn ort(self) -> TensorElementType {
        match self {
            Elem::F32 => TensorElementType::Float32,
            Elem::I64 => TensorElementType::Int64,
            Elem::Bool => TensorElementType::Bool,
        }
    }
}

/// A last dimension a graph tensor must have when the graph makes it static.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LastDim {
    Any,
    Features,
    TextDim,
    DModel,
}

/// One input or output of a graph: name, element type, rank, last dim.
pub type TensorSpec = (&'static str, Elem, usize, LastDim);

/// The dims the graphs' static shapes must agree with (from the manifest).
#[derive(Debug, Clone, Copy)]
pub struct GraphDims {
    pub text_dim: usize,
    pub d_model: usize,
}

impl Graph {
    pub const ALL: [Graph; 3] = [Graph::TextEncoder, Graph::Fsd, Graph::Denoiser];

    pub fn name(self) -> &'static str {
        match self {
            Graph::TextEncoder => "text_encoder",
            Graph::Fsd => "fsd",
            Graph::Denoiser => "denoiser",
        }
    }

    /// The contract's inputs (docs/contract.md section 4).
    pub fn inputs(self) -> &'static [TensorSpec] {
        use Elem::*;
        use LastDim::*;
        match self {
            Graph::TextEncoder => &[("input_ids", I64, 2, Any), ("attention_mask", I64, 2, Any)],
            Graph::Fsd => &[
                ("text", F32, 3, TextDim),
                ("text_valid", Bool, 2, Any),
                ("cond", F32, 3, Features),
                ("cond_pos", I64, 2, Any),
                ("cond_kind", I64, 2, Any),
            ],
            Graph::Denoiser => &[
                ("x", F32, 3, Features),
                ("x_pos", I64, 2, Any),
                ("x_valid", Bool, 2, Any),
                ("t", I64, 1, Any),
                ("cond", F32, 3, Features),
                ("cond_pos", I64, 2, Any),
                ("cond_kind", I64, 2, Any),
                ("semantics", F32, 3, DModel),
                ("text_valid", Bool, 2, Any),
            ],
        }
    }

    pub fn outputs(self) -> &'static [TensorSpec] {
        use Elem::*;
        use LastDim::*;
        match self {
            Graph::TextEncoder => &[("token_features", F32, 3, TextDim)],
            Graph::Fsd => &[("semantics", F32, 3, DModel)],
            Graph::Denoiser => &[("x0", F32, 3, Features)],
        }
    }
}

fn check_outlets(
    kind: &str,
    got: &[Outlet],
    want: &[TensorSpec],
    dims: &GraphDims,
) -> Result<(), String> {
    let names: Vec<&str> = got.iter().map(|o| o.name()).collect();
    let want_names: Vec<&str> = want.iter().map(|w| w.0).collect();
    for n in &names {
        if !want_names.contains(n) {
            return Err(format!(
                "unexpected {kind} {n:?}; the contract's {kind}s are {}",
                want_names.join(", ")
            ));
        }
    }
    for &(name, elem, rank, last) in want {
        let o = got
            .iter()
            .find(|o| o.name() == name)
            .ok_or_else(|| format!("missing {kind} {name:?} (has {})", names.join(", ")))?;
        match o.dtype() {
            ValueType::Tensor { ty, shape, .. } => {
                if *ty != elem.ort() {
                    return Err(format!(
                        "{kind} {name:?} has element type {ty}, expected {}",
                        elem.ort()
                    ));
                }
                if shape.len() != rank {
                    return Err(format!(
                        "{kind} {name:?} has rank {}, expected {rank}",
                        shape.len()
                    ));
                }
                let want_last = match last {
                    LastDim::Any => None,
                    LastDim::Features => Some(FEATURE_DIM),
                    LastDim::TextDim => Some(dims.text_dim),
                    LastDim::DModel => Some(dims.d_model),
                };
                if let (Some(w), Some(&d)) = (want_last, shape.last()) {
                    if d >= 0 && d as usize != w {
                        return Err(format!("{kind} {name:?} has last dim {d}, expected {w}"));
                    }
                }
            }
            other => return Err(format!("{kind} {name:?} is not a tensor ({other:?})")),
        }
    }
    Ok(())
}

/// Check a session's inputs and outputs against the contract.
pub fn check_signature(g: Graph, session: &Session, dims: &GraphDims) -> Result<(), String> {
    check_outlets("input", session.inputs(), g.inputs(), dims)?;
    check_outlets("output", session.outputs(), g.outputs(), dims)
}

/// Open `path` in ONNX Runtime (no optimization: only the signature is read) and check it.
pub fn check_graph_file(
    env: &Environment,
    g: Graph,
    path: &Path,
    dims: &GraphDims,
) -> Result<(), String> {
    let session = Session::builder(env)
        .map_err(|e| e.to_string())?
        .with_optimization_level(GraphOptimizationLevel::Disable)
        .map_err(|e| e.to_string())?
        .commit_from_file(path)
        .map_err(|e| format!("ONNX Runtime cannot load it: {e}"))?;
    check_signature(g, &session, dims)
}

/// How the engine's sessions are made.
#[derive(Debug, Clone, Default)]
pub struct BackendConfig {
    pub ort_dylib: Option<PathBuf>,
    /// Intra-op threads per session (0: ONNX Runtime's default).
    pub intra_threads: usize,
    /// Use the int8 variant of every graph that has one.
    pub int8: bool,
    /// Where the graphs run.
    pub device: Device,
}

/// The FSD inputs of one call, `[b, l, ...]` row-major, padding zero/false.
#[derive(Debug, Default, Clone)]
pub struct FsdBatch {
    pub b: usize,
    pub l: usize,
    pub c: usize,
    pub text: Vec<f32>,
    pub text_valid: Vec<bool>,
    pub cond: Vec<f32>,
    pub cond_pos: Vec<i64>,
    pub cond_kind: Vec<i64>,
}

impl FsdBatch {
    /// Resize for `b` rows of `l` text tokens (`text_dim` each) and `c` cond slots; all zero.
    pub fn reset(&mut self, b: usize, l: usize, c: usize, text_dim: usize) {
        self.b = b;
        self.l = l;
        self.c = c;
        refill(&mut self.text, b * l * text_dim, 0.0);
        refill(&mut self.text_valid, b * l, false);
        refill(&mut self.cond, b * c * FEATURE_DIM, 0.0);
        refill(&mut self.cond_pos, b * c, 0);
        refill(&mut self.cond_kind, b * c, 0);
    }
}

/// The denoiser inputs of one call, `[b, ...]` row-major, padding zero/false.
#[derive(Debug, Default, Clone)]
pub struct DenoiseBatch {
    pub b: usize,
    pub g: usize,
    pub c: usize,
    pub l: usize,
    pub x: Vec<f32>,
    pub x_pos: Vec<i64>,
    pub x_valid: Vec<bool>,
    pub t: Vec<i64>,
    pub cond: Vec<f32>,
    pub cond_pos: Vec<i64>,
    pub cond_kind: Vec<i64>,
    pub semantics: Vec<f32>,
    pub text_valid: Vec<bool>,
}

impl DenoiseBatch {
    pub fn reset(&mut self, b: usize, g: usize, c: usize, l: usize, d_model: usize) {
        self.b = b;
        self.g = g;
        self.c = c;
        self.l = l;
        refill(&mut self.x, b * g * FEATURE_DIM, 0.0);
        refill(&mut self.x_pos, b * g, 0);
        refill(&mut self.x_valid, b * g, false);
        refill(&mut self.t, b, 0);
        refill(&mut self.cond, b * c * FEATURE_DIM, 0.0);
        refill(&mut self.cond_pos, b * c, 0);
        refill(&mut self.cond_kind, b * c, 0);
        refill(&mut self.semantics, b * l * d_model, 0.0);
        refill(&mut self.text_valid, b * l, false);
    }
}

fn refill<T: Clone>(v: &mut Vec<T>, n: usize, x: T) {
    v.clear();
    v.resize(n, x);
}

/// The three sessions.
pub struct Backend {
    text_encoder: Session,
    fsd: Session,
    denoiser: Session,
    dims: GraphDims,
    pad_id: i64,
    /// Which graphs run their int8 variant.
    pub int8: Vec<Graph>,
    pub device: Device,
}

impl std::fmt::Debug for Backend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Backend")
            .field("dims", &self.dims)
            .field("int8", &self.int8)
            .field("device", &self.device)
            .finish()
    }
}

fn open(
    env: &Environment,
    path: &Path,
    threads: usize,
    device: Device,
) -> Result<Session, BackendError> {
    let mut b = Session::builder(env)
        .map_err(ort_err)?
        .with_optimization_level(GraphOptimizationLevel::Level3)
        .map_err(ort_err)?;
    if let Device::Cuda { device_id } = device {
        b = b
            .with_execution_providers([cuda_provider(device_id)])
            .map_err(|e| BackendError::Device {
                device,
                message: format!("ONNX Runtime cannot use the CUDA execution provider: {e}"),
            })?;
    }
    // Idle pool threads that spin steal the core the next graph's call needs (three
    // sessions run one after another): on 2 cores, 2 threads ran 1.3-1.5x faster without it.
    b = b.with_intra_op_spinning(false).map_err(ort_err)?;
    if threads > 0 {
        b = b
            .with_intra_threads(threads)
            .map_err(ort_err)?
            .with_inter_threads(1)
            .map_err(ort_err)?;
    }
    b.commit_from_file(path).map_err(|e| match device {
        Device::Cpu => ort_err(e),
        // e.g. no GPU, or a CUDA/cuDNN library missing: say it is the device
        Device::Cuda { .. } => BackendError::Device {
            device,
            message: format!("ONNX Runtime cannot create the session on {device}: {e}"),
        },
    })
}

impl Backend {
    /// Open the bundle's graphs (int8 variants where asked for and present; with
    /// `int8` on and no variant at all, an error) and check their signatures.
    pub fn load(bundle: &Bundle, cfg: &BackendConfig) -> Result<Backend, BackendError> {
        let env = ort_environment(cfg.ort_dylib.as_deref())?;
        check_device(
            cfg.device,
            resolve_dylib(cfg.ort_dylib.as_deref()).as_deref(),
        )?;
        let dims = bundle.graph_dims();
        let mut int8 = Vec::new();
        let mut sessions = Vec::with_capacity(3);
        for g in Graph::ALL {
            let use8 = cfg.int8 && bundle.manifest.graphs.get(g).int8.is_some();
            if use8 {
                int8.push(g);
            }
            let path = bundle
                .graph_path(g, use8)
                .expect("graph file named by the manifest");
            let s = open(env, &path, cfg.intra_threads, cfg.device).map_err(|e| match e {
                // the device error names the flag; keep it first
                BackendError::Device { device, message } => BackendError::Device {
                    device,
                    message: format!("{}: {message}", g.name()),
                },
                e => BackendError::Graph {
                    graph: g.name(),
                    message: e.to_string(),
                },
            })?;
            check_signature(g, &s, &dims).map_err(|message| BackendError::Graph {
                graph: g.name(),
                message,
            })?;
            sessions.push(s);
        }
        if cfg.int8 && int8.is_empty() {
            return Err(BackendError::NoInt8 { graph: "any" });
        }
        let denoiser = sessions.pop().expect("3 sessions");
        let fsd = sessions.pop().expect("3 sessions");
        let text_encoder = sessions.pop().expect("3 sessions");
        Ok(Backend {
            text_encoder,
            fsd,
            denoiser,
            dims,
            pad_id: bundle.manifest.text_encoder.pad_id,
            int8,
            device: cfg.device,
        })
    }

    pub fn dims(&self) -> GraphDims {
        self.dims
    }

    /// Token features of `rows` (token ids), right-padded to the longest with
    /// `pad_id` / mask 0, in one call. Returns `(features [rows, l, text_dim], l)`.
    pub fn encode_text(&mut self, rows: &[&[i64]]) -> Result<(Vec<f32>, usize), BackendError> {
        let b = rows.len();
        let l = rows.iter().map(|r| r.len()).max().unwrap_or(0);
        if b == 0 || l == 0 {
            return Err(BackendError::Graph {
                graph: "text_encoder",
                message: "nothing to encode".into(),
            });
        }
        let mut ids = vec![self.pad_id; b * l];
        let mut mask = vec![0i64; b * l];
        for (i, r) in rows.iter().enumerate() {
            ids[i * l..i * l + r.len()].copy_from_slice(r);
            mask[i * l..i * l + r.len()].fill(1);
        }
        let dt = self.dims.text_dim;
        let outputs = self
            .text_encoder
            .run(ort::inputs![
                "input_ids" => TensorRef::from_array_view(([b, l], &ids[..])).map_err(ort_err)?,
                "attention_mask" => TensorRef::from_array_view(([b, l], &mask[..])).map_err(ort_err)?,
            ])
            .map_err(|e| BackendError::Graph {
                graph: "text_encoder",
                message: e.to_string(),
            })?;
        let out = extract(&outputs["token_features"], "text_encoder", &[b, l, dt])?;
        Ok((out.to_vec(), l))
    }

    /// FSD on a filled batch; `out` receives `[b, l, d_model]`.
    pub fn fsd(&mut self, batch: &FsdBatch, out: &mut Vec<f32>) -> Result<(), BackendError> {
        let (b, l, c) = (batch.b, batch.l, batch.c);
        let dt = self.dims.text_dim;
        let outputs = self
            .fsd
            .run(ort::inputs![
                "text" => TensorRef::from_array_view(([b, l, dt], &batch.text[..])).map_err(ort_err)?,
                "text_valid" => TensorRef::from_array_view(([b, l], &batch.text_valid[..])).map_err(ort_err)?,
                "cond" => TensorRef::from_array_view(([b, c, FEATURE_DIM], &batch.cond[..])).map_err(ort_err)?,
                "cond_pos" => TensorRef::from_array_view(([b, c], &batch.cond_pos[..])).map_err(ort_err)?,
                "cond_kind" => TensorRef::from_array_view(([b, c], &batch.cond_kind[..])).map_err(ort_err)?,
            ])
            .map_err(|e| BackendError::Graph {
                graph: "fsd",
                message: e.to_string(),
            })?;
        let sem = extract(&outputs["semantics"], "fsd", &[b, l, self.dims.d_model])?;
        out.clear();
        out.extend_from_slice(sem);
        Ok(())
    }

    /// The denoiser on a filled batch; `out` receives x0 `[b, g, 267]`.
    pub fn denoise(
        &mut self,
        batch: &DenoiseBatch,
        out: &mut Vec<f32>,
    ) -> Result<(), BackendError> {
        let (b, g, c, l) = (batch.b, batch.g, batch.c, batch.l);
        let d = self.dims.d_model;
        let outputs = self
            .denoiser
            .run(ort::inputs![
                "x" => TensorRef::from_array_view(([b, g, FEATURE_DIM], &batch.x[..])).map_err(ort_err)?,
                "x_pos" => TensorRef::from_array_view(([b, g], &batch.x_pos[..])).map_err(ort_err)?,
                "x_valid" => TensorRef::from_array_view(([b, g], &batch.x_valid[..])).map_err(ort_err)?,
                "t" => TensorRef::from_array_view(([b], &batch.t[..])).map_err(ort_err)?,
                "cond" => TensorRef::from_array_view(([b, c, FEATURE_DIM], &batch.cond[..])).map_err(ort_err)?,
                "cond_pos" => TensorRef::from_array_view(([b, c], &batch.cond_pos[..])).map_err(ort_err)?,
                "cond_kind" => TensorRef::from_array_view(([b, c], &batch.cond_kind[..])).map_err(ort_err)?,
                "semantics" => TensorRef::from_array_view(([b, l, d], &batch.semantics[..])).map_err(ort_err)?,
                "text_valid" => TensorRef::from_array_view(([b, l], &batch.text_valid[..])).map_err(ort_err)?,
            ])
            .map_err(|e| BackendError::Graph {
                graph: "denoiser",
                message: e.to_string(),
            })?;
        let x0 = extract(&outputs["x0"], "denoiser", &[b, g, FEATURE_DIM])?;
        out.clear();
        out.extend_from_slice(x0);
        Ok(())
    }
}

fn extract<'a>(
    v: &'a ort::value::DynValue,
    graph: &'static str,
    want: &[usize],
) -> Result<&'a [f32], BackendError> {
    let (shape, data) = v
        .try_extract_tensor::<f32>()
        .map_err(|e| BackendError::Graph {
            graph,
            message: e.to_string(),
        })?;
    let got: Vec<usize> = shape.iter().map(|&d| d.max(0) as usize).collect();
    if got != want {
        return Err(BackendError::Graph {
            graph,
            message: format!("output shape {got:?}, expected {want:?}"),
        });
    }
    Ok(data)
}

#[cfg(test)]
mod tests {
    use super::Device;

    #[test]
    fn devices_parse() {
        assert_eq!("cpu".parse::<Device>(), Ok(Device::Cpu));
        assert_eq!("CUDA".parse::<Device>(), Ok(Device::Cuda { device_id: 0 }));
        assert_eq!(
            "cuda:3".parse::<Device>(),
            Ok(Device::Cuda { device_id: 3 })
        );
        assert!("cuda:-1".parse::<Device>().is_err());
        assert!("tpu"
            .parse::<Device>()
            .unwrap_err()
            .contains("cpu, cuda or cuda:N"));
        for d in [
            Device::Cpu,
            Device::Cuda { device_id: 0 },
            Device::Cuda { device_id: 2 },
        ] {
            assert_eq!(d.to_string().parse::<Device>(), Ok(d));
        }
    }
}
