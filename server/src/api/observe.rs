//! Per-request observability: the in-flight gauge, the request counter by
//! outcome, the duration histogram, and a tracing span with the request's
//! shape. One `RequestObserver` lives exactly as long as its request, so a
//! request whose client went away (the observer dropped without an outcome)
//! is counted as `cancelled`.

use super::error::ApiError;
use super::validate::GenerateBody;
use crate::metrics::METRICS;
use std::time::Instant;
use tracing::field::Empty;
use tracing::Span;

pub struct RequestObserver {
    protocol: &'static str,
    started: Instant,
    span: Span,
    outcome: Option<&'static str>,
}

impl RequestObserver {
    pub fn start(protocol: &'static str, request_id: &str) -> RequestObserver {
        METRICS.in_flight.inc();
        let span = tracing::info_span!(
            "generate",
            protocol,
            request_id,
            text_len = Empty,
            frames = Empty,
            segments = Empty,
            keyframes = Empty,
            samples = Empty,
            outcome = Empty,
        );
        RequestObserver {
            protocol,
            started: Instant::now(),
            span,
            outcome: None,
        }
    }

    pub fn span(&self) -> &Span {
        &self.span
    }

    /// Records the shape of a parsed request on the span.
    pub fn describe(&self, body: &GenerateBody) {
        let texts = body.text.iter().map(String::as_str);
        let segments = body.timeline.iter().flatten().map(|s| s.text.as_str());
        let text_len: usize = texts.chain(segments).map(|t| t.chars().count()).sum();
        self.span.record("text_len", text_len);
        let segment_frames = body.timeline.iter().flatten().map(|s| s.frames).sum();
        self.span
            .record("frames", body.frames.unwrap_or(segment_frames));
        self.span
            .record("segments", body.timeline.as_ref().map_or(1, Vec::len));
        self.span
            .record("keyframes", body.keyframes.as_ref().map_or(0, Vec::len));
        self.span.record("samples", body.samples.unwrap_or(1));
    }

    pub fn succeed(&mut self) {
        self.outcome = Some("ok");
    }

    pub fn fail(&mut self, err: &ApiError) {
        self.outcome = Some(err.outcome());
        match err {
            ApiError::Internal { .. } => {
                tracing::error!(parent: &self.span, kind = err.kind(), "request failed: {err}")
            }
            _ => {
                tracing::info!(parent: &self.span, kind = err.kind(), field = err.field(), "request refused: {err}")
            }
        }
    }
}

impl Drop for RequestObserver {
    fn drop(&mut self) {
        METRICS.in_flight.dec();
        let outcome = self.outcome.unwrap_or("cancelled");
        let seconds = self.started.elapsed().as_secs_f64();
        METRICS
            .requests
            .with_label_values(&[self.protocol, outcome])
            .inc();
        METRICS
            .request_seconds
            .with_label_values(&[self.protocol])
            .observe(seconds);
        self.span.record("outcome", outcome);
        tracing::info!(parent: &self.span, outcome, ms = seconds * 1e3, "request finished");
    }
}

/// The client's request id when it is a sane header value, else a new one.
pub fn request_id(given: Option<&str>) -> String {
    match given {
        Some(id)
            if !id.is_empty() && id.len() <= 128 && id.bytes().all(|b| b.is_ascii_graphic()) =>
        {
            id.to_owned()
        }
        _ => format!("{:016x}", super::validate::random_seed()),
    }
}
