//! The engine: worker threads, each owning its own ONNX Runtime sessions, that run
//! the admitted jobs batched at the step level, all fed from one queue.
//!
//! - `job`: one request's state machine and per-row math (slots, CFG, UniPC, output).
//! - `batch`: the tick that packs a worker's runnable jobs into one padded call per graph.
//! - `queue`: admission (oldest first, job and cell budgets, the queue delay, the
//!   balance between workers).
//! - here: the public handle (bounded queue, deadlines, cancellation, shutdown,
//!   warmup, stats) and the worker loop, plus [`run_single`]/[`run_batch`], which
//!   drive the same tick without a thread (the CLI and the parity tests).
//!
//! Why several workers rather than one with more intra-op threads: the model's calls
//! are small (2 to 16 rows), so a second intra-op thread costs more in hand-offs than
//! it gains, and on one thread a call's cost grows nearly with its rows, so batching
//! saves only the per-call overhead (docs/performance.md). N workers of one intra-op
//! thread each run N jobs on N cores, as Triton's instance groups do. A job stays on
//! the worker that admitted it, and its numbers depend neither on the worker nor on
//! its batch: every worker opens the same graphs with the same settings, and padding
//! is exact.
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
use job::{End, Footprint, Job, Sink};
use queue::Limits;

/// Engine settings.
#[derive(Debug, Clone)]
pub struct EngineConfig {
    /// The ONNX Runtime library (`None`: `ORT_DYLIB_PATH`).
    pub ort_dylib: Option<PathBuf>,
    /// Jobs that may wait for the engine; more -> [`SubmitError::QueueFull`].
    pub queue_capacity: usize,
    /// Worker threads, each with its own sessions and batch, all taking jobs from
    /// the one queue (0 is taken as 1). The batching limits apply per worker.
    pub workers: usize,
    /// Intra-op threads per ONNX Runtime session (0: ONNX Runtime's default); every
    /// worker's sessions get this many.
    pub intra_threads: usize,
    /// Run the int8 variants of the graphs that have one.
    pub int8: bool,
    /// Run the unsplit denoiser even when the bundle has the stage graphs.
    pub no_stage_cache: bool,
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
            workers: 1,
            intra_threads: 0,
            int8: false,
            no_stage_cache: false,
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
    #[error("cannot start an engine thread: {0}")]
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
    /// The job continues a request already admitted (a later window of a timeline):
    /// it is queued even when the queue is at capacity, so an admitted request is not
    /// refused halfway. Each such request has at most its samples' jobs queued.
    pub continuation: bool,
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
    /// The most workers that had jobs at the same time.
    pub max_busy_workers: usize,
}

/// The engine's own counters, shared by its workers and its handles.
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
    max_busy_workers: AtomicUsize,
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
            max_busy_workers: getu(&self.max_busy_workers),
        }
    }
}

/// The queue between the handles and the workers, and what each worker runs.
struct InboxState {
    jobs: VecDeque<Job>,
    /// Per worker: jobs that only it may take (the warmup's: every worker must run
    /// a full batch on its own sessions once).
    pinned: Vec<VecDeque<Job>>,
    /// Per worker: the jobs it runs as of its last step boundary, which the others
    /// balance against; `None` once it has stopped.
    loads: Vec<Option<Vec<Footprint>>>,
    /// No more submissions (shutdown); each worker exits once the queue and its
    /// running jobs are done, and no request holds the engine.
    closed: bool,
    /// Drop everything and exit now.
    abort: bool,
    /// Requests that may still queue continuation jobs (a timeline between windows):
    /// while any does, a shutdown still takes them and the workers wait for them.
    holds: usize,
}

impl InboxState {
    /// Jobs waiting to be admitted, pinned ones included.
    fn queued(&self) -> usize {
        self.jobs.len() + self.pinned.iter().map(VecDeque::len).sum::<usize>()
    }

    /// Worker `me` runs `running`: record it for the others (and the stats).
    fn report(&mut self, me: usize, running: Vec<Footprint>, counters: &Counters) {
        self.loads[me] = Some(running);
        let busy = self
            .loads
            .iter()
            .filter(|l| l.as_ref().is_some_and(|l| !l.is_empty()))
            .count();
        counters.max_busy_workers.fetch_max(busy, Ordering::Relaxed);
    }
}

struct Inbox {
    state: Mutex<InboxState>,
    wake: Condvar,
}

impl Inbox {
    fn new(workers: usize) -> Inbox {
        Inbox {
            state: Mutex::new(InboxState {
                jobs: VecDeque::new(),
                pinned: (0..workers).map(|_| VecDeque::new()).collect(),
                loads: vec![Some(Vec::new()); workers],
                closed: false,
                abort: false,
                holds: 0,
            }),
            wake: Condvar::new(),
        }
    }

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
    threads: Mutex<Vec<std::thread::JoinHandle<()>>>,
    schedules: Mutex<std::collections::HashMap<usize, Arc<crate::unipc::Schedule>>>,
}

impl Drop for Shared {
    /// The last handle is gone: no one can submit any more, so the workers finish
    /// what they have and exit.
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
    /// Jobs of the batch that each worker ran.
    pub jobs: usize,
    /// Workers that each ran that batch on their own sessions.
    pub workers: usize,
    /// Rows of the largest denoiser call it made.
    pub rows: usize,
    pub frames: usize,
    pub elapsed: Duration,
}

pub struct Engine;

impl Engine {
    /// Open every worker's sessions (load errors come back here), encode the empty
    /// text once per worker, and start the workers.
    pub fn start(bundle: Arc<Bundle>, cfg: EngineConfig) -> Result<EngineHandle, EngineError> {
        let n = cfg.workers.max(1);
        let backend_cfg = BackendConfig {
            ort_dylib: cfg.ort_dylib.clone(),
            intra_threads: cfg.intra_threads,
            int8: cfg.int8,
            device: cfg.device,
            no_stage_cache: cfg.no_stage_cache,
        };
        let counters = Arc::new(Counters::default());
        let mut workers = Vec::with_capacity(n);
        for mut backend in load_backends(&bundle, &backend_cfg, n)? {
            let mut batcher = Batcher::new(bundle.clone(), false, counters.clone());
            batcher
                .ensure_uncond(&mut backend)
                .map_err(EngineError::Failed)?;
            workers.push((backend, batcher));
        }
        let inbox = Arc::new(Inbox::new(n));
        let limits = cfg.limits();
        tracing::info!(
            workers = n,
            intra_op_threads = cfg.intra_threads,
            max_batch = limits.max_batch,
            max_batch_frames = limits.max_cells,
            max_queue_delay_ms = limits.max_delay.as_millis() as u64,
            queue_capacity = cfg.queue_capacity,
            device = %cfg.device,
            stage_graphs = crate::backend::uses_stage_graphs(&bundle, cfg.int8, cfg.no_stage_cache),
            "engine started"
        );
        let shared = Arc::new(Shared {
            bundle,
            config: cfg,
            inbox: inbox.clone(),
            counters: counters.clone(),
            shutting_down: AtomicBool::new(false),
            next_id: AtomicU64::new(1),
            threads: Mutex::new(Vec::with_capacity(n)),
            schedules: Mutex::new(Default::default()),
        });
        for (me, (backend, batcher)) in workers.into_iter().enumerate() {
            let worker = Worker {
                me,
                backend,
                batcher,
                inbox: inbox.clone(),
                counters: counters.clone(),
                limits,
            };
            // On an error the workers already started see the queue closed (the
            // handle is dropped) and exit.
            let th = std::thread::Builder::new()
                .name(format!("pmg-engine-{me}"))
                .spawn(move || worker.run())
                .map_err(|e| EngineError::Thread(e.to_string()))?;
            shared
                .threads
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .push(th);
        }
        Ok(EngineHandle { shared })
    }
}

/// `n` sets of sessions, opened at the same time (each takes a core while ONNX
/// Runtime optimizes the graphs). Each worker gets its own: `Session::run` takes
/// `&mut self`, so sessions are never shared between threads.
fn load_backends(
    bundle: &Bundle,
    cfg: &BackendConfig,
    n: usize,
) -> Result<Vec<Backend>, EngineError> {
    if n == 1 {
        return Ok(vec![Backend::load(bundle, cfg)?]);
    }
    std::thread::scope(|scope| {
        let loads = (0..n)
            .map(|i| {
                std::thread::Builder::new()
                    .name(format!("pmg-load-{i}"))
                    .spawn_scoped(scope, || Backend::load(bundle, cfg))
                    .map_err(|e| EngineError::Thread(e.to_string()))
            })
            .collect::<Result<Vec<_>, _>>()?;
        loads
            .into_iter()
            .map(|h| match h.join() {
                Ok(backend) => Ok(backend?),
                Err(_) => Err(EngineError::Thread(
                    "opening a worker's sessions panicked".into(),
                )),
            })
            .collect()
    })
}

/// What a worker does next.
enum Next {
    Admit(Vec<Job>),
    Abort,
    Stop,
}

/// Between two ticks of worker `me`: report what it runs, drop queued jobs that
/// are gone, then admit what the limits and the balance between workers allow (its
/// pinned jobs first). Blocks while the worker is idle and nothing may start yet.
fn next_jobs(
    me: usize,
    inbox: &Inbox,
    counters: &Counters,
    batcher: &Batcher,
    limits: &Limits,
) -> Next {
    let mut guard = inbox.lock();
    loop {
        let st = &mut *guard;
        if st.abort {
            return Next::Abort;
        }
        let now = Instant::now();
        let mut keep = |j: &mut Job| {
            if j.drop_if_left(now) {
                counters.record_end(j.end);
                METRICS.queue_depth.dec();
                false
            } else {
                true
            }
        };
        st.jobs.retain_mut(&mut keep);
        st.pinned[me].retain_mut(&mut keep);
        let running = batcher.footprints();
        st.report(me, running.clone(), counters);
        let waited = st
            .jobs
            .front()
            .map(|j| now.saturating_duration_since(j.submitted()));
        let admit = if !st.pinned[me].is_empty() {
            // not held back: they are all queued at once
            let pinned = st.pinned[me].iter().map(Job::footprint);
            let plan = queue::plan_among(&running, &[], pinned, limits);
            Some(st.pinned[me].drain(..plan.admit).collect::<Vec<Job>>())
        } else if let Some(w) = waited {
            let others: Vec<&[Footprint]> = (st.loads.iter().enumerate())
                .filter(|&(i, _)| i != me)
                .filter_map(|(_, load)| load.as_deref())
                .collect();
            let waiting = st.jobs.iter().map(Job::footprint);
            let plan = queue::plan_among(&running, &others, waiting, limits);
            queue::admit_now(&plan, w, st.closed, limits)
                .then(|| st.jobs.drain(..plan.admit).collect())
        } else {
            None
        };
        if let Some(jobs) = admit.filter(|j| !j.is_empty()) {
            METRICS.queue_depth.sub(jobs.len() as i64);
            let load = running.into_iter().chain(jobs.iter().map(Job::footprint));
            st.report(me, load.collect(), counters);
            return Next::Admit(jobs);
        }
        if !batcher.is_idle() {
            return Next::Admit(Vec::new());
        }
        guard = match waited {
            None if st.closed && st.holds == 0 => return Next::Stop,
            None => inbox.wake.wait(guard).unwrap_or_else(|p| p.into_inner()),
            Some(w) => {
                let left = limits
                    .max_delay
                    .saturating_sub(w)
                    .max(Duration::from_millis(1));
                inbox
                    .wake
                    .wait_timeout(guard, left)
                    .unwrap_or_else(|p| p.into_inner())
                    .0
            }
        };
    }
}

/// One worker: its sessions, its batch, and the shared queue.
struct Worker {
    me: usize,
    backend: Backend,
    batcher: Batcher,
    inbox: Arc<Inbox>,
    counters: Arc<Counters>,
    limits: Limits,
}

/// Marks a worker stopped when its loop ends, a panic included, so that the
/// others no longer leave jobs for it.
struct Stopped<'a> {
    inbox: &'a Inbox,
    me: usize,
}

impl Drop for Stopped<'_> {
    fn drop(&mut self) {
        self.inbox.lock().loads[self.me] = None;
    }
}

impl Worker {
    fn run(mut self) {
        let me = self.me;
        let _stopped = Stopped {
            inbox: &self.inbox,
            me,
        };
        loop {
            let next = next_jobs(me, &self.inbox, &self.counters, &self.batcher, &self.limits);
            match next {
                Next::Stop => break,
                Next::Abort => {
                    let queued: Vec<Job> = {
                        let mut st = self.inbox.lock();
                        let mut queued: Vec<Job> = st.jobs.drain(..).collect();
                        for pinned in &mut st.pinned {
                            queued.extend(pinned.drain(..));
                        }
                        queued
                    };
                    for _ in &queued {
                        METRICS.queue_depth.dec();
                        self.counters.record_end(Some(End::Failed));
                    }
                    let running = self.batcher.jobs.len();
                    self.batcher.abort_all();
                    tracing::warn!(
                        worker = me,
                        queued = queued.len(),
                        running,
                        "engine aborted: unfinished jobs dropped"
                    );
                    break;
                }
                Next::Admit(jobs) => {
                    for job in jobs {
                        self.batcher.push(job);
                    }
                }
            }
            if self.batcher.is_idle() {
                continue;
            }
            let (batcher, backend) = (&mut self.batcher, &mut self.backend);
            let tick =
                std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| batcher.tick(backend)));
            if tick.is_err() {
                tracing::error!(
                    worker = me,
                    "engine tick panicked; failing the jobs in flight"
                );
                self.batcher.fail_all("internal error in the engine");
            }
        }
        tracing::info!(worker = me, "engine worker stopped");
    }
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
        let force = opts.continuation;
        let (job, rx) = self.make_job(req, opts)?;
        self.enqueue(vec![(None, job)], force)?;
        Ok(rx)
    }

    /// Queue several jobs, all or none, with the same options (a timeline window's
    /// samples); receivers in the order of `reqs`.
    pub fn submit_all(
        &self,
        reqs: Vec<GenerateRequest>,
        opts: SubmitOptions,
    ) -> Result<Vec<mpsc::Receiver<JobEvent>>, SubmitError> {
        let force = opts.continuation;
        let mut jobs = Vec::with_capacity(reqs.len());
        let mut receivers = Vec::with_capacity(reqs.len());
        for req in reqs {
            let (job, rx) = self.make_job(
                req,
                SubmitOptions {
                    noise: opts.noise.clone(),
                    ..opts
                },
            )?;
            jobs.push((None, job));
            receivers.push(rx);
        }
        self.enqueue(jobs, force)?;
        Ok(receivers)
    }

    fn make_job(
        &self,
        req: GenerateRequest,
        opts: SubmitOptions,
    ) -> Result<(Job, mpsc::Receiver<JobEvent>), SubmitError> {
        // a continuation is refused later, by `enqueue`, if nothing holds the engine
        if self.shared.shutting_down.load(Ordering::SeqCst) && !opts.continuation {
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

    /// Queue `jobs` together (all or none), each for any worker (`None`) or for
    /// one; `force` ignores the capacity.
    fn enqueue(&self, jobs: Vec<(Option<usize>, Job)>, force: bool) -> Result<(), SubmitError> {
        let mut st = self.shared.inbox.lock();
        // after a shutdown, only the continuations of requests that hold the engine
        if st.closed && (st.abort || !force || st.holds == 0) {
            return Err(SubmitError::ShuttingDown);
        }
        if !force && st.queued() + jobs.len() > self.shared.config.queue_capacity.max(1) {
            return Err(SubmitError::QueueFull);
        }
        METRICS.queue_depth.add(jobs.len() as i64);
        for (worker, job) in jobs {
            match worker {
                Some(w) => st.pinned[w].push_back(job),
                None => st.jobs.push_back(job),
            }
        }
        drop(st);
        self.shared.inbox.wake.notify_all();
        Ok(())
    }

    /// Keeps the engine's workers for a request that will queue more jobs (a timeline's
    /// later windows, as continuations): a shutdown lets it finish, as it lets queued
    /// and running jobs finish. Dropping the hold releases them.
    pub fn hold(&self) -> Hold {
        self.shared.inbox.lock().holds += 1;
        Hold(self.shared.inbox.clone())
    }

    /// Run one generation at the largest batch on every worker before taking
    /// traffic, so the first requests do not pay ONNX Runtime's first-run costs (and
    /// a batch that does not fit in memory fails now, not under load): per worker,
    /// `max_batch` jobs of one sample pinned to it, a typical length (120 frames
    /// within the bundle's range), no keyframes, one stage of two steps. The
    /// workers warm up at the same time. Blocking; call outside async code.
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
        let workers = self.workers();
        let t0 = Instant::now();
        let mut jobs = Vec::with_capacity(n * workers);
        let mut receivers = Vec::with_capacity(n * workers);
        let mut rows_per_job = 0;
        for (w, i) in (0..workers).flat_map(|w| (0..n).map(move |i| (w, i))) {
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
                stage_events: true,
                self_check: false,
                trust: Vec::new(),
            };
            let (job, rx) = self.make_job(req, SubmitOptions::default())?;
            rows_per_job = job.footprint().rows;
            jobs.push((Some(w), job));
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
            workers,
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

    /// Worker threads (each with its own sessions).
    pub fn workers(&self) -> usize {
        self.shared.config.workers.max(1)
    }

    /// Jobs waiting to be admitted.
    pub fn queue_depth(&self) -> usize {
        self.shared.inbox.lock().queued()
    }

    /// Jobs admitted and not yet finished, over all workers.
    pub fn running_jobs(&self) -> usize {
        self.shared.counters.running.load(Ordering::Relaxed)
    }

    pub fn stats(&self) -> EngineStats {
        let queued = self.queue_depth();
        self.shared.counters.snapshot(queued)
    }

    /// Stop taking work; jobs already accepted (queued or running) still finish, then
    /// the workers exit. Non-blocking; see [`join`](Self::join).
    pub fn shutdown(&self) {
        self.shared.shutting_down.store(true, Ordering::SeqCst);
        self.shared.inbox.lock().closed = true;
        self.shared.inbox.wake.notify_all();
    }

    /// Stop now: queued and running jobs are dropped at the next step (their
    /// receivers see the channel close), then the workers exit.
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

    /// Whether every worker has exited.
    pub fn is_finished(&self) -> bool {
        let threads = self
            .shared
            .threads
            .lock()
            .unwrap_or_else(|p| p.into_inner());
        threads.iter().all(|h| h.is_finished())
    }

    /// Block until every worker has exited (after [`shutdown`](Self::shutdown)).
    /// Call from a blocking context (e.g. `tokio::task::spawn_blocking`).
    pub fn join(&self) {
        let threads = std::mem::take(
            &mut *self
                .shared
                .threads
                .lock()
                .unwrap_or_else(|p| p.into_inner()),
        );
        for h in threads {
            let _ = h.join();
        }
    }
}

/// A request's hold on the engine ([`EngineHandle::hold`]).
pub struct Hold(Arc<Inbox>);

impl Drop for Hold {
    fn drop(&mut self) {
        self.0.lock().holds -= 1;
        // a worker waiting for the last hold to go may now stop
        self.0.wake.notify_all();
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

/// Everything one job produced when run without a worker thread.
#[derive(Debug, Clone)]
pub struct RunOutput {
    pub result: GenerateResult,
    /// The job's events in order (stage updates, then `Done`).
    pub events: Vec<JobEvent>,
    pub trace: Trace,
}

/// Run one request to completion on `backend`, on this thread, with the given noise.
/// The same job code and tick as the workers.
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

/// Run several requests together, batched exactly as a worker batches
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
