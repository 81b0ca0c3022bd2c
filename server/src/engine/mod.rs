//! The engine: a thread that owns the ONNX Runtime sessions and runs every admitted
//! job, batched at the step level.
//!
//! - `job`: one request's state machine and per-row math (slots, CFG, UniPC, output).
//! - `batch`: the tick that packs all runnable jobs into one padded call per graph.
//! - here: the public handle (bounded queue, cancellation, shutdown) and the thread
//!   loop, plus [`run_single`]/[`run_batch`], which drive the same tick without a
//!   thread (the CLI and the parity tests).
//!
//! Front ends talk to the engine only through [`EngineHandle::submit`]: a bounded
//! queue (full -> [`SubmitError::QueueFull`], which they map to 429) and a per-job
//! channel of [`JobEvent`]s. Dropping the receiver cancels the job at its next step.

mod batch;
mod job;

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc as std_mpsc;
use std::sync::{Arc, Mutex};

use tokio::sync::mpsc;

use crate::backend::{Backend, BackendConfig, BackendError};
use crate::bundle::Bundle;
use crate::job::{GenerateRequest, GenerateResult, JobEvent};
use crate::metrics::METRICS;

pub use crate::noise::NoiseSource;
pub use job::{Trace, KIND_EARLIER, KIND_GIVEN, KIND_NONE, KIND_PAD};

use batch::Batcher;
use job::{Job, Sink};

/// Engine settings.
#[derive(Debug, Clone)]
pub struct EngineConfig {
    /// The ONNX Runtime library (`None`: `ORT_DYLIB_PATH`, else the system's).
    pub ort_dylib: Option<PathBuf>,
    /// Jobs that may wait for the engine; more -> [`SubmitError::QueueFull`].
    pub queue_capacity: usize,
    /// Intra-op threads per ONNX Runtime session (0: ONNX Runtime's default).
    pub intra_threads: usize,
    /// Run the int8 variants of the graphs that have one.
    pub int8: bool,
    /// Jobs stepped together at most (each takes `samples x 2` rows of a call).
    pub max_batch: usize,
}

impl Default for EngineConfig {
    fn default() -> EngineConfig {
        EngineConfig {
            ort_dylib: None,
            queue_capacity: 64,
            intra_threads: 0,
            int8: false,
            max_batch: 8,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    #[error(transparent)]
    Backend(#[from] BackendError),
    #[error("invalid request: {0}")]
    Invalid(String),
    #[error("generation failed: {0}")]
    Failed(String),
    #[error(transparent)]
    Submit(#[from] SubmitError),
    #[error("the engine stopped before the job finished")]
    Disconnected,
    #[error("cannot start the engine thread: {0}")]
    Thread(String),
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SubmitError {
    #[error("the engine queue is full")]
    QueueFull,
    #[error("the engine is shutting down")]
    ShuttingDown,
    /// The request does not fit the bundle (front ends validate first; this is the
    /// engine's own guard).
    #[error("invalid request: {0}")]
    Invalid(String),
}

struct Submission {
    job: Job,
}

struct Shared {
    bundle: Arc<Bundle>,
    tx: Mutex<Option<std_mpsc::SyncSender<Submission>>>,
    depth: AtomicUsize,
    shutting_down: AtomicBool,
    next_id: AtomicU64,
    thread: Mutex<Option<std::thread::JoinHandle<()>>>,
    schedules: Mutex<std::collections::HashMap<usize, Arc<crate::unipc::Schedule>>>,
}

/// A handle to a running engine; cheap to clone.
#[derive(Clone)]
pub struct EngineHandle {
    shared: Arc<Shared>,
}

impl std::fmt::Debug for EngineHandle {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EngineHandle")
            .field("model_id", &self.shared.bundle.model_id())
            .field("queue_depth", &self.queue_depth())
            .finish()
    }
}

pub struct Engine;

impl Engine {
    /// Open the sessions (on the calling thread, so load errors come back here),
    /// encode the empty text once, and start the engine thread.
    pub fn start(bundle: Arc<Bundle>, cfg: EngineConfig) -> Result<EngineHandle, EngineError> {
        let mut backend = Backend::load(
            &bundle,
            &BackendConfig {
                ort_dylib: cfg.ort_dylib.clone(),
                intra_threads: cfg.intra_threads,
                int8: cfg.int8,
            },
        )?;
        let mut batcher = Batcher::new(bundle.clone(), false);
        batcher
            .ensure_uncond(&mut backend)
            .map_err(EngineError::Failed)?;
        let (tx, rx) = std_mpsc::sync_channel::<Submission>(cfg.queue_capacity.max(1));
        let shared = Arc::new(Shared {
            bundle,
            tx: Mutex::new(Some(tx)),
            depth: AtomicUsize::new(0),
            shutting_down: AtomicBool::new(false),
            next_id: AtomicU64::new(1),
            thread: Mutex::new(None),
            schedules: Mutex::new(Default::default()),
        });
        let weak = Arc::downgrade(&shared);
        let max_batch = cfg.max_batch.max(1);
        let th = std::thread::Builder::new()
            .name("pmg-engine".into())
            .spawn(move || engine_loop(backend, batcher, rx, weak, max_batch))
            .map_err(|e| EngineError::Thread(e.to_string()))?;
        *shared.thread.lock().unwrap_or_else(|p| p.into_inner()) = Some(th);
        Ok(EngineHandle { shared })
    }
}

fn engine_loop(
    mut backend: Backend,
    mut batcher: Batcher,
    rx: std_mpsc::Receiver<Submission>,
    shared: std::sync::Weak<Shared>,
    max_batch: usize,
) {
    let dec_depth = |shared: &std::sync::Weak<Shared>| {
        if let Some(s) = shared.upgrade() {
            let d = s.depth.fetch_sub(1, Ordering::SeqCst).saturating_sub(1);
            METRICS.queue_depth.set(d as i64);
        }
    };
    let mut disconnected = false;
    loop {
        // admit waiting jobs between steps
        while !disconnected && batcher.jobs.len() < max_batch {
            let next = if batcher.is_idle() {
                rx.recv().map_err(|_| std_mpsc::TryRecvError::Disconnected)
            } else {
                rx.try_recv()
            };
            match next {
                Ok(mut sub) => {
                    dec_depth(&shared);
                    if sub.job.sink.is_closed() {
                        // its client left while it waited: no slot, no work
                        sub.job.cancel();
                    } else {
                        batcher.push(sub.job);
                    }
                }
                Err(std_mpsc::TryRecvError::Empty) => break,
                Err(std_mpsc::TryRecvError::Disconnected) => disconnected = true,
            }
        }
        if batcher.is_idle() {
            if disconnected {
                break;
            }
            continue;
        }
        let tick =
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| batcher.tick(&mut backend)));
        if tick.is_err() {
            tracing::error!("engine tick panicked; failing the jobs in flight");
            batcher.fail_all("internal error in the engine");
        }
    }
    tracing::info!("engine thread stopped");
}

impl EngineHandle {
    /// Queue a job. Events arrive on the returned receiver: one `Stage` per sample and
    /// stage, then `Done` or `Failed`. Dropping the receiver cancels the job.
    pub fn submit(&self, req: GenerateRequest) -> Result<mpsc::Receiver<JobEvent>, SubmitError> {
        self.submit_with(req, None)
    }

    /// [`submit`](Self::submit) with explicit noise (`None`: seeded from `req.seed`).
    pub fn submit_with(
        &self,
        req: GenerateRequest,
        noise: Option<NoiseSource>,
    ) -> Result<mpsc::Receiver<JobEvent>, SubmitError> {
        if self.shared.shutting_down.load(Ordering::SeqCst) {
            return Err(SubmitError::ShuttingDown);
        }
        let bundle = &self.shared.bundle;
        job::check_request(&req, bundle).map_err(SubmitError::Invalid)?;
        let schedule = {
            let mut map = self
                .shared
                .schedules
                .lock()
                .unwrap_or_else(|p| p.into_inner());
            match map.get(&req.steps) {
                Some(s) => s.clone(),
                None => {
                    let s = Arc::new(
                        crate::unipc::Schedule::new(&bundle.manifest.unipc_config(), req.steps)
                            .map_err(|e| SubmitError::Invalid(e.to_string()))?,
                    );
                    map.insert(req.steps, s.clone());
                    s
                }
            }
        };
        let (etx, erx) = mpsc::channel(job::event_capacity(&req));
        let noise = noise.unwrap_or(NoiseSource::Seeded(req.seed));
        let id = self.shared.next_id.fetch_add(1, Ordering::Relaxed);
        let job = Job::new(
            id,
            req,
            bundle.clone(),
            schedule,
            noise,
            Sink::Channel(etx),
            false,
        )
        .map_err(SubmitError::Invalid)?;
        let guard = self.shared.tx.lock().unwrap_or_else(|p| p.into_inner());
        let tx = guard.as_ref().ok_or(SubmitError::ShuttingDown)?;
        // count before sending so the engine's decrement never underflows
        let d = self.shared.depth.fetch_add(1, Ordering::SeqCst) + 1;
        match tx.try_send(Submission { job }) {
            Ok(()) => {
                METRICS.queue_depth.set(d as i64);
                Ok(erx)
            }
            Err(e) => {
                self.shared.depth.fetch_sub(1, Ordering::SeqCst);
                Err(match e {
                    std_mpsc::TrySendError::Full(_) => SubmitError::QueueFull,
                    std_mpsc::TrySendError::Disconnected(_) => SubmitError::ShuttingDown,
                })
            }
        }
    }

    pub fn bundle(&self) -> &Arc<Bundle> {
        &self.shared.bundle
    }

    /// Jobs waiting to be admitted.
    pub fn queue_depth(&self) -> usize {
        self.shared.depth.load(Ordering::SeqCst)
    }

    /// Stop taking work; jobs already accepted (queued or running) still finish, then
    /// the engine thread exits. Non-blocking; see [`join`](Self::join).
    pub fn shutdown(&self) {
        self.shared.shutting_down.store(true, Ordering::SeqCst);
        self.shared
            .tx
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .take();
    }

    pub fn is_shutting_down(&self) -> bool {
        self.shared.shutting_down.load(Ordering::SeqCst)
    }

    /// Whether the engine thread has exited.
    pub fn is_finished(&self) -> bool {
        match &*self.shared.thread.lock().unwrap_or_else(|p| p.into_inner()) {
            Some(h) => h.is_finished(),
            None => true,
        }
    }

    /// Block until the engine thread has exited (after [`shutdown`](Self::shutdown)).
    /// Call from a blocking context (e.g. `tokio::task::spawn_blocking`).
    pub fn join(&self) {
        let h = self
            .shared
            .thread
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .take();
        if let Some(h) = h {
            let _ = h.join();
        }
    }
}

/// Submit and wait for the result, blocking the calling thread (the CLI). Must not be
/// called from inside a tokio runtime's async context.
pub fn generate_blocking(
    handle: &EngineHandle,
    req: GenerateRequest,
) -> Result<GenerateResult, EngineError> {
    let mut rx = handle.submit(req)?;
    wait_blocking(&mut rx)
}

/// Wait for a job's `Done` (ignoring its stage updates), blocking.
pub fn wait_blocking(rx: &mut mpsc::Receiver<JobEvent>) -> Result<GenerateResult, EngineError> {
    loop {
        match rx.blocking_recv() {
            Some(JobEvent::Stage(_)) => continue,
            Some(JobEvent::Done(r)) => return Ok(r),
            Some(JobEvent::Failed(m)) => return Err(EngineError::Failed(m)),
            None => return Err(EngineError::Disconnected),
        }
    }
}

/// Everything one job produced when run without the engine thread.
#[derive(Debug, Clone)]
pub struct RunOutput {
    pub result: GenerateResult,
    /// The job's events in order (stage updates, then `Done`).
    pub events: Vec<JobEvent>,
    pub trace: Trace,
}

/// Run one request to completion on `backend`, on this thread, with the given noise.
/// The same job code and tick as the engine thread.
pub fn run_single(
    backend: &mut Backend,
    bundle: &Arc<Bundle>,
    req: &GenerateRequest,
    noise: NoiseSource,
) -> Result<GenerateResult, EngineError> {
    run_single_traced(backend, bundle, req, noise).map(|o| o.result)
}

/// [`run_single`] returning the events and the trace too.
pub fn run_single_traced(
    backend: &mut Backend,
    bundle: &Arc<Bundle>,
    req: &GenerateRequest,
    noise: NoiseSource,
) -> Result<RunOutput, EngineError> {
    run_batch(backend, bundle, vec![(req.clone(), noise)])
        .pop()
        .expect("one output per request")
}

/// Run several requests together, batched exactly as the engine thread batches
/// concurrent jobs (all admitted at once). One output per request, in order.
pub fn run_batch(
    backend: &mut Backend,
    bundle: &Arc<Bundle>,
    reqs: Vec<(GenerateRequest, NoiseSource)>,
) -> Vec<Result<RunOutput, EngineError>> {
    let mut batcher = Batcher::new(bundle.clone(), true);
    let n = reqs.len();
    let mut outs: Vec<Option<Result<RunOutput, EngineError>>> = (0..n).map(|_| None).collect();
    for (i, (req, noise)) in reqs.into_iter().enumerate() {
        let schedule = match batcher.schedule(req.steps) {
            Ok(s) => s,
            Err(e) => {
                outs[i] = Some(Err(EngineError::Invalid(e)));
                continue;
            }
        };
        match Job::new(
            i as u64,
            req,
            bundle.clone(),
            schedule,
            noise,
            Sink::Collect(Vec::new()),
            true,
        ) {
            Ok(job) => batcher.push(job),
            Err(e) => outs[i] = Some(Err(EngineError::Invalid(e))),
        }
    }
    while !batcher.is_idle() {
        batcher.tick(backend);
    }
    for mut job in batcher.done.drain(..) {
        let i = job.id as usize;
        let events = job.take_events();
        let trace = job.take_trace().unwrap_or_default();
        let out = match events.last() {
            Some(JobEvent::Done(r)) => Ok(RunOutput {
                result: r.clone(),
                events,
                trace,
            }),
            Some(JobEvent::Failed(m)) => Err(EngineError::Failed(m.clone())),
            _ => Err(EngineError::Disconnected),
        };
        outs[i] = Some(out);
    }
    outs.into_iter()
        .map(|o| o.unwrap_or(Err(EngineError::Disconnected)))
        .collect()
}

/// The token ids of the unconditional branch (the empty text), as the engine uses them.
pub fn uncond_token_ids(bundle: &Bundle) -> Result<Vec<i64>, EngineError> {
    bundle
        .tokenize("")
        .map_err(|e| EngineError::Invalid(e.to_string()))
}
