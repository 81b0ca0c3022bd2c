//! The transport-independent request path: validate and tokenize, queue the
//! job on the engine, then read its events until `Done`, a failure, or the
//! deadline. HTTP, gRPC and the CLI all go through here.

use super::error::ApiError;
use super::validate::{self, Formats, GenerateBody, Limits};
use crate::engine::{EngineHandle, SubmitError, SubmitOptions};
use crate::request::{GenerateResult, JobEvent, StageUpdate};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::mpsc;
use tokio::time::Instant;

/// A queued job and what its response needs besides the engine's result.
pub struct Submitted {
    pub events: mpsc::Receiver<JobEvent>,
    pub formats: Formats,
    pub frames: usize,
    pub fps: f64,
    pub deadline: Deadline,
    engine: EngineHandle,
    _accepted: Accepted,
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
    Done(GenerateResult),
}

/// Validates `body` against the engine's bundle and queues it.
/// `accepted` ends up in the returned job, which holds it until the request is
/// answered or dropped.
pub async fn submit(
    engine: &EngineHandle,
    body: GenerateBody,
    deadline: Deadline,
    accepted: Accepted,
) -> Result<Submitted, ApiError> {
    let bundle = engine.bundle().clone();
    // Tokenizing a text near the body limit takes real CPU time: keep it off
    // the async workers.
    let validated = tokio::task::spawn_blocking(move || {
        validate::validate(
            body,
            &Limits::of(&bundle),
            validate::bundle_tokenizer(&bundle),
        )
    })
    .await
    .map_err(|e| ApiError::internal(format!("validation task failed: {e}")))??;

    let formats = validated.formats;
    let frames = validated.request.frames;
    let options = SubmitOptions {
        noise: None,
        // the engine drops the job itself once the deadline has passed
        deadline: Some(deadline.at.into_std()),
    };
    let events = engine
        .submit_with_options(validated.request, options)
        .map_err(|e| match e {
            SubmitError::QueueFull => ApiError::Overloaded,
            SubmitError::ShuttingDown => ApiError::ShuttingDown,
            // The engine's own guard; validation should have caught it first.
            SubmitError::Invalid(message) => ApiError::Invalid {
                field: None,
                message,
            },
        })?;
    Ok(Submitted {
        events,
        formats,
        frames,
        fps: engine.bundle().manifest.motion.fps,
        deadline,
        engine: engine.clone(),
        _accepted: accepted,
    })
}

impl Submitted {
    /// The job's next event. Dropping `self` instead cancels the job.
    pub async fn next(&mut self) -> Result<Progress, ApiError> {
        match tokio::time::timeout_at(self.deadline.at, self.events.recv()).await {
            Err(_) => Err(ApiError::DeadlineExceeded {
                after: self.deadline.budget,
            }),
            Ok(Some(JobEvent::Stage(update))) => Ok(Progress::Stage(update)),
            Ok(Some(JobEvent::Done(result))) => Ok(Progress::Done(result)),
            Ok(Some(JobEvent::Failed(message))) => {
                Err(ApiError::internal(format!("generation failed: {message}")))
            }
            // The engine dropped the job: its deadline passed (the engine noticed
            // first), or a shutdown ran out of drain time.
            Ok(None) if Instant::now() >= self.deadline.at => Err(ApiError::DeadlineExceeded {
                after: self.deadline.budget,
            }),
            Ok(None) if self.engine.is_shutting_down() => Err(ApiError::ShuttingDown),
            Ok(None) => Err(ApiError::internal(
                "the engine stopped before the job finished",
            )),
        }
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
