//! The `pmg` command line: `pmg serve` runs the HTTP and gRPC servers,
//! `pmg generate` runs one request in-process and writes the result. Every
//! flag can also be set by a `PMG_...` environment variable.

use crate::api::auth::ApiKey;
use crate::api::error::ApiError;
use crate::api::types::{sample_file, GenerateResponse};
use crate::api::validate::{self, Limits};
use crate::api::{pipeline, ApiConfig, Server, DEFAULT_BODY_LIMIT};
use crate::backend::{uses_stage_graphs, Device};
use crate::bundle::{Bundle, LoadOptions};
use crate::engine::{self, Engine, EngineConfig, EngineHandle};
use clap::{Args, Parser, Subcommand, ValueEnum};
use std::net::{IpAddr, SocketAddr};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Duration;

#[derive(Debug, Parser)]
#[command(
    name = "pmg",
    version,
    about = "PMG: text and keyframes to 3D human motion"
)]
pub struct Cli {
    /// Log line format (logs go to stderr; RUST_LOG filters them).
    #[arg(long, global = true, env = "PMG_LOG_FORMAT", value_enum, default_value_t = LogFormat::Text)]
    pub log_format: LogFormat,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum LogFormat {
    Text,
    Json,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Serve the HTTP API and the gRPC service.
    Serve(ServeArgs),
    /// Generate one motion in-process and write it to a file.
    Generate(GenerateArgs),
}

/// What both commands need to run the model.
#[derive(Debug, Args)]
pub struct ModelArgs {
    /// The model bundle directory.
    #[arg(long, env = "PMG_BUNDLE")]
    pub bundle: PathBuf,
    /// The ONNX Runtime shared library (default: ORT_DYLIB_PATH; one of the two is required).
    #[arg(long, env = "PMG_ORT_DYLIB")]
    pub ort_dylib: Option<PathBuf>,
    /// Intra-op threads per ONNX Runtime session (0: ONNX Runtime's default, one per
    /// physical core); with `pmg serve`, every worker's sessions get this many. 1 by
    /// default: on 2 cores it ran 1.3x faster than 2 (docs/performance.md), and the
    /// workers use the other cores.
    #[arg(long, env = "PMG_THREADS", default_value_t = 1)]
    pub threads: usize,
    /// Run the int8 variants of the graphs that have one.
    #[arg(long, env = "PMG_INT8")]
    pub int8: bool,
    /// Run the unsplit denoiser even when the bundle has the stage graphs (prepare
    /// and step: what a stage's steps share computed once per stage). Same motion;
    /// for measuring what the split saves.
    #[arg(long, env = "PMG_NO_STAGE_CACHE")]
    pub no_stage_cache: bool,
    /// Where the graphs run: cpu, cuda (GPU 0) or cuda:N. cuda needs the ONNX
    /// Runtime library of the onnxruntime-gpu wheel; when the CUDA execution
    /// provider cannot be used, start-up fails (there is no fallback to the CPU).
    #[arg(long, env = "PMG_DEVICE", default_value = "cpu", value_parser = parse_device)]
    pub device: Device,
}

fn parse_device(s: &str) -> Result<Device, String> {
    s.parse()
}

#[derive(Debug, Args)]
pub struct ServeArgs {
    #[command(flatten)]
    pub model: ModelArgs,
    /// Address to listen on.
    #[arg(long, env = "PMG_HOST", default_value = "0.0.0.0")]
    pub host: IpAddr,
    /// HTTP port (0: any free port).
    #[arg(long, env = "PMG_PORT", default_value_t = 8080)]
    pub port: u16,
    /// gRPC port (0: any free port).
    #[arg(long, env = "PMG_GRPC_PORT", default_value_t = 50051)]
    pub grpc_port: u16,
    /// Engine workers: each runs jobs on its own ONNX Runtime sessions (--threads
    /// intra-op threads each), all fed from the one queue. Default (or 0): one per
    /// CPU core available to the process, CPU affinity and cgroup quota included.
    #[arg(long, env = "PMG_WORKERS")]
    pub workers: Option<usize>,
    /// Jobs that may wait for the engine; more get 429 / RESOURCE_EXHAUSTED.
    #[arg(long, env = "PMG_QUEUE_CAPACITY", default_value_t = 64)]
    pub queue_capacity: usize,
    /// Jobs the engine steps together at most (each takes samples x 2 rows of a call).
    #[arg(long, env = "PMG_MAX_BATCH", default_value_t = 8)]
    pub max_batch: usize,
    /// Padded cells of one denoiser call at most: rows (samples x 2 per job) x the
    /// target frames of the largest stage among the jobs (0: no limit). A job
    /// larger than this by itself runs alone.
    #[arg(long, env = "PMG_MAX_BATCH_FRAMES", default_value_t = 0)]
    pub max_batch_frames: usize,
    /// Milliseconds a job may wait for more jobs to fill the batch before it starts
    /// (0: start at the next step). More coalescing, more latency at low load.
    #[arg(long, env = "PMG_MAX_QUEUE_DELAY_MS", default_value_t = 0)]
    pub max_queue_delay_ms: u64,
    /// Largest request body (HTTP) or message (gRPC), bytes.
    #[arg(long, env = "PMG_BODY_LIMIT", default_value_t = DEFAULT_BODY_LIMIT)]
    pub body_limit: usize,
    /// Seconds one request may take, queue included (then 504 / DEADLINE_EXCEEDED).
    #[arg(long, env = "PMG_REQUEST_TIMEOUT", default_value_t = 300)]
    pub request_timeout: u64,
    /// Seconds to wait for in-flight requests on SIGTERM / Ctrl-C.
    #[arg(long, env = "PMG_DRAIN_TIMEOUT", default_value_t = 30)]
    pub drain_timeout: u64,
    /// Require `Authorization: Bearer <KEY>` on /v1/* and gRPC MotionGenerator.
    /// Prefer PMG_API_KEY or --api-key-file: a flag's value is visible to `ps`.
    #[arg(
        long,
        env = "PMG_API_KEY",
        hide_env_values = true,
        conflicts_with = "api_key_file"
    )]
    pub api_key: Option<String>,
    /// Read the API key from this file (surrounding whitespace removed).
    #[arg(long, env = "PMG_API_KEY_FILE")]
    pub api_key_file: Option<PathBuf>,
    /// Allow browser requests from this origin (scheme://host[:port], or * for
    /// any); repeatable, or comma-separated in the variable. No CORS without it.
    #[arg(long = "cors-origin", env = "PMG_CORS_ORIGIN", value_delimiter = ',')]
    pub cors_origins: Vec<String>,
    /// Skip the warmup generation before readiness.
    #[arg(long, env = "PMG_NO_WARMUP")]
    pub no_warmup: bool,
    /// Do not serve the web studio at `/` (then `/` is a JSON 404).
    #[arg(long, env = "PMG_NO_STUDIO")]
    pub no_studio: bool,
    /// Longest motion a request may ask for, frames. Longer than the model's window runs
    /// in windows one after another, so this bounds what one request costs.
    #[arg(long, env = "PMG_MAX_REQUEST_FRAMES", default_value_t = validate::MAX_TIMELINE_FRAMES)]
    pub max_request_frames: usize,
}

#[derive(Debug, Args)]
pub struct GenerateArgs {
    #[command(flatten)]
    pub model: ModelArgs,
    /// What the motion shows.
    #[arg(long, env = "PMG_TEXT")]
    pub text: String,
    /// Motion length in frames (default: 120, or the nearest length the bundle allows).
    #[arg(long, env = "PMG_FRAMES")]
    pub frames: Option<i64>,
    /// JSON file of keyframes: an array of {"frame": N, "joints": [[x, y, z] x 22]}
    /// (or an object with such a "keyframes" array).
    #[arg(long, env = "PMG_KEYFRAMES")]
    pub keyframes: Option<PathBuf>,
    #[arg(long, env = "PMG_STAGES")]
    pub stages: Option<i64>,
    #[arg(long, env = "PMG_STEPS")]
    pub steps: Option<i64>,
    #[arg(long, env = "PMG_GUIDANCE")]
    pub guidance: Option<f64>,
    /// Noise seed (random when absent; the output reports it).
    #[arg(long, env = "PMG_SEED")]
    pub seed: Option<u64>,
    /// Independent motions to generate.
    #[arg(long, env = "PMG_SAMPLES")]
    pub samples: Option<i64>,
    /// Also return the per-frame features (JSON output only).
    #[arg(long, env = "PMG_FEATURES")]
    pub features: bool,
    /// Also return the per-joint rotations (JSON output only; docs/motion.md, "Rotations").
    #[arg(long, env = "PMG_ROTATIONS")]
    pub rotations: bool,
    /// Leave the feet as the model places them (the request's `foot_lock: false`); by
    /// default a planted foot is pinned so it does not slide.
    #[arg(long, env = "PMG_NO_FOOT_LOCK")]
    pub no_foot_lock: bool,
    /// Return the model's motion as it is (the request's `self_check: false`); by
    /// default, from 3 keyframes on, the model is checked on them first and the motion
    /// moved toward their interpolation as far as it missed them.
    #[arg(long, env = "PMG_NO_SELF_CHECK")]
    pub no_self_check: bool,
    /// Output file: `.bvh` a BVH file, `.glb` a binary glTF file (one sample each);
    /// `.npy` joints as f32 [T, 22, 3] ([S, T, 22, 3] for several samples); anything
    /// else the response JSON of POST /v1/generate.
    #[arg(long, env = "PMG_OUT")]
    pub out: PathBuf,
    /// With `--out FILE.glb`: the joints' node hierarchy only, without skin and mesh
    /// (the `glb_bones` format).
    #[arg(long, env = "PMG_BONES_ONLY")]
    pub bones_only: bool,
}

/// Why a command failed; `exit_code` tells a bad input (2) from a failure (1).
#[derive(Debug, thiserror::Error)]
pub enum CliError {
    #[error("{err}{note}", err = .0, note = field_note(.0))]
    Invalid(ApiError),
    #[error("{0}")]
    Failed(String),
}

fn field_note(err: &ApiError) -> String {
    err.field()
        .map(|f| format!(" [field: {f}]"))
        .unwrap_or_default()
}

impl CliError {
    pub fn exit_code(&self) -> ExitCode {
        match self {
            CliError::Invalid(_) => ExitCode::from(2),
            CliError::Failed(_) => ExitCode::from(1),
        }
    }
}

fn failed(context: &str) -> impl FnOnce(String) -> CliError + '_ {
    move |e| CliError::Failed(format!("{context}: {e}"))
}

fn load_bundle(model: &ModelArgs) -> Result<Bundle, CliError> {
    let options = LoadOptions {
        ort_dylib: model.ort_dylib.clone(),
        ..LoadOptions::default()
    };
    Bundle::load_with(&model.bundle, &options).map_err(|e| {
        CliError::Failed(format!(
            "cannot load the bundle {}: {e}",
            model.bundle.display()
        ))
    })
}

/// The CPU cores this process may use: its CPU affinity mask and its cgroup CPU
/// quota (v1 or v2, rounded down), at least 1. On Linux, the standard library's
/// `available_parallelism` reads all of these (`cgroups::quota` in
/// `std/src/sys/thread/unix.rs`, checked for rustc 1.95), so it is not read again
/// here; a cgroup v2 tree mounted elsewhere than /sys/fs/cgroup goes unseen.
pub fn available_cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// `--workers`: as given, or one per available core when absent or 0.
fn workers(flag: Option<usize>, cores: usize) -> usize {
    match flag {
        Some(n) if n > 0 => n,
        _ => cores.max(1),
    }
}

fn engine_config(
    model: &ModelArgs,
    queue_capacity: usize,
    workers: usize,
    max_batch: usize,
) -> EngineConfig {
    EngineConfig {
        ort_dylib: model.ort_dylib.clone(),
        queue_capacity,
        workers,
        intra_threads: model.threads,
        int8: model.int8,
        no_stage_cache: model.no_stage_cache,
        max_batch,
        device: model.device,
        ..EngineConfig::default()
    }
}

/// The API key from `--api-key` or `--api-key-file`, if any.
fn api_key(args: &ServeArgs) -> Result<Option<ApiKey>, CliError> {
    let text = match (&args.api_key, &args.api_key_file) {
        (Some(_), Some(_)) => return Err(CliError::Failed(
            "give the API key once: --api-key (PMG_API_KEY) or --api-key-file (PMG_API_KEY_FILE)"
                .into(),
        )),
        (Some(key), None) => key.clone(),
        (None, Some(path)) => std::fs::read_to_string(path).map_err(|e| {
            CliError::Failed(format!(
                "cannot read the API key file {}: {e}",
                path.display()
            ))
        })?,
        (None, None) => return Ok(None),
    };
    ApiKey::new(&text)
        .map(Some)
        .map_err(|e| CliError::Failed(format!("--api-key: {e}")))
}

/// Start the engine and warm it up (blocking).
fn start_engine(
    bundle: Arc<Bundle>,
    cfg: EngineConfig,
    warmup: bool,
) -> Result<EngineHandle, String> {
    let engine = Engine::start(bundle, cfg).map_err(|e| format!("cannot start the engine: {e}"))?;
    if warmup {
        match engine.warmup() {
            Ok(w) => tracing::info!(
                workers = w.workers,
                jobs = w.jobs,
                rows = w.rows,
                frames = w.frames,
                ms = w.elapsed.as_secs_f64() * 1e3,
                "warmup done"
            ),
            Err(e) => {
                engine.abort();
                return Err(format!("the warmup generation failed: {e}"));
            }
        }
    }
    Ok(engine)
}

/// `pmg serve`: bind first (liveness answers while the model loads), start
/// the engine, serve until SIGTERM or Ctrl-C, then drain.
pub async fn serve(args: ServeArgs) -> Result<(), CliError> {
    // Before anything slow, so that a signal during start-up is ours to handle.
    let mut signals = Signals::new()
        .map_err(|e| CliError::Failed(format!("cannot install the signal handlers: {e}")))?;
    let api_key = api_key(&args)?;
    let bundle = Arc::new(load_bundle(&args.model)?);
    tracing::info!(model_id = bundle.model_id(), dir = %args.model.bundle.display(), "bundle loaded");
    let cores = available_cores();
    let workers = workers(args.workers, cores);
    let threads = args.model.threads;
    tracing::info!(
        workers,
        intra_op_threads = threads,
        cores,
        from = if args.workers.is_some_and(|n| n > 0) {
            "--workers"
        } else {
            "the cores available"
        },
        "engine workers"
    );
    // 0 threads is ONNX Runtime's choice: one per physical core
    if workers * if threads == 0 { cores } else { threads } > cores {
        tracing::warn!(
            workers,
            intra_op_threads = threads,
            cores,
            "workers x intra-op threads exceeds the cores available: the threads will take turns"
        );
    }
    let config = ApiConfig {
        body_limit: args.body_limit,
        request_timeout: Duration::from_secs(args.request_timeout),
        queue_capacity: args.queue_capacity,
        engine_workers: workers,
        intra_op_threads: threads,
        stage_graphs: uses_stage_graphs(&bundle, args.model.int8, args.model.no_stage_cache),
        api_key,
        cors_origins: args.cors_origins.clone(),
        studio: !args.no_studio,
        max_request_frames: args.max_request_frames,
    };
    let min_frames = bundle.manifest.motion.min_frames;
    if args.max_request_frames < min_frames {
        return Err(CliError::Invalid(ApiError::invalid(
            "max-request-frames",
            format!(
                "--max-request-frames must be at least the model's min_frames ({min_frames}), got {}",
                args.max_request_frames
            ),
        )));
    }
    if config.api_key.is_some() {
        tracing::info!("API key required on /v1/* and pmg.v1.MotionGenerator");
    }
    let server = Server::bind(
        bundle.clone(),
        SocketAddr::new(args.host, args.port),
        SocketAddr::new(args.host, args.grpc_port),
        config,
    )
    .await
    .map_err(|e| CliError::Failed(e.to_string()))?;
    let drain = Duration::from_secs(args.drain_timeout);

    let cfg = EngineConfig {
        max_batch_frames: args.max_batch_frames,
        max_queue_delay: Duration::from_millis(args.max_queue_delay_ms),
        ..engine_config(&args.model, args.queue_capacity, workers, args.max_batch)
    };
    let warmup = !args.no_warmup;
    let starting = tokio::task::spawn_blocking(move || start_engine(bundle, cfg, warmup));
    tokio::select! {
        started = starting => {
            let engine = match started {
                Ok(Ok(engine)) => engine,
                Ok(Err(e)) => return stop_after(server, drain, e).await,
                Err(e) => return stop_after(server, drain, format!("the engine start-up panicked: {e}")).await,
            };
            server.set_ready(engine).await.map_err(|e| CliError::Failed(e.to_string()))?;
        }
        name = signals.recv() => {
            tracing::info!("{name} while the engine was starting: stopping");
            return server.stop(drain).await.map_err(|e| CliError::Failed(e.to_string()));
        }
    }

    let name = signals.recv().await;
    tracing::info!(
        signal = name,
        drain_s = drain.as_secs(),
        "shutting down: not ready, draining in-flight requests"
    );
    tokio::select! {
        stopped = server.stop(drain) => stopped.map_err(|e| CliError::Failed(e.to_string()))?,
        again = signals.recv() => {
            return Err(CliError::Failed(format!("{again} again: exiting without draining")));
        }
    }
    tracing::info!("stopped");
    Ok(())
}

async fn stop_after(server: Server, drain: Duration, message: String) -> Result<(), CliError> {
    if let Err(e) = server.stop(drain).await {
        tracing::warn!("while stopping: {e}");
    }
    Err(CliError::Failed(message))
}

/// SIGTERM (what container runtimes send) and SIGINT (Ctrl-C), installed once.
struct Signals {
    #[cfg(unix)]
    term: tokio::signal::unix::Signal,
    #[cfg(unix)]
    int: tokio::signal::unix::Signal,
}

impl Signals {
    fn new() -> std::io::Result<Signals> {
        #[cfg(unix)]
        {
            use tokio::signal::unix::{signal, SignalKind};
            Ok(Signals {
                term: signal(SignalKind::terminate())?,
                int: signal(SignalKind::interrupt())?,
            })
        }
        #[cfg(not(unix))]
        Ok(Signals {})
    }

    /// The next signal's name.
    async fn recv(&mut self) -> &'static str {
        #[cfg(unix)]
        {
            tokio::select! {
                _ = self.term.recv() => "SIGTERM",
                _ = self.int.recv() => "SIGINT",
            }
        }
        #[cfg(not(unix))]
        {
            if tokio::signal::ctrl_c().await.is_err() {
                std::future::pending::<()>().await;
            }
            "Ctrl-C"
        }
    }
}

/// `pmg generate`: validate exactly as the server does, run the engine in
/// this process, and write the output file. Blocking; call outside tokio.
pub fn generate(args: GenerateArgs) -> Result<(), CliError> {
    let keyframes = match &args.keyframes {
        Some(path) => Some(read_keyframes(path)?),
        None => None,
    };
    let file_format = out_file_format(&args.out, args.bones_only)?;
    if file_format.is_some() && args.samples.is_some_and(|n| n != 1) {
        return Err(CliError::Invalid(ApiError::invalid(
            "samples",
            format!(
                "--out {} holds one motion: --samples must be 1 (write JSON for several)",
                args.out.display()
            ),
        )));
    }
    let bundle = Arc::new(load_bundle(&args.model)?);
    let limits = Limits::of(&bundle);
    let frames = args
        .frames
        .unwrap_or_else(|| 120i64.clamp(limits.min_frames as i64, limits.max_frames as i64));

    // Build the same JSON a client would send, so the keyframes file gets the
    // server's parse errors (with field paths) as well as its rules.
    let mut body = serde_json::json!({"text": args.text, "frames": frames});
    let fields = [
        ("keyframes", keyframes),
        ("stages", args.stages.map(Into::into)),
        ("steps", args.steps.map(Into::into)),
        ("guidance", args.guidance.map(Into::into)),
        ("seed", args.seed.map(Into::into)),
        ("samples", args.samples.map(Into::into)),
        (
            "formats",
            formats(args.features, args.rotations, file_format),
        ),
        ("foot_lock", args.no_foot_lock.then_some(false.into())),
        ("self_check", args.no_self_check.then_some(false.into())),
    ];
    for (name, value) in fields {
        if let Some(value) = value {
            body[name] = value;
        }
    }
    let parsed = validate::parse_json(body.to_string().as_bytes()).map_err(CliError::Invalid)?;
    let validated = validate::validate(parsed, &limits, validate::bundle_tokenizer(&bundle))
        .map_err(CliError::Invalid)?;
    let (formats, frames) = (validated.formats, validated.request.frames);
    let samples = validated.request.samples;
    let windows = validated.windows.clone();

    // one request: one worker, a batch of one
    let handle = Engine::start(bundle.clone(), engine_config(&args.model, 1, 1, 1))
        .map_err(|e| CliError::Failed(format!("cannot start the engine: {e}")))?;
    let result = if windows.len() == 1 {
        engine::generate_blocking(&handle, validated.request).map_err(|e| e.to_string())
    } else {
        // a motion longer than the model's window: its windows run one after another
        run_windows(&handle, validated)
    };
    handle.shutdown();
    handle.join();
    let result = result.map_err(CliError::Failed)?;
    let seed = result.seed;
    let total_ms = result.timings.total_ms;

    let fps = bundle.manifest.motion.fps;
    if let Some(format) = file_format {
        let bytes = sample_file(&result.samples[0], format, fps).map_err(CliError::Failed)?;
        std::fs::write(&args.out, bytes)
            .map_err(|e| CliError::Failed(format!("cannot write {}: {e}", args.out.display())))?;
    } else if args
        .out
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("npy"))
    {
        write_npy(&args.out, &result).map_err(failed("cannot write the .npy file"))?;
    } else {
        let response = GenerateResponse::new(result, fps, frames, &windows, &formats)
            .map_err(CliError::Failed)?;
        let json = serde_json::to_vec(&response).map_err(|e| CliError::Failed(e.to_string()))?;
        std::fs::write(&args.out, json)
            .map_err(|e| CliError::Failed(format!("cannot write {}: {e}", args.out.display())))?;
    }
    eprintln!(
        "wrote {}: {samples} sample(s) of {frames} frames at {fps} fps, seed {seed}, {total_ms:.0} ms",
        args.out.display()
    );
    Ok(())
}

/// Runs a request of several windows through the server's request path, on a runtime
/// of its own (the CLI has none).
fn run_windows(
    handle: &EngineHandle,
    validated: validate::Validated,
) -> Result<crate::request::GenerateResult, String> {
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_time()
        .build()
        .map_err(|e| format!("cannot start a runtime: {e}"))?;
    runtime.block_on(async {
        let deadline = pipeline::Deadline::after(std::time::Duration::from_secs(24 * 3600));
        let mut job =
            pipeline::start(handle, validated, deadline, None).map_err(|e| e.to_string())?;
        job.finish().await.map_err(|e| e.to_string())
    })
}

/// The request's `formats` for the output flags: joints, plus what they add (none: the
/// default, joints only).
fn formats(features: bool, rotations: bool, file: Option<&str>) -> Option<serde_json::Value> {
    let extra: Vec<&str> = [(features, "features"), (rotations, "rotations")]
        .into_iter()
        .filter_map(|(on, name)| on.then_some(name))
        .chain(file)
        .collect();
    (!extra.is_empty()).then(|| {
        let all: Vec<&str> = std::iter::once("joints").chain(extra).collect();
        serde_json::json!(all)
    })
}

/// The file format `--out` asks for by its extension (`.bvh`, `.glb`), if any.
fn out_file_format(out: &Path, bones_only: bool) -> Result<Option<&'static str>, CliError> {
    let ext = out
        .extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase());
    match ext.as_deref() {
        Some("bvh") if !bones_only => Ok(Some("bvh")),
        Some("glb") => Ok(Some(if bones_only { "glb_bones" } else { "glb" })),
        _ if bones_only => Err(CliError::Invalid(ApiError::invalid(
            "bones_only",
            format!("--bones-only needs --out FILE.glb, got {}", out.display()),
        ))),
        _ => Ok(None),
    }
}

/// Reads a keyframes file: a JSON array, or an object with a "keyframes" array.
fn read_keyframes(path: &Path) -> Result<serde_json::Value, CliError> {
    let text = std::fs::read(path).map_err(|e| {
        CliError::Failed(format!(
            "cannot read the keyframes file {}: {e}",
            path.display()
        ))
    })?;
    let value: serde_json::Value = serde_json::from_slice(&text).map_err(|e| {
        CliError::Invalid(ApiError::Invalid {
            field: Some("keyframes".into()),
            message: format!("keyframes file {} is not JSON: {e}", path.display()),
        })
    })?;
    match value {
        serde_json::Value::Array(_) => Ok(value),
        serde_json::Value::Object(mut map) if map.contains_key("keyframes") => {
            Ok(map.remove("keyframes").unwrap_or_default())
        }
        _ => Err(CliError::Invalid(ApiError::invalid(
            "keyframes",
            format!(
                "keyframes file {} must hold a JSON array of keyframes (or an object with a \"keyframes\" array)",
                path.display()
            ),
        ))),
    }
}

fn write_npy(path: &Path, result: &crate::request::GenerateResult) -> Result<(), String> {
    use ndarray_npy::WriteNpyExt;
    let samples = result.samples.len();
    let frames = result.samples.first().map_or(0, |s| s.joints.len());
    let values: Vec<f32> = result
        .samples
        .iter()
        .flat_map(|s| s.joints.iter().flatten().flatten().copied())
        .collect();
    let joints = validate::JOINTS;
    let file = std::fs::File::create(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let writer = std::io::BufWriter::new(file);
    if samples == 1 {
        ndarray::Array3::from_shape_vec((frames, joints, 3), values)
            .map_err(|e| e.to_string())?
            .write_npy(writer)
            .map_err(|e| e.to_string())
    } else {
        ndarray::Array4::from_shape_vec((samples, frames, joints, 3), values)
            .map_err(|e| e.to_string())?
            .write_npy(writer)
            .map_err(|e| e.to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;

    #[test]
    fn cli_is_consistent() {
        Cli::command().debug_assert();
    }

    #[test]
    fn every_flag_has_an_env_var() {
        let cmd = Cli::command();
        for sub in cmd.get_subcommands() {
            for arg in sub.get_arguments() {
                let id = arg.get_id().as_str();
                if matches!(id, "help" | "version") {
                    continue;
                }
                let env = arg.get_env().map(|e| e.to_string_lossy().into_owned());
                assert!(
                    env.as_deref().is_some_and(|e| e.starts_with("PMG_")),
                    "{} --{id} has no PMG_ env var",
                    sub.get_name()
                );
            }
        }
    }

    #[test]
    fn serve_flags_parse() {
        let cli = Cli::try_parse_from([
            "pmg",
            "serve",
            "--bundle",
            "b",
            "--port",
            "0",
            "--grpc-port",
            "0",
            "--host",
            "127.0.0.1",
            "--int8",
            "--body-limit",
            "1024",
            "--log-format",
            "json",
        ])
        .unwrap();
        assert_eq!(cli.log_format, LogFormat::Json);
        let Command::Serve(s) = cli.command else {
            panic!("not serve")
        };
        assert!(s.model.int8);
        assert_eq!((s.port, s.grpc_port, s.body_limit), (0, 0, 1024));
    }

    #[test]
    fn serving_flags_parse() {
        let cli = Cli::try_parse_from([
            "pmg",
            "serve",
            "--bundle",
            "b",
            "--max-batch-frames",
            "4096",
            "--max-queue-delay-ms",
            "15",
            "--device",
            "cuda:1",
            "--cors-origin",
            "https://a.example",
            "--cors-origin",
            "https://b.example",
            "--api-key",
            "k",
            "--no-warmup",
            "--no-studio",
        ])
        .unwrap();
        let Command::Serve(s) = cli.command else {
            panic!("not serve")
        };
        assert!(s.no_studio);
        assert_eq!((s.max_batch_frames, s.max_queue_delay_ms), (4096, 15));
        assert_eq!(s.model.device, Device::Cuda { device_id: 1 });
        assert_eq!(s.cors_origins, ["https://a.example", "https://b.example"]);
        assert!(s.no_warmup);
        assert!(api_key(&s).unwrap().is_some());

        let defaults = Cli::try_parse_from(["pmg", "serve", "--bundle", "b"]).unwrap();
        let Command::Serve(d) = defaults.command else {
            panic!("not serve")
        };
        assert_eq!((d.max_batch_frames, d.max_queue_delay_ms), (0, 0));
        assert_eq!((d.workers, d.model.threads), (None, 1));
        assert_eq!(d.model.device, Device::Cpu);
        assert!(d.cors_origins.is_empty() && !d.no_warmup && !d.no_studio);
        assert!(Cli::try_parse_from(["pmg", "serve", "--bundle", "b", "--device", "tpu"]).is_err());
    }

    #[test]
    fn workers_default_to_the_cores_available() {
        assert_eq!(workers(None, 2), 2);
        assert_eq!(workers(Some(0), 6), 6, "0 is the default too");
        assert_eq!(workers(Some(3), 2), 3, "the flag wins, even past the cores");
        assert_eq!(workers(None, 0), 1);
        let cores = available_cores();
        assert!(cores >= 1);
        assert_eq!(
            cores,
            std::thread::available_parallelism().unwrap().get(),
            "the standard library's count, affinity and cgroup quota included"
        );
        let cli = Cli::try_parse_from(["pmg", "serve", "--bundle", "b", "--workers", "4"]).unwrap();
        let Command::Serve(s) = cli.command else {
            panic!("not serve")
        };
        assert_eq!(s.workers, Some(4));
        assert!(Cli::try_parse_from(["pmg", "serve", "--bundle", "b", "--workers", "-1"]).is_err());
        // `pmg generate` runs one request: it has no --workers
        assert!(Cli::try_parse_from([
            "pmg",
            "generate",
            "--bundle",
            "b",
            "--text",
            "t",
            "--out",
            "o",
            "--workers",
            "2"
        ])
        .is_err());
    }

    #[test]
    fn keyframe_files() {
        let dir = std::env::temp_dir().join(format!("pmg-cli-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let write = |name: &str, text: &str| {
            let p = dir.join(name);
            std::fs::write(&p, text).unwrap();
            p
        };
        let array = write("a.json", r#"[{"frame": 1, "joints": []}]"#);
        assert!(read_keyframes(&array).unwrap().is_array());
        let object = write("o.json", r#"{"keyframes": [{"frame": 1, "joints": []}]}"#);
        assert!(read_keyframes(&object).unwrap().is_array());
        let bad = write("b.json", r#"{"frame": 1}"#);
        let err = read_keyframes(&bad).unwrap_err();
        assert!(err.to_string().contains("[field: keyframes]"), "{err}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
