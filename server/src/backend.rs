//! The ONNX Runtime side: the graph sessions of a bundle and padded batch calls with
//! the contract's names and dtypes (the graphs' signatures and the process-wide
//! environment are [`crate::graph`]'s).
//!
//! When the bundle has the stage graphs, the denoiser runs split (docs/contract.md
//! section 4): `prepare` once per stage, right after the FSD on the same rows, gives
//! every TGB's keys and values of the obtained frames and the semantics; each step then
//! calls `step` with them instead of projecting them again. The unsplit `denoiser` is
//! used when there are none, with `--no-stage-cache`, and for int8 (the stage graphs
//! have no int8 variant).
//!
//! `Session::run` takes `&mut self`, so a [`Backend`] is owned by one thread (the
//! engine's) and never locked. Inputs are passed as borrowed views of the batch
//! buffers ([`FsdBatch`], [`DenoiseBatch`]), which the engine keeps and refills every
//! tick, so a step allocates nothing on the host beyond what ONNX Runtime does.

use std::path::{Path, PathBuf};

use ort::environment::Environment;
use ort::session::builder::GraphOptimizationLevel;
use ort::session::Session;
use ort::value::TensorRef;

use crate::bundle::Bundle;
use crate::graph::{
    check_signature, ort_environment, resolve_dylib, Graph, GraphDims, RuntimeError,
};
use crate::motion::FEATURE_DIM;

#[derive(Debug, thiserror::Error)]
pub enum BackendError {
    /// The ONNX Runtime library or environment.
    #[error(transparent)]
    Runtime(#[from] RuntimeError),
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
    /// Run the unsplit denoiser even when the bundle has the stage graphs.
    pub no_stage_cache: bool,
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

/// What a stage's denoiser calls share, per row: the FSD's semantics (unsplit
/// denoiser), or `prepare`'s keys and values (stage graphs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StageMemory {
    /// `semantics [l, d_model]` (and the cond slots) go to `denoiser`.
    Semantics { d_model: usize },
    /// `frame_kv [c, width]` and `text_kv [l, width]` go to `step`.
    KeysValues { width: usize },
}

impl Default for StageMemory {
    /// A batch not yet filled (its sizes are set by [`DenoiseBatch::reset`]).
    fn default() -> StageMemory {
        StageMemory::Semantics { d_model: 0 }
    }
}

/// The denoiser inputs of one call, `[b, ...]` row-major, padding zero/false. With
/// [`StageMemory::KeysValues`], `cond`, `cond_pos` and `semantics` stay empty and
/// `frame_kv`, `text_kv` are filled instead.
#[derive(Debug, Default, Clone)]
pub struct DenoiseBatch {
    pub b: usize,
    pub g: usize,
    pub c: usize,
    pub l: usize,
    pub memory: StageMemory,
    pub x: Vec<f32>,
    pub x_pos: Vec<i64>,
    pub x_valid: Vec<bool>,
    pub t: Vec<i64>,
    pub cond: Vec<f32>,
    pub cond_pos: Vec<i64>,
    pub cond_kind: Vec<i64>,
    pub semantics: Vec<f32>,
    pub frame_kv: Vec<f32>,
    pub text_kv: Vec<f32>,
    pub text_valid: Vec<bool>,
}

impl DenoiseBatch {
    pub fn reset(&mut self, b: usize, g: usize, c: usize, l: usize, memory: StageMemory) {
        self.b = b;
        self.g = g;
        self.c = c;
        self.l = l;
        self.memory = memory;
        refill(&mut self.x, b * g * FEATURE_DIM, 0.0);
        refill(&mut self.x_pos, b * g, 0);
        refill(&mut self.x_valid, b * g, false);
        refill(&mut self.t, b, 0);
        refill(&mut self.cond_kind, b * c, 0);
        refill(&mut self.text_valid, b * l, false);
        // each path's inputs sized, the other path's left empty
        let (cond, sem, kv) = match memory {
            StageMemory::Semantics { d_model } => (true, d_model, 0),
            StageMemory::KeysValues { width } => (false, 0, width),
        };
        refill(
            &mut self.cond,
            if cond { b * c * FEATURE_DIM } else { 0 },
            0.0,
        );
        refill(&mut self.cond_pos, if cond { b * c } else { 0 }, 0);
        refill(&mut self.semantics, b * l * sem, 0.0);
        refill(&mut self.frame_kv, b * c * kv, 0.0);
        refill(&mut self.text_kv, b * l * kv, 0.0);
    }
}

fn refill<T: Clone>(v: &mut Vec<T>, n: usize, x: T) {
    v.clear();
    v.resize(n, x);
}

/// Replace `dst`'s contents with `src`, keeping its allocation.
pub(crate) fn copy_into(dst: &mut Vec<f32>, src: &[f32]) {
    dst.clear();
    dst.extend_from_slice(src);
}

/// Whether a backend on `bundle` runs the denoiser split: the bundle has the stage
/// graphs, `--no-stage-cache` is off, and int8 does not pick the unsplit denoiser's
/// int8 variant (the stage graphs have none).
pub fn uses_stage_graphs(bundle: &Bundle, int8: bool, no_stage_cache: bool) -> bool {
    let denoiser8 = int8 && bundle.manifest.graphs.denoiser.int8.is_some();
    bundle.manifest.graphs.has_stage() && !no_stage_cache && !denoiser8
}

/// The split denoiser's two sessions.
struct StageSessions {
    prepare: Session,
    step: Session,
}

/// The sessions.
pub struct Backend {
    text_encoder: Session,
    fsd: Session,
    /// The unsplit denoiser; `None` when the stage graphs are used instead.
    denoiser: Option<Session>,
    stage: Option<StageSessions>,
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
            .field("stage_graphs", &self.stage.is_some())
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
        let split = uses_stage_graphs(bundle, cfg.int8, cfg.no_stage_cache);
        let mut graphs = vec![Graph::TextEncoder, Graph::Fsd];
        graphs.extend(if split {
            &Graph::STAGE[..]
        } else {
            &[Graph::Denoiser][..]
        });
        let mut sessions = Vec::with_capacity(graphs.len());
        for &g in &graphs {
            let use8 = cfg.int8
                && bundle
                    .manifest
                    .graphs
                    .get(g)
                    .is_some_and(|e| e.int8.is_some());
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
        let mut sessions = sessions.into_iter();
        let text_encoder = sessions.next().expect("text encoder session");
        let fsd = sessions.next().expect("fsd session");
        let (denoiser, stage) = if split {
            let prepare = sessions.next().expect("prepare session");
            let step = sessions.next().expect("step session");
            (None, Some(StageSessions { prepare, step }))
        } else {
            (Some(sessions.next().expect("denoiser session")), None)
        };
        Ok(Backend {
            text_encoder,
            fsd,
            denoiser,
            stage,
            dims,
            pad_id: bundle.manifest.text_encoder.pad_id,
            int8,
            device: cfg.device,
        })
    }

    /// What a stage's denoiser calls take per row (see [`StageMemory`]).
    pub fn stage_memory(&self) -> StageMemory {
        if self.stage.is_some() {
            StageMemory::KeysValues {
                width: self.dims.stage_kv(),
            }
        } else {
            StageMemory::Semantics {
                d_model: self.dims.d_model,
            }
        }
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
        copy_into(
            out,
            extract(&outputs["semantics"], "fsd", &[b, l, self.dims.d_model])?,
        );
        Ok(())
    }

    /// `prepare` on the cond slots of an FSD batch and that call's semantics
    /// `[b, l, d_model]`; `frame_kv` receives `[b, c, width]`, `text_kv` `[b, l, width]`.
    /// Needs the stage graphs ([`StageMemory::KeysValues`]).
    pub fn prepare(
        &mut self,
        batch: &FsdBatch,
        semantics: &[f32],
        frame_kv: &mut Vec<f32>,
        text_kv: &mut Vec<f32>,
    ) -> Result<(), BackendError> {
        let (b, l, c) = (batch.b, batch.l, batch.c);
        let (d, w) = (self.dims.d_model, self.dims.stage_kv());
        let stage = self.stage.as_mut().ok_or_else(|| BackendError::Graph {
            graph: "prepare",
            message: "this backend runs the unsplit denoiser".into(),
        })?;
        let outputs = stage
            .prepare
            .run(ort::inputs![
                "cond" => TensorRef::from_array_view(([b, c, FEATURE_DIM], &batch.cond[..])).map_err(ort_err)?,
                "cond_pos" => TensorRef::from_array_view(([b, c], &batch.cond_pos[..])).map_err(ort_err)?,
                "cond_kind" => TensorRef::from_array_view(([b, c], &batch.cond_kind[..])).map_err(ort_err)?,
                "semantics" => TensorRef::from_array_view(([b, l, d], semantics)).map_err(ort_err)?,
            ])
            .map_err(|e| BackendError::Graph {
                graph: "prepare",
                message: e.to_string(),
            })?;
        copy_into(
            frame_kv,
            extract(&outputs["frame_kv"], "prepare", &[b, c, w])?,
        );
        copy_into(
            text_kv,
            extract(&outputs["text_kv"], "prepare", &[b, l, w])?,
        );
        Ok(())
    }

    /// One denoiser call on a filled batch (unsplit `denoiser` or `step`, as the
    /// batch's memory says); `out` receives x0 `[b, g, 267]`.
    pub fn denoise(
        &mut self,
        batch: &DenoiseBatch,
        out: &mut Vec<f32>,
    ) -> Result<(), BackendError> {
        let (b, g, c, l) = (batch.b, batch.g, batch.c, batch.l);
        let wrong = |graph: &'static str| BackendError::Graph {
            graph,
            message: format!(
                "the batch carries {:?}, which this backend does not run",
                batch.memory
            ),
        };
        let (graph, outputs) = match batch.memory {
            StageMemory::Semantics { d_model: d } => {
                let session = self.denoiser.as_mut().ok_or_else(|| wrong("denoiser"))?;
                let outputs = session.run(ort::inputs![
                    "x" => TensorRef::from_array_view(([b, g, FEATURE_DIM], &batch.x[..])).map_err(ort_err)?,
                    "x_pos" => TensorRef::from_array_view(([b, g], &batch.x_pos[..])).map_err(ort_err)?,
                    "x_valid" => TensorRef::from_array_view(([b, g], &batch.x_valid[..])).map_err(ort_err)?,
                    "t" => TensorRef::from_array_view(([b], &batch.t[..])).map_err(ort_err)?,
                    "cond" => TensorRef::from_array_view(([b, c, FEATURE_DIM], &batch.cond[..])).map_err(ort_err)?,
                    "cond_pos" => TensorRef::from_array_view(([b, c], &batch.cond_pos[..])).map_err(ort_err)?,
                    "cond_kind" => TensorRef::from_array_view(([b, c], &batch.cond_kind[..])).map_err(ort_err)?,
                    "semantics" => TensorRef::from_array_view(([b, l, d], &batch.semantics[..])).map_err(ort_err)?,
                    "text_valid" => TensorRef::from_array_view(([b, l], &batch.text_valid[..])).map_err(ort_err)?,
                ]);
                ("denoiser", outputs)
            }
            StageMemory::KeysValues { width: w } => {
                let stage = self.stage.as_mut().ok_or_else(|| wrong("step"))?;
                let outputs = stage.step.run(ort::inputs![
                    "x" => TensorRef::from_array_view(([b, g, FEATURE_DIM], &batch.x[..])).map_err(ort_err)?,
                    "x_pos" => TensorRef::from_array_view(([b, g], &batch.x_pos[..])).map_err(ort_err)?,
                    "x_valid" => TensorRef::from_array_view(([b, g], &batch.x_valid[..])).map_err(ort_err)?,
                    "t" => TensorRef::from_array_view(([b], &batch.t[..])).map_err(ort_err)?,
                    "cond_kind" => TensorRef::from_array_view(([b, c], &batch.cond_kind[..])).map_err(ort_err)?,
                    "frame_kv" => TensorRef::from_array_view(([b, c, w], &batch.frame_kv[..])).map_err(ort_err)?,
                    "text_kv" => TensorRef::from_array_view(([b, l, w], &batch.text_kv[..])).map_err(ort_err)?,
                    "text_valid" => TensorRef::from_array_view(([b, l], &batch.text_valid[..])).map_err(ort_err)?,
                ]);
                ("step", outputs)
            }
        };
        let outputs = outputs.map_err(|e| BackendError::Graph {
            graph,
            message: e.to_string(),
        })?;
        copy_into(out, extract(&outputs["x0"], graph, &[b, g, FEATURE_DIM])?);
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
