//! The bundle's graphs as ONNX Runtime sees them (the three every bundle has, and the
//! optional pair that splits the denoiser at the stage boundary): the process-wide ONNX Runtime
//! environment, each graph's inputs and outputs as the contract names them
//! (docs/contract.md section 4), and the check of a graph file's signature.
//!
//! The bundle loader checks its graph files with this at load, and the backend opens
//! its sessions in the same environment and checks them the same way. It uses neither,
//! so the dependencies go one way: `bundle -> graph`, `backend -> graph, bundle`.
//! ort allows one environment per process and cannot build a second one after the
//! first is dropped, so it lives in a static.

use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};

use ort::environment::Environment;
use ort::session::builder::GraphOptimizationLevel;
use ort::session::Session;
use ort::value::{Outlet, TensorElementType, ValueType};

use crate::motion::FEATURE_DIM;

/// Why the ONNX Runtime environment could not be made.
#[derive(Debug, thiserror::Error)]
pub enum RuntimeError {
    #[error("cannot load the ONNX Runtime library {path}: {message}")]
    Dylib { path: String, message: String },
    #[error("ONNX Runtime: {0}")]
    Ort(String),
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
pub fn ort_environment(dylib: Option<&Path>) -> Result<&'static Environment, RuntimeError> {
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
                return Err(RuntimeError::Dylib {
                    path: path.display().to_string(),
                    message: "no such file (set ORT_DYLIB_PATH or pass the library path)".into(),
                });
            }
            ort::init_from(&path).map_err(|e| RuntimeError::Dylib {
                path: path.display().to_string(),
                message: e.to_string(),
            })?
        }
        // ort's own fallback (`ort::init()`) panics when no library loads, so a
        // missing path is reported here instead.
        None => {
            return Err(RuntimeError::Dylib {
                path: "(none)".into(),
                message: "no ONNX Runtime library given: set ORT_DYLIB_PATH or pass --ort-dylib \
                          (scripts/ort-env.sh installs one from the onnxruntime wheel)"
                    .into(),
            })
        }
    };
    let env = builder
        .with_name("pmg")
        .build()
        .map_err(|e| RuntimeError::Ort(e.to_string()))?;
    Ok(ENV.get_or_init(|| env))
}

/// The bundle's graphs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Graph {
    TextEncoder,
    Fsd,
    Denoiser,
    /// Once per stage: every TGB's keys and values of the obtained frames and of the
    /// semantics (optional, with `Step`).
    Prepare,
    /// The denoiser call of one step, from `Prepare`'s keys and values.
    Step,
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
    /// `2 * tgb_layers * d_model`: keys then values of every TGB.
    StageKv,
}

/// One input or output of a graph: name, element type, rank, last dim.
pub type TensorSpec = (&'static str, Elem, usize, LastDim);

/// The dims the graphs' static shapes must agree with (from the manifest).
#[derive(Debug, Clone, Copy)]
pub struct GraphDims {
    pub text_dim: usize,
    pub d_model: usize,
    pub tgb_layers: usize,
}

impl GraphDims {
    /// Width of a `frame_kv` / `text_kv` row.
    pub fn stage_kv(&self) -> usize {
        2 * self.tgb_layers * self.d_model
    }
}

impl Graph {
    /// The graphs every bundle has.
    pub const ALL: [Graph; 3] = [Graph::TextEncoder, Graph::Fsd, Graph::Denoiser];
    /// The optional pair (both or neither).
    pub const STAGE: [Graph; 2] = [Graph::Prepare, Graph::Step];

    pub fn name(self) -> &'static str {
        match self {
            Graph::TextEncoder => "text_encoder",
            Graph::Fsd => "fsd",
            Graph::Denoiser => "denoiser",
            Graph::Prepare => "prepare",
            Graph::Step => "step",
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
            Graph::Prepare => &[
                ("cond", F32, 3, Features),
                ("cond_pos", I64, 2, Any),
                ("cond_kind", I64, 2, Any),
                ("semantics", F32, 3, DModel),
            ],
            Graph::Step => &[
                ("x", F32, 3, Features),
                ("x_pos", I64, 2, Any),
                ("x_valid", Bool, 2, Any),
                ("t", I64, 1, Any),
                ("cond_kind", I64, 2, Any),
                ("frame_kv", F32, 3, StageKv),
                ("text_kv", F32, 3, StageKv),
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
            Graph::Denoiser | Graph::Step => &[("x0", F32, 3, Features)],
            Graph::Prepare => &[("frame_kv", F32, 3, StageKv), ("text_kv", F32, 3, StageKv)],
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
                    LastDim::StageKv => Some(dims.stage_kv()),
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
