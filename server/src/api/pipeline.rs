//! The transport-independent request path: validate and tokenize, queue the
//! job on the engine, then read its events until `Done`, a failure, or the
//! deadline. A request longer than one window runs its windows here, one after
//! another (`timeline` lays them out); a request of one window with the self-check
//! runs its hidden jobs first (`selfcheck`), then its own job with the trust they
//! gave, and so does each window of a timeline that holds enough keyframes. HTTP, gRPC
//! and the CLI all go through here.

use super::error::ApiError;
use super::validate::{self, Formats, GenerateBody, Limits, Validated};
use crate::engine::{EngineHandle, Hold, SubmitError, SubmitOptions};
use crate::metrics::METRICS;
use crate::request::{
    GenerateRequest, GenerateResult, JobEvent, Pose, Segment, StageUpdate, Timings, WindowUpdate,
};
use crate::selfcheck;
use crate::timeline::{self, Window};
use std::collections::VecDeque;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::mpsc;
use tokio::time::Instant;
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::{StreamExt, StreamMap};

/// A queued request and what its response needs besides the engine's result.
pub struct Submitted {
    run: Run,
    pub formats: Formats,
    /// The whole motion's frames.
    pub frames: usize,
    pub fps: f64,
    /// How the motion is generated (one window for a request that fits the model);
    /// a timeline's run shares it.
    pub windows: Arc<[Window]>,
    pub deadline: Deadline,
    engine: EngineHandle,
    _accepted: Option<Accepted>,
}

/// One engine job, the self-check's jobs before it, or a timeline's windows one after
/// another.
enum Run {
    Single(mpsc::Receiver<JobEvent>, Option<std::time::Instant>),
    Check(Box<CheckRun>),
    Timeline(Box<TimelineRun>),
}

/// The self-check's hidden jobs (one per keyframe, each without it), which run before
/// the request's own job; `Single` carries when they started, for the total time.
struct CheckRun {
    request: GenerateRequest,
    /// The frame each hidden job leaves out, in job order.
    frames: Vec<usize>,
    hidden: HiddenJobs,
    started: std::time::Instant,
    /// Keeps the engine's workers through a shutdown until the request's job is queued.
    _hold: Hold,
}

/// Self-check hidden jobs in flight (of one request, or of every sample of one timeline
/// window), and their results as they come, in job order.
struct HiddenJobs {
    jobs: StreamMap<usize, ReceiverStream<JobEvent>>,
    results: Vec<Option<GenerateResult>>,
}

impl HiddenJobs {
    fn new(receivers: Vec<mpsc::Receiver<JobEvent>>) -> HiddenJobs {
        HiddenJobs {
            results: vec![None; receivers.len()],
            jobs: receivers
                .into_iter()
                .map(ReceiverStream::new)
                .enumerate()
                .collect(),
        }
    }

    /// Waits until every job has its result; their stage events are skipped (hidden
    /// jobs make none).
    async fn finish(&mut self, engine: &EngineHandle, deadline: Deadline) -> Result<(), ApiError> {
        while self.results.iter().any(Option::is_none) {
            let event = tokio::time::timeout_at(deadline.at, self.jobs.next()).await;
            match event {
                Err(_) => {
                    return Err(ApiError::DeadlineExceeded {
                        after: deadline.budget,
                    })
                }
                Ok(None) => return Err(dropped(engine, deadline)),
                Ok(Some((_, JobEvent::Stage(_)))) => {}
                Ok(Some((i, JobEvent::Done(result)))) => self.results[i] = Some(result),
                Ok(Some((_, JobEvent::Failed(message)))) => return Err(failed(&message)),
            }
        }
        Ok(())
    }
}

/// The trust `hidden` jobs give a request of `keyframes` (`selfcheck::trust_of`): the
/// frame each left out and its result, whose sample `sample` predicts that frame. Each
/// trust is also observed in the `self_check_trust` metric.
fn trust_from(
    keyframes: &[crate::request::Keyframe],
    hidden: &[(usize, &GenerateResult)],
    sample: usize,
) -> f64 {
    let predicted: Vec<(usize, Pose)> = hidden
        .iter()
        .filter_map(|&(f, r)| Some((f, *r.samples.get(sample)?.joints.get(f)?)))
        .collect();
    let trust = selfcheck::trust_of(keyframes, &predicted);
    METRICS.self_check_trust.observe(trust);
    trust
}

/// A timeline window's self-check in flight: every sample's hidden jobs, queued
/// together, and the window's own jobs they hold back.
struct WindowCheck {
    /// Per hidden job: its sample and the (window) frame it leaves out.
    frames: Vec<(usize, usize)>,
    hidden: HiddenJobs,
    /// The window's request of each sample, queued with its trust once all are done.
    requests: Vec<GenerateRequest>,
}

impl CheckRun {
    /// Per sample, the trust the hidden keyframes give the model: sample `s` of each
    /// hidden job predicts the frame that job left out.
    fn trust(&self) -> Vec<f64> {
        let hidden: Vec<(usize, &GenerateResult)> = self
            .frames
            .iter()
            .zip(&self.hidden.results)
            .filter_map(|(&f, r)| Some((f, r.as_ref()?)))
            .collect();
        (0..self.request.samples)
            .map(|s| trust_from(&self.request.keyframes, &hidden, s))
            .collect()
    }
}

/// The state of a timeline between two calls of [`Submitted::next`]: the running
/// window's jobs (one per sample, which batch with each other and with other requests'
/// jobs), and what the windows before it made.
struct TimelineRun {
    request: GenerateRequest,
    segments: Vec<Segment>,
    windows: Arc<[Window]>,
    /// 0-based index of the running window.
    current: usize,
    jobs: StreamMap<usize, ReceiverStream<JobEvent>>,
    /// Per sample, the running window's result once it is done.
    results: Vec<Option<GenerateResult>>,
    /// The running window's self-check, until its jobs are queued.
    check: Option<WindowCheck>,
    assembly: Vec<timeline::Assembly>,
    /// Events ready to hand out (the window events, then `Done`).
    ready: VecDeque<Progress>,
    timings: Timings,
    started: std::time::Instant,
    /// Keeps the engine's workers through a shutdown until the last window is queued.
    _hold: Hold,
}

/// Counts one accepted request in the server's in-flight count while it lives.
pub struct Accepted(Arc<AtomicUsize>);

impl Accepted {
    pub fn new(count: Arc<AtomicUsize>) -> Accepted {
        count.fetch_add(1, Ordering::SeqCst);
        Accepted(count)
    }
}

impl Drop for Accepted {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

/// When a request must be finished by; `budget` is for the error message.
#[derive(Debug, Clone, Copy)]
pub struct Deadline {
    pub at: Instant,
    pub budget: Duration,
}

impl Deadline {
    pub fn after(budget: Duration) -> Deadline {
        Deadline {
            // A budget too large to add (a client sending "99999999H") is no deadline at all.
            at: Instant::now()
                .checked_add(budget)
                .unwrap_or_else(|| Instant::now() + Duration::from_secs(100 * 365 * 24 * 3600)),
            budget,
        }
    }
}

/// What a job reports next.
pub enum Progress {
    Stage(StageUpdate),
    /// A window of a timeline is final (only for requests of more than one window).
    Window(WindowUpdate),
    Done(GenerateResult),
}

fn failed(message: &str) -> ApiError {
    ApiError::internal(format!("generation failed: {message}"))
}

/// Why a job's channel closed without its result: its deadline passed (the engine
/// noticed first), or a shutdown ran out of drain time.
fn dropped(engine: &EngineHandle, deadline: Deadline) -> ApiError {
    if Instant::now() >= deadline.at {
        ApiError::DeadlineExceeded {
            after: deadline.budget,
        }
    } else if engine.is_shutting_down() {
        ApiError::ShuttingDown
    } else {
        ApiError::internal("the engine stopped before the job finished")
    }
}

/// Validates `body` against the engine's bundle and queues it.
/// `accepted` ends up in the returned job, which holds it until the request is
/// answered or dropped.
pub async fn submit(
    engine: &EngineHandle,
    body: GenerateBody,
    max_request_frames: usize,
    deadline: Deadline,
    accepted: Accepted,
) -> Result<Submitted, ApiError> {
    let bundle = engine.bundle().clone();
    // Tokenizing a text near the body limit takes real CPU time: keep it off
    // the async workers.
    let validated = tokio::task::spawn_blocking(move || {
        validate::validate(
            body,
            &Limits {
                max_request_frames,
                ..Limits::of(&bundle)
            },
            validate::bundle_tokenizer(&bundle),
        )
    })
    .await
    .map_err(|e| ApiError::internal(format!("validation task failed: {e}")))??;

    start(engine, validated, deadline, Some(accepted))
}

/// Queues a validated request: one engine job when it fits one window, else its first
/// window's jobs (the later windows follow from [`Submitted::next`]).
pub fn start(
    engine: &EngineHandle,
    validated: Validated,
    deadline: Deadline,
    accepted: Option<Accepted>,
) -> Result<Submitted, ApiError> {
    let Validated {
        request,
        segments,
        windows,
        formats,
    } = validated;
    let frames = request.frames;
    let windows: Arc<[Window]> = windows.into();
    let options = SubmitOptions {
        // the engine drops the job itself once the deadline has passed
        deadline: Some(deadline.at.into_std()),
        ..SubmitOptions::default()
    };
    let hidden = if windows.len() == 1 && request.self_check {
        selfcheck::hidden_requests(&request)
    } else {
        Vec::new()
    };
    let run = if !hidden.is_empty() {
        let (frames, requests): (Vec<usize>, Vec<GenerateRequest>) = hidden.into_iter().unzip();
        let receivers = engine.submit_all(requests, options).map_err(submit_error)?;
        METRICS.windows.inc();
        Run::Check(Box::new(CheckRun {
            request,
            frames,
            hidden: HiddenJobs::new(receivers),
            started: std::time::Instant::now(),
            _hold: engine.hold(),
        }))
    } else if windows.len() == 1 {
        let events = engine
            .submit_with_options(request, options)
            .map_err(submit_error)?;
        METRICS.windows.inc();
        Run::Single(events, None)
    } else {
        let samples = request.samples;
        let mut run = TimelineRun {
            request,
            segments,
            windows: Arc::clone(&windows),
            current: 0,
            jobs: StreamMap::new(),
            results: vec![None; samples],
            check: None,
            assembly: vec![timeline::Assembly::default(); samples],
            ready: VecDeque::new(),
            timings: Timings::default(),
            started: std::time::Instant::now(),
            _hold: engine.hold(),
        };
        run.submit_window(engine, options)?;
        Run::Timeline(Box::new(run))
    };
    Ok(Submitted {
        run,
        formats,
        frames,
        fps: engine.bundle().manifest.motion.fps,
        windows,
        deadline,
        engine: engine.clone(),
        _accepted: accepted,
    })
}

fn submit_error(e: SubmitError) -> ApiError {
    match e {
        SubmitError::QueueFull => ApiError::Overloaded,
        SubmitError::ShuttingDown => ApiError::ShuttingDown,
        // The engine's own guard; validation should have caught it first.
        SubmitError::Invalid(message) => ApiError::Invalid {
            field: None,
            message,
        },
    }
}

impl TimelineRun {
    /// Queues the current window's jobs, one per sample, all or none; with the
    /// self-check and enough keyframes in the window (`selfcheck::hidden_window_requests`)
    /// its hidden jobs instead, every sample's, and the window's jobs wait for them
    /// ([`TimelineRun::check_done`]). The first window is admitted like any request (a
    /// full queue is a 429); the later ones belong to a request already admitted, so
    /// they skip the queue's capacity.
    fn submit_window(
        &mut self,
        engine: &EngineHandle,
        options: SubmitOptions,
    ) -> Result<(), ApiError> {
        let w = self.current;
        let requests: Vec<GenerateRequest> = (0..self.request.samples)
            .map(|s| {
                timeline::window_request(
                    &self.request,
                    &self.segments,
                    &self.windows,
                    w,
                    s,
                    &self.assembly[s].joints,
                )
            })
            .collect();
        let options = SubmitOptions {
            continuation: w > 0,
            ..options
        };
        let context = self.windows[w].context;
        let (frames, jobs): (Vec<(usize, usize)>, Vec<GenerateRequest>) = if self.request.self_check
        {
            requests
                .iter()
                .enumerate()
                .flat_map(|(s, r)| {
                    selfcheck::hidden_window_requests(r, context)
                        .into_iter()
                        .map(move |(f, h)| ((s, f), h))
                })
                .unzip()
        } else {
            Default::default()
        };
        METRICS.windows.inc();
        if frames.is_empty() {
            return self.queue_window(engine, requests, options);
        }
        let receivers = engine.submit_all(jobs, options).map_err(submit_error)?;
        self.check = Some(WindowCheck {
            frames,
            hidden: HiddenJobs::new(receivers),
            requests,
        });
        Ok(())
    }

    /// Queues the window's jobs of `requests`, one per sample.
    fn queue_window(
        &mut self,
        engine: &EngineHandle,
        requests: Vec<GenerateRequest>,
        options: SubmitOptions,
    ) -> Result<(), ApiError> {
        let receivers = engine.submit_all(requests, options).map_err(submit_error)?;
        for (s, rx) in receivers.into_iter().enumerate() {
            self.jobs.insert(s, ReceiverStream::new(rx));
        }
        self.results.iter_mut().for_each(|r| *r = None);
        Ok(())
    }

    /// With a window's self-check in flight: waits for its hidden jobs, then queues the
    /// window's jobs, each sample's with the trust its own hidden jobs gave.
    async fn check_done(
        &mut self,
        engine: &EngineHandle,
        deadline: Deadline,
    ) -> Result<(), ApiError> {
        let Some(mut check) = self.check.take() else {
            return Ok(());
        };
        check.hidden.finish(engine, deadline).await?;
        let requests = check
            .requests
            .into_iter()
            .enumerate()
            .map(|(s, request)| {
                // a window job has one sample: sample 0 of each of its hidden jobs
                let hidden: Vec<(usize, &GenerateResult)> = check
                    .frames
                    .iter()
                    .zip(&check.hidden.results)
                    .filter(|((sample, _), _)| *sample == s)
                    .filter_map(|(&(_, f), r)| Some((f, r.as_ref()?)))
                    .collect();
                let trust = trust_from(&request.keyframes, &hidden, 0);
                GenerateRequest {
                    trust: vec![trust],
                    ..request
                }
            })
            .collect();
        let options = SubmitOptions {
            deadline: Some(deadline.at.into_std()),
            continuation: true,
            ..SubmitOptions::default()
        };
        self.queue_window(engine, requests, options)
    }

    /// Adds the finished window to each sample's motion and makes its events; queues
    /// the next window, or makes the final result after the last.
    fn window_done(&mut self, engine: &EngineHandle, deadline: Deadline) -> Result<(), ApiError> {
        let win = self.windows[self.current];
        let windows = self.windows.len();
        let results: Vec<GenerateResult> =
            self.results.iter_mut().filter_map(Option::take).collect();
        timeline::add_timings(&mut self.timings, &results);
        let model_id = results
            .first()
            .map(|r| r.model_id.clone())
            .unwrap_or_default();
        for (s, mut result) in results.into_iter().enumerate() {
            let part = result.samples.remove(0);
            self.assembly[s].append(&win, part);
            self.ready.push_back(Progress::Window(WindowUpdate {
                sample: s,
                window: self.current + 1,
                windows,
                frames: (win.first_new()..win.end()).collect(),
                joints: self.assembly[s].joints[win.first_new()..].to_vec(),
            }));
        }
        if self.current + 1 < windows {
            self.current += 1;
            let options = SubmitOptions {
                deadline: Some(deadline.at.into_std()),
                ..SubmitOptions::default()
            };
            return self.submit_window(engine, options);
        }
        let mut timings = std::mem::take(&mut self.timings);
        timings.total_ms = self.started.elapsed().as_secs_f64() * 1000.0;
        let samples = std::mem::take(&mut self.assembly)
            .into_iter()
            .map(|a| a.finish(&self.request.keyframes))
            .collect();
        self.ready.push_back(Progress::Done(GenerateResult {
            samples,
            seed: self.request.seed,
            model_id,
            timings,
        }));
        Ok(())
    }
}

/// Waits for every hidden job of the self-check (their stage events are not the
/// request's), then queues the request's own job with the trust they gave.
async fn check_done(
    engine: &EngineHandle,
    deadline: Deadline,
    check: &mut CheckRun,
) -> Result<mpsc::Receiver<JobEvent>, ApiError> {
    check.hidden.finish(engine, deadline).await?;
    let trust = check.trust();
    let request = GenerateRequest {
        trust,
        ..check.request.clone()
    };
    let options = SubmitOptions {
        deadline: Some(deadline.at.into_std()),
        // part of a request already admitted: not refused halfway
        continuation: true,
        ..SubmitOptions::default()
    };
    engine
        .submit_with_options(request, options)
        .map_err(submit_error)
}

impl Submitted {
    /// The request's next event. Dropping `self` instead cancels its jobs.
    pub async fn next(&mut self) -> Result<Progress, ApiError> {
        let at = self.deadline.at;
        if let Run::Check(check) = &mut self.run {
            let started = check.started;
            let events = check_done(&self.engine, self.deadline, check.as_mut()).await?;
            self.run = Run::Single(events, Some(started));
        }
        let run = match &mut self.run {
            Run::Single(events, started) => {
                return match tokio::time::timeout_at(at, events.recv()).await {
                    Err(_) => Err(self.expired()),
                    Ok(Some(JobEvent::Stage(update))) => Ok(Progress::Stage(update)),
                    Ok(Some(JobEvent::Done(mut result))) => {
                        if let Some(t0) = started {
                            result.timings.total_ms = t0.elapsed().as_secs_f64() * 1000.0;
                        }
                        Ok(Progress::Done(result))
                    }
                    Ok(Some(JobEvent::Failed(message))) => Err(failed(&message)),
                    Ok(None) => Err(self.dropped()),
                };
            }
            Run::Check(_) => unreachable!("replaced by its request's job above"),
            Run::Timeline(run) => run,
        };
        loop {
            if let Some(progress) = run.ready.pop_front() {
                return Ok(progress);
            }
            if run.check.is_some() {
                run.check_done(&self.engine, self.deadline).await?;
                continue;
            }
            if run.results.iter().all(Option::is_some) {
                run.window_done(&self.engine, self.deadline)?;
                continue;
            }
            let event = tokio::time::timeout_at(at, run.jobs.next()).await.ok();
            let (sample, event) = match event {
                None => {
                    return Err(ApiError::DeadlineExceeded {
                        after: self.deadline.budget,
                    })
                }
                // every job's channel closed before its result: the engine dropped one
                Some(None) => return Err(dropped(&self.engine, self.deadline)),
                Some(Some(pair)) => pair,
            };
            match event {
                JobEvent::Stage(update) => {
                    let win = run.windows[run.current];
                    return Ok(Progress::Stage(StageUpdate {
                        sample,
                        window: run.current + 1,
                        windows: run.windows.len(),
                        frames: update.frames.iter().map(|f| f + win.start).collect(),
                        ..update
                    }));
                }
                JobEvent::Done(result) => run.results[sample] = Some(result),
                JobEvent::Failed(message) => return Err(failed(&message)),
            }
        }
    }

    fn expired(&self) -> ApiError {
        ApiError::DeadlineExceeded {
            after: self.deadline.budget,
        }
    }

    fn dropped(&self) -> ApiError {
        dropped(&self.engine, self.deadline)
    }

    /// Waits for the final result, skipping the stage updates.
    pub async fn finish(&mut self) -> Result<GenerateResult, ApiError> {
        loop {
            if let Progress::Done(result) = self.next().await? {
                return Ok(result);
            }
        }
    }
}
