//! The engine: a thread that owns the ONNX Runtime sessions and runs every admitted
//! job, batched at the step level.
//!
//! - `job`: one request's state machine and per-row math (slots, CFG, UniPC, output).
//! - `batch`: the tick that packs all runnable jobs into one padded call per graph.
//! - `queue`: admission (oldest first, job and cell budgets, the queue delay).
//! - here: the public handle (bounded queue, deadlines, cancellation, shutdown,
//!   warmup, stats) and the thread loop, plus [`run_single`]/[`run_batch`], which
//!   drive the same tick without a thread (the CLI and the parity tests).
//!
//! Front ends talk to the engine only through [`EngineHandle::submit`] and friends:
//! a bounded queue (full -> [`SubmitError::QueueFull`], which they map to 429) and
//! a per-job channel of [`JobEvent`]s. Dropping the receiver cancels the job at its
//! next step; a job whose deadline passed is dropped the same way.

mod batch;
mod job;
mod queue;

use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use tokio::sync::mpsc;

use crate::backend::{Backend, BackendConfig, BackendError, Device};
use crate::bundle::Bundle;
use crate::metrics::METRICS;
use crate::request::{GenerateRequest, GenerateResult, JobEvent};

pub use crate::noise::NoiseSource;
pub use job::{Trace, KIND_EARLIER, KIND_GIVEN, KIND_NONE, KIND_PAD};

use batch::Batcher;
use job::{End, Job, Sink};
use queue::Limits;

/// Engine settings.
#[derive(Debug, Clone)]
pub struct EngineConfig {
    /// The ONNX Runtime library (`None`: `ORT_DYLIB_PATH`).
    pub ort_dylib: Option<PathBuf>,
    /// Jobs that may wait for the engine; more -> [`SubmitError::QueueFull`].
    pub queue_capacity: usize,
    /// Intra-op threads per ONNX Runtime session (0: ONNX Runtime's default).
    pub intra_threads: usize,
    /// Run the int8 variants of the graphs that have one.
    pub int8: bool,
    /// Jobs stepped together at most (each takes `samples x 2` rows of a call).
    pub max_batch: usize,
    /// Padded cells of one denoiser call at most: rows (`samples x 2` per job) times
    /// the target slots of the largest stage among the jobs. Checked when a job is
    /// admitted, against its largest stage; a job over the budget by itself runs
    /// alone. 0: no limit.
    pub max_batch_frames: usize,
    /// How long a job may wait for more jobs to fill the batch before it starts
    /// (while the batch is below `max_batch` and the budget). 0: start at once.
    pub max_queue_delay: Duration,
    /// Where the graphs run.
    pub device: Device,
}

impl Default for EngineConfig {
    fn default() -> EngineConfig {
        EngineConfig {
            ort_dylib: None,
            queue_capacity: 64,
            intra_threads: 0,
            int8: false,
            max_batch: 8,
            max_batch_frames: 0,
            max_queue_delay: Duration::ZERO,
            device: Device::Cpu,
        }
    }
}

impl EngineConfig {
    fn limits(&self) -> Limits {
        Limits {
            max_batch: self.max_batch.max(1),
            max_cells: self.max_batch_frames,
            max_delay: self.max_queue_delay,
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

/// Per-job options of [`EngineHandle::submit_with_options`].
#[derive(Debug, Clone, Default)]
pub struct SubmitOptions {
    /// The noise (`None`: seeded from the request's seed).
    pub noise: Option<NoiseSource>,
    /// When the request gives up: a job still queued or running then is dropped
    /// at its next step (its receiver sees the channel close).
    pub deadline: Option<Instant>,
}

/// What one engine has done so far (its own counts; the Prometheus metrics are
/// process-wide).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct EngineStats {
    /// Jobs waiting to be admitted.
    pub queued: usize,
    /// Jobs admitted and not yet finished.
    pub running: usize,
    pub admitted: u64,
    pub finished: u64,
    pub failed: u64,
    /// Dropped because the client went away.
    pub cancelled: u64,
    /// Dropped because the deadline passed.
    pub expired: u64,
    pub denoise_calls: u64,
    /// Denoiser calls that stepped more than one job.
    pub batched_calls: u64,
    pub max_jobs_per_call: usize,
    pub max_rows_per_call: usize,
    /// Largest padded `rows x target slots` of a call.
    pub max_cells_per_call: usize,
}

/// The engine's own counters, shared by its thread and its handles.
#[derive(Debug, Default)]
pub(crate) struct Counters {
    admitted: AtomicU64,
    running: AtomicUsize,
    finished: AtomicU64,
    failed: AtomicU64,
    cancelled: AtomicU64,
    expired: AtomicU64,
    denoise_calls: AtomicU64,
    batched_calls: AtomicU64,
    max_jobs_per_call: AtomicUsize,
    max_rows_per_call: AtomicUsize,
    max_cells_per_call: AtomicUsize,
}

impl Counters {
    pub(crate) fn record_end(&self, end: Option<End>) {
        let c = match end {
            Some(End::Done) => &self.finished,
            Some(End::Cancelled) => &self.cancelled,
            Some(End::Expired) => &self.expired,
            Some(End::Failed) | None => &self.failed,
        };
        c.fetch_add(1, Ordering::Relaxed);
    }

    pub(crate) fn record_call(&self, jobs: usize, rows: usize, cells: usize) {
        self.denoise_calls.fetch_add(1, Ordering::Relaxed);
        if jobs > 1 {
            self.batched_calls.fetch_add(1, Ordering::Relaxed);
        }
        self.max_jobs_per_call.fetch_max(jobs, Ordering::Relaxed);
        self.max_rows_per_call.fetch_max(rows, Ordering::Relaxed);
        self.max_cells_per_call.fetch_max(cells, Ordering::Relaxed);
    }

    fn snapshot(&self, queued: usize) -> EngineStats {
        let get = |a: &AtomicU64| a.load(Ordering::Relaxed);
        let getu = |a: &AtomicUsize| a.load(Ordering::Relaxed);
        EngineStats {
            queued,
            running: getu(&self.running),
            admitted: get(&self.admitted),
            finished: get(&self.finished),
            failed: get(&self.failed),
            cancelled: get(&self.cancelled),
            expired: get(&self.expired),
            denoise_calls: get(&self.denoise_calls),
            batched_calls: get(&self.batched_calls),
            max_jobs_per_call: getu(&self.max_jobs_per_call),
            max_rows_per_call: getu(&self.max_rows_per_call),
            max_cells_per_call: getu(&self.max_cells_per_call),
        }
    }
}

/// The queue between the handles and the engine thread.
#[derive(Default)]
struct InboxState {
    jobs: VecDeque<Job>,
    /// No more submissions (shutdown); the engine exits once the queue and its
    /// running jobs are done.
    closed: bool,
    /// Drop everything and exit now.
    abort: bool,
}

#[derive(Default)]
struct Inbox {
    state: Mutex<InboxState>,
    wake: Condvar,
}

impl Inbox {
    fn lock(&self) -> MutexGuard<'_, InboxState> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }
}

struct Shared {
    bundle: Arc<Bundle>,
    config: EngineConfig,
    inbox: Arc<Inbox>,
    counters: Arc<Counters>,
    shutting_down: AtomicBool,
    next_id: AtomicU64,
    thread: Mutex<Option<std::thread::JoinHandle<()>>>,
    schedules: Mutex<std::collections::HashMap<usize, Arc<crate::unipc::Schedule>>>,
}

impl Drop for Shared {
    /// The last handle is gone: no one can submit any more, so the engine thread
    /// finishes what it has and exits.
    fn drop(&mut self) {
        self.inbox.lock().closed = true;
        self.inbox.wake.notify_all();
    }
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

/// What the start-up warmup ran.
#[derive(Debug, Clone, Copy)]
pub struct WarmupReport {
    pub jobs: usize,
    /// Rows of the largest denoiser call it made.
    pub rows: usize,
    pub frames: usize,
    pub elapsed: Duration,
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
                device: cfg.device,
            },
        )?;
        let counters = Arc::new(Counters::default());
        let mut batcher = Batcher::new(bundle.clone(), false, counters.clone());
        batcher
            .ensure_uncond(&mut backend)
            .map_err(EngineError::Failed)?;
        let inbox = Arc::new(Inbox::default());
        let limits = cfg.limits();
        tracing::info!(
            max_batch = limits.max_batch,
            max_batch_frames = limits.max_cells,
            max_queue_delay_ms = limits.max_delay.as_millis() as u64,
            queue_capacity = cfg.queue_capacity,
            device = %cfg.device,
            "engine started"
        );
        let shared = Arc::new(Shared {
            bundle,
            config: cfg,
            inbox: inbox.clone(),
            counters: counters.clone(),
            shutting_down: AtomicBool::new(false),
            next_id: AtomicU64::new(1),
            thread: Mutex::new(None),
            schedules: Mutex::new(Default::default()),
        });
        let th = std::thread::Builder::new()
            .name("pmg-engine".into())
            .spawn(move || engine_loop(backend, batcher, inbox, counters, limits))
            .map_err(|e| EngineError::Thread(e.to_string()))?;
        *shared.thread.lock().unwrap_or_else(|p| p.into_inner()) = Some(th);
        Ok(EngineHandle { shared })
    }
}

/// What the engine thread does next.
enum Next {
    Admit(Vec<Job>),
    Abort,
    Stop,
}

/// Between two ticks: drop queued jobs that are gone, then admit what the
/// limits allow. Blocks while the engine is idle and nothing may start yet.
fn next_jobs(inbox: &Inbox, counters: &Counters, batcher: &Batcher, limits: &Limits) -> Next {
    let mut st = inbox.lock();
    loop {
        if st.abort {
            return Next::Abort;
        }
        let now = Instant::now();
        st.jobs.retain_mut(|j| {
            if j.drop_if_left(now) {
                counters.record_end(j.end);
                METRICS.queue_depth.dec();
                false
            } else {
                true
            }
        });
        let running = batcher.footprints();
        let plan = queue::plan(&running, st.jobs.iter().map(Job::footprint), limits);
        let waited = st
            .jobs
            .front()
            .map(|j| now.saturating_duration_since(j.submitted()));
        if let Some(w) = waited {
            if queue::admit_now(&plan, w, st.closed, limits) {
                let jobs: Vec<Job> = st.jobs.drain(..plan.admit).collect();
                METRICS.queue_depth.sub(jobs.len() as i64);
                return Next::Admit(jobs);
            }
        }
        if !batcher.is_idle() {
            return Next::Admit(Vec::new());
        }
        st = match waited {
            None if st.closed => return Next::Stop,
            None => inbox.wake.wait(st).unwrap_or_else(|p| p.into_inner()),
            Some(w) => {
                let left = limits
                    .max_delay
                    .saturating_sub(w)
                    .max(Duration::from_millis(1));
                inbox
                    .wake
                    .wait_timeout(st, left)
                    .unwrap_or_else(|p| p.into_inner())
                    .0
            }
        };
    }
}

fn engine_loop(
    mut backend: Backend,
    mut batcher: Batcher,
    inbox: Arc<Inbox>,
    counters: Arc<Counters>,
    limits: Limits,
) {
    loop {
        match next_jobs(&inbox, &counters, &batcher, &limits) {
            Next::Stop => break,
            Next::Abort => {
                let queued: Vec<Job> = inbox.lock().jobs.drain(..).collect();
                for _ in &queued {
                    METRICS.queue_depth.dec();
                    counters.record_end(Some(End::Failed));
                }
                let running = batcher.jobs.len();
                batcher.abort_all();
                tracing::warn!(
                    queued = queued.len(),
                    running,
                    "engine aborted: unfinished jobs dropped"
                );
                break;
            }
            Next::Admit(jobs) => {
                for job in jobs {
                    batcher.push(job);
                }
            }
        }
        if batcher.is_idle() {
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
        self.submit_with_options(req, SubmitOptions::default())
    }

    /// [`submit`](Self::submit) with explicit noise (`None`: seeded from `req.seed`).
    pub fn submit_with(
        &self,
        req: GenerateRequest,
        noise: Option<NoiseSource>,
    ) -> Result<mpsc::Receiver<JobEvent>, SubmitError> {
        self.submit_with_options(
            req,
            SubmitOptions {
                noise,
                ..SubmitOptions::default()
            },
        )
    }

    /// [`submit`](Self::submit) with noise and a deadline.
    pub fn submit_with_options(
        &self,
        req: GenerateRequest,
        opts: SubmitOptions,
    ) -> Result<mpsc::Receiver<JobEvent>, SubmitError> {
        let (job, rx) = self.make_job(req, opts)?;
        self.enqueue(vec![job], false)?;
        Ok(rx)
    }

    fn make_job(
        &self,
        req: GenerateRequest,
        opts: SubmitOptions,
    ) -> Result<(Job, mpsc::Receiver<JobEvent>), SubmitError> {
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
        let noise = opts.noise.unwrap_or(NoiseSource::Seeded(req.seed));
        let id = self.shared.next_id.fetch_add(1, Ordering::Relaxed);
        let mut job = Job::new(
            id,
            req,
            bundle.clone(),
            schedule,
            noise,
            Sink::Channel(etx),
            false,
        )
        .map_err(SubmitError::Invalid)?;
        job.deadline = opts.deadline;
        Ok((job, erx))
    }

    /// Queue `jobs` together (all or none); `force` ignores the capacity.
    fn enqueue(&self, jobs: Vec<Job>, force: bool) -> Result<(), SubmitError> {
        let mut st = self.shared.inbox.lock();
        if st.closed {
            return Err(SubmitError::ShuttingDown);
        }
        if !force && st.jobs.len() + jobs.len() > self.shared.config.queue_capacity.max(1) {
            return Err(SubmitError::QueueFull);
        }
        METRICS.queue_depth.add(jobs.len() as i64);
        st.jobs.extend(jobs);
        drop(st);
        self.shared.inbox.wake.notify_all();
        Ok(())
    }

    /// Run one generation at the largest batch before taking traffic, so the first
    /// requests do not pay ONNX Runtime's first-run costs (and a batch that does not
    /// fit in memory fails now, not under load): `max_batch` jobs of one sample,
    /// a typical length (120 frames within the bundle's range), no keyframes, one
    /// stage of two steps. Blocking; call outside async code.
    pub fn warmup(&self) -> Result<WarmupReport, EngineError> {
        let bundle = self.shared.bundle.clone();
        let m = &bundle.manifest;
        let frames = 120usize.clamp(m.motion.min_frames.max(1), m.motion.max_frames.max(1));
        let text = "a person walks forward";
        let token_ids = bundle
            .tokenize(text)
            .or_else(|_| bundle.tokenize(""))
            .map_err(|e| EngineError::Invalid(format!("warmup text: {e}")))?;
        let n = self.shared.config.max_batch.max(1);
        let t0 = Instant::now();
        let mut jobs = Vec::with_capacity(n);
        let mut receivers = Vec::with_capacity(n);
        let mut rows_per_job = 0;
        for i in 0..n {
            let req = GenerateRequest {
                text: text.into(),
                token_ids: token_ids.clone(),
                frames,
                keyframes: Vec::new(),
                stages: 1,
                steps: 2,
                guidance: m.defaults.guidance,
                seed: i as u64,
                samples: 1,
                want_features: false,
                want_rotations: false,
                foot_lock: true,
            };
            let (job, rx) = self.make_job(req, SubmitOptions::default())?;
            rows_per_job = job.footprint().rows;
            jobs.push(job);
            receivers.push(rx);
        }
        self.enqueue(jobs, true)?;
        for mut rx in receivers {
            wait_blocking(&mut rx)?;
        }
        // a job's last event goes out just before the engine lets it go
        let settle = Instant::now() + Duration::from_secs(1);
        while self.running_jobs() > 0 && Instant::now() < settle {
            std::thread::sleep(Duration::from_millis(1));
        }
        let elapsed = t0.elapsed();
        METRICS.warmup_seconds.set(elapsed.as_secs_f64());
        Ok(WarmupReport {
            jobs: n,
            rows: self.stats().max_rows_per_call.max(rows_per_job),
            frames,
            elapsed,
        })
    }

    pub fn bundle(&self) -> &Arc<Bundle> {
        &self.shared.bundle
    }

    pub fn config(&self) -> &EngineConfig {
        &self.shared.config
    }

    /// Jobs waiting to be admitted.
    pub fn queue_depth(&self) -> usize {
        self.shared.inbox.lock().jobs.len()
    }

    /// Jobs admitted and not yet finished.
    pub fn running_jobs(&self) -> usize {
        self.shared.counters.running.load(Ordering::Relaxed)
    }

    pub fn stats(&self) -> EngineStats {
        let queued = self.queue_depth();
        self.shared.counters.snapshot(queued)
    }

    /// Stop taking work; jobs already accepted (queued or running) still finish, then
    /// the engine thread exits. Non-blocking; see [`join`](Self::join).
    pub fn shutdown(&self) {
        self.shared.shutting_down.store(true, Ordering::SeqCst);
        self.shared.inbox.lock().closed = true;
        self.shared.inbox.wake.notify_all();
    }

    /// Stop now: queued and running jobs are dropped at the next step (their
    /// receivers see the channel close), then the thread exits.
    pub fn abort(&self) {
        self.shared.shutting_down.store(true, Ordering::SeqCst);
        {
            let mut st = self.shared.inbox.lock();
            st.closed = true;
            st.abort = true;
        }
        self.shared.inbox.wake.notify_all();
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
    let mut batcher = Batcher::new(bundle.clone(), true, Arc::new(Counters::default()));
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
