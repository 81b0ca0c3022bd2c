//! The front ends: HTTP (axum) and gRPC (tonic) over one shared state, plus
//! the pieces they share (validation, errors, the request pipeline,
//! observability, response types and the OpenAPI document).
//!
//! Life cycle of a `Server`: `bind` opens both ports and serves liveness at
//! once; `set_ready` hands it the started (and warmed) engine: readiness true,
//! gRPC health SERVING, `pmg_ready` 1; `begin_shutdown` flips readiness off and
//! refuses new work (503 `shutting_down`); `stop` keeps both ports open while
//! the requests in flight finish (up to the drain timeout, after which the
//! engine drops what is left), then closes them and stops the engine.

pub mod auth;
pub mod codec;
pub mod error;
pub mod grpc;
pub mod http;
pub mod listen;
pub mod observe;
pub mod openapi;
pub mod pipeline;
pub mod studio;
pub mod types;
pub mod validate;

use crate::bundle::Bundle;
use crate::engine::EngineHandle;
use crate::metrics::METRICS;
use auth::ApiKey;
use error::ApiError;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::Duration;
use tokio::net::TcpListener;
use tokio::sync::watch;
use tokio::task::JoinHandle;
use tonic_health::server::HealthReporter;
use tonic_health::ServingStatus;

/// Default request body limit (HTTP body and gRPC message).
pub const DEFAULT_BODY_LIMIT: usize = 2 * 1024 * 1024;

/// Settings of the front ends.
#[derive(Debug, Clone)]
pub struct ApiConfig {
    /// Largest HTTP body / gRPC message accepted, bytes.
    pub body_limit: usize,
    /// How long one request may take, queue included.
    pub request_timeout: Duration,
    /// Engine queue capacity, reported by `GET /v1/model`.
    pub queue_capacity: usize,
    /// Engine workers and the intra-op threads of each one's sessions, reported by
    /// `GET /v1/model` (the engine's own settings; `pmg serve` sets both).
    pub engine_workers: usize,
    pub intra_op_threads: usize,
    /// Whether the engine runs the denoiser split at the stage boundary (the bundle's
    /// `prepare` and `step` graphs), reported by `GET /v1/model`.
    pub stage_graphs: bool,
    /// When set, `/v1/*` and `pmg.v1.MotionGenerator` require `Bearer <key>`.
    pub api_key: Option<ApiKey>,
    /// Origins allowed by CORS (`*`: any); empty: no CORS headers at all.
    pub cors_origins: Vec<String>,
    /// Serve the web studio at `/` (`--no-studio` turns it off).
    pub studio: bool,
    /// Longest motion a request may ask for, frames (longer than the model's window
    /// runs in windows, so this bounds one request's cost).
    pub max_request_frames: usize,
}

impl Default for ApiConfig {
    fn default() -> ApiConfig {
        ApiConfig {
            body_limit: DEFAULT_BODY_LIMIT,
            request_timeout: Duration::from_secs(300),
            queue_capacity: 64,
            engine_workers: 1,
            intra_op_threads: 1,
            stage_graphs: false,
            api_key: None,
            cors_origins: Vec::new(),
            studio: true,
            max_request_frames: validate::MAX_TIMELINE_FRAMES,
        }
    }
}

/// After the drain timeout, how long the handlers get to answer the requests
/// the engine dropped, and then how long connections get to close.
const ANSWER_GRACE: Duration = Duration::from_secs(2);
const CLOSE_GRACE: Duration = Duration::from_secs(5);

/// What every handler shares.
pub struct AppState {
    pub bundle: Arc<Bundle>,
    pub config: ApiConfig,
    engine: OnceLock<EngineHandle>,
    shutting_down: AtomicBool,
    /// Generation requests accepted by the engine and not yet answered (HTTP
    /// and gRPC; streams until they end). Requests refused on arrival (503,
    /// 4xx) do not count, so a flood of them cannot hold a drain open.
    active: Arc<AtomicUsize>,
    health: HealthReporter,
    /// Built once: both depend only on the bundle and the config.
    model_info: serde_json::Value,
    openapi: serde_json::Value,
}

impl AppState {
    /// The engine, if requests may be served now.
    pub fn engine(&self) -> Result<&EngineHandle, ApiError> {
        if self.shutting_down.load(Ordering::SeqCst) {
            return Err(ApiError::ShuttingDown);
        }
        match self.engine.get() {
            None => Err(ApiError::NotReady),
            Some(engine) if engine.is_shutting_down() => Err(ApiError::ShuttingDown),
            Some(engine) => Ok(engine),
        }
    }

    /// Accepted generation requests not yet answered (what a shutdown drains).
    pub fn active_requests(&self) -> usize {
        self.active.load(Ordering::SeqCst)
    }

    pub(crate) fn observe(
        &self,
        protocol: &'static str,
        request_id: &str,
    ) -> observe::RequestObserver {
        observe::RequestObserver::start(protocol, request_id)
    }

    /// A guard counting one accepted request until it is dropped.
    pub(crate) fn accepted(&self) -> pipeline::Accepted {
        pipeline::Accepted::new(self.active.clone())
    }

    async fn set_health(&self, status: ServingStatus) {
        // "" is the whole server, by the health protocol's convention.
        self.health.set_service_status("", status).await;
        self.health
            .set_service_status(grpc_service_name(), status)
            .await;
    }
}

/// The full gRPC name of the generation service, `pmg.v1.MotionGenerator`.
pub fn grpc_service_name() -> &'static str {
    use tonic::server::NamedService;
    <grpc::proto::motion_generator_server::MotionGeneratorServer<grpc::GrpcApi> as NamedService>::NAME
}

#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("cannot listen on {addr}: {source}")]
    Bind {
        addr: SocketAddr,
        source: std::io::Error,
    },
    #[error("gRPC reflection: {0}")]
    Reflection(String),
    #[error("the {0} server failed: {1}")]
    Serve(&'static str, String),
    #[error("the engine was set twice")]
    AlreadyReady,
    #[error("{0}")]
    Config(String),
}

/// Both servers, running on the current tokio runtime.
pub struct Server {
    http_addr: SocketAddr,
    grpc_addr: SocketAddr,
    state: Arc<AppState>,
    stop: watch::Sender<bool>,
    tasks: Vec<(&'static str, JoinHandle<Result<(), String>>)>,
}

impl Server {
    /// Binds both ports (port 0 picks a free one) and starts serving. Until
    /// `set_ready`, generation answers 503 `not_ready`.
    pub async fn bind(
        bundle: Arc<Bundle>,
        http_addr: SocketAddr,
        grpc_addr: SocketAddr,
        config: ApiConfig,
    ) -> Result<Server, ServeError> {
        http::cors_layer(&config.cors_origins).map_err(ServeError::Config)?;
        let bind = |addr: SocketAddr| async move {
            TcpListener::bind(addr)
                .await
                .map_err(|source| ServeError::Bind { addr, source })
        };
        let http_listener = bind(http_addr).await?;
        let grpc_listener = bind(grpc_addr).await?;
        let local = |l: &TcpListener, addr| {
            l.local_addr()
                .map_err(|source| ServeError::Bind { addr, source })
        };
        let http_addr = local(&http_listener, http_addr)?;
        let grpc_addr = local(&grpc_listener, grpc_addr)?;

        let (health, health_service) = tonic_health::server::health_reporter();
        let state = Arc::new(AppState {
            model_info: model_info(&bundle, &config),
            openapi: openapi::document(&bundle, &config),
            bundle,
            config,
            engine: OnceLock::new(),
            shutting_down: AtomicBool::new(false),
            active: Arc::new(AtomicUsize::new(0)),
            health,
        });
        state.set_health(ServingStatus::NotServing).await;

        let reflection = tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(grpc::proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
            .build_v1()
            .map_err(|e| ServeError::Reflection(e.to_string()))?;

        let (stop, stopped) = watch::channel(false);
        let http_stopped = stopped.clone();
        let router = http::router(state.clone());
        let http_task = tokio::spawn(async move {
            listen::serve_http(http_listener, router, wait_for_stop(http_stopped))
                .await
                .map_err(|e| e.to_string())
        });
        let grpc_routes = tonic::transport::Server::builder()
            .add_service(health_service)
            .add_service(reflection)
            .add_service(grpc::service(state.clone()));
        let grpc_task = tokio::spawn(async move {
            grpc_routes
                .serve_with_incoming_shutdown(
                    tonic::transport::server::TcpIncoming::from(grpc_listener),
                    wait_for_stop(stopped),
                )
                .await
                .map_err(|e| e.to_string())
        });
        tracing::info!(%http_addr, %grpc_addr, "listening");
        Ok(Server {
            http_addr,
            grpc_addr,
            state,
            stop,
            tasks: vec![("HTTP", http_task), ("gRPC", grpc_task)],
        })
    }

    pub fn http_addr(&self) -> SocketAddr {
        self.http_addr
    }

    pub fn grpc_addr(&self) -> SocketAddr {
        self.grpc_addr
    }

    pub fn state(&self) -> &Arc<AppState> {
        &self.state
    }

    /// Hands over the started engine: readiness becomes true.
    pub async fn set_ready(&self, engine: EngineHandle) -> Result<(), ServeError> {
        self.state
            .engine
            .set(engine)
            .map_err(|_| ServeError::AlreadyReady)?;
        if !self.state.shutting_down.load(Ordering::SeqCst) {
            self.state.set_health(ServingStatus::Serving).await;
            METRICS.ready.set(1);
            tracing::info!("ready");
        }
        Ok(())
    }

    /// Readiness false, gRPC health NOT_SERVING, `pmg_ready` 0, new generation
    /// requests 503 `shutting_down`; requests already accepted go on.
    pub async fn begin_shutdown(&self) {
        self.state.shutting_down.store(true, Ordering::SeqCst);
        METRICS.ready.set(0);
        self.state.set_health(ServingStatus::NotServing).await;
        if let Some(engine) = self.state.engine.get() {
            // no new jobs; queued and running ones finish
            engine.shutdown();
        }
    }

    /// Waits until no generation request is in flight, or `until`; true when none is.
    async fn wait_idle(&self, until: tokio::time::Instant) -> bool {
        loop {
            if self.state.active_requests() == 0 {
                return true;
            }
            if tokio::time::Instant::now() >= until {
                return false;
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    }

    /// Shuts down. Readiness goes false at once, but both ports stay open while
    /// the requests in flight finish (probes read 503, new requests get 503
    /// `shutting_down`), for up to `drain`. Whatever is still running then is
    /// dropped by the engine (its clients get `shutting_down`). Then the ports
    /// close and the engine's workers are joined.
    pub async fn stop(self, drain: Duration) -> Result<(), ServeError> {
        self.begin_shutdown().await;
        let engine = self.state.engine.get().cloned();
        let in_flight = self.state.active_requests();
        let drained = self.wait_idle(tokio::time::Instant::now() + drain).await;
        if drained {
            if in_flight > 0 {
                tracing::info!(requests = in_flight, "drained: no request in flight");
            }
        } else {
            tracing::warn!(
                requests = self.state.active_requests(),
                "requests still running after the drain timeout of {drain:?}; dropping them"
            );
            if let Some(engine) = &engine {
                engine.abort();
            }
            self.wait_idle(tokio::time::Instant::now() + ANSWER_GRACE)
                .await;
        }
        let _ = self.stop.send(true);
        let mut outcome = Ok(());
        let close_by = tokio::time::Instant::now() + CLOSE_GRACE;
        for (name, task) in self.tasks {
            let abort = task.abort_handle();
            match tokio::time::timeout_at(close_by, task).await {
                Ok(Ok(Ok(()))) => {}
                Ok(Ok(Err(e))) => outcome = Err(ServeError::Serve(name, e)),
                Ok(Err(e)) => outcome = Err(ServeError::Serve(name, e.to_string())),
                Err(_) => {
                    tracing::warn!(
                        "{name} connections still open after {CLOSE_GRACE:?}; closing them"
                    );
                    abort.abort();
                }
            }
        }
        if let Some(engine) = engine {
            engine.shutdown();
            let _ = tokio::task::spawn_blocking(move || engine.join()).await;
        }
        outcome
    }
}

async fn wait_for_stop(mut stopped: watch::Receiver<bool>) {
    // An error means the sender is gone, which is a stop too.
    let _ = stopped.wait_for(|stop| *stop).await;
}

/// The body of `GET /v1/model`.
fn model_info(bundle: &Bundle, config: &ApiConfig) -> serde_json::Value {
    use validate::{GUIDANCE, MAX_ABS_COORDINATE, MAX_JOINT_SPREAD, SAMPLES, STAGES, STEPS};
    let m = &bundle.manifest;
    serde_json::json!({
        "model_id": m.model_id,
        "description": m.description,
        "motion": {
            "fps": m.motion.fps,
            "joints": m.motion.joints,
            "feature_dim": m.motion.feature_dim,
            "min_frames": m.motion.min_frames,
            "max_frames": m.motion.max_frames,
        },
        "defaults": {
            "stages": m.defaults.stages,
            "steps": m.defaults.steps,
            "guidance": m.defaults.guidance,
            "samples": 1,
            "formats": ["joints"],
            "foot_lock": validate::DEFAULT_FOOT_LOCK,
            "self_check": validate::DEFAULT_SELF_CHECK,
        },
        "limits": {
            "frames": {"min": m.motion.min_frames, "max": config.max_request_frames},
            // longer requests, and those with several segments, run in windows of this
            "window_frames": m.motion.max_frames,
            "context_frames": crate::timeline::context_frames(m.motion.fps, m.motion.max_frames),
            "segments": {"min": 1, "max": validate::MAX_SEGMENTS},
            "max_tokens": m.text_encoder.max_tokens,
            "stages": {"min": STAGES.start(), "max": STAGES.end()},
            "steps": {"min": STEPS.start(), "max": STEPS.end()},
            "guidance": {"min": GUIDANCE.start(), "max": GUIDANCE.end()},
            "samples": {"min": SAMPLES.start(), "max": SAMPLES.end()},
            "formats": validate::FORMATS,
            "max_abs_coordinate_m": MAX_ABS_COORDINATE,
            "max_joint_spread_m": MAX_JOINT_SPREAD,
            "body_limit_bytes": config.body_limit,
            "request_timeout_ms": config.request_timeout.as_millis() as u64,
            "queue_capacity": config.queue_capacity,
            "engine_workers": config.engine_workers,
            "intra_op_threads": config.intra_op_threads,
            "stage_graphs": config.stage_graphs,
            "api_key_required": config.api_key.is_some(),
        },
        "text_encoder": {
            "kind": m.text_encoder.kind,
            "max_tokens": m.text_encoder.max_tokens,
            "dim": m.text_encoder.dim,
        },
        "data": m.data,
    })
}
