//! Prometheus metrics, one registry for the process. The engine records the
//! inner timings; the front ends record requests by outcome.

use prometheus::{
    exponential_buckets, Encoder, Gauge, Histogram, HistogramOpts, HistogramVec, IntCounter,
    IntCounterVec, IntGauge, Opts, Registry, TextEncoder,
};
use std::sync::LazyLock;

pub struct Metrics {
    pub registry: Registry,
    /// labels: protocol (http, grpc), outcome (ok, invalid, overloaded, timeout, cancelled,
    /// unavailable, error)
    pub requests: IntCounterVec,
    /// labels: protocol
    pub request_seconds: HistogramVec,
    pub queue_seconds: Histogram,
    pub text_encode_seconds: Histogram,
    /// One FSD (frame-aware semantics decoder) call, run at the start of each stage.
    pub fsd_seconds: Histogram,
    /// labels: stage (1-based)
    pub stage_seconds: HistogramVec,
    pub step_seconds: Histogram,
    /// Jobs sent per denoiser call.
    pub batch_size: Histogram,
    pub in_flight: IntGauge,
    pub queue_depth: IntGauge,
    /// Jobs dropped because the client went away (disconnect, dropped stream).
    pub cancelled: IntCounter,
    /// Jobs dropped by the engine because their request's deadline passed.
    pub expired: IntCounter,
    /// Jobs admitted to an engine and not yet finished (running, not queued).
    pub engine_jobs: IntGauge,
    /// 1 while the server takes generation requests (engine up, warmed, not draining).
    pub ready: IntGauge,
    /// labels: protocol. Requests refused for a missing or wrong API key.
    pub unauthorized: IntCounterVec,
    /// Wall time of the start-up warmup generation.
    pub warmup_seconds: Gauge,
    /// Windows queued: one per request that fits the model, one per window of a longer
    /// motion (what a request costs the engine, in requests of one window).
    pub windows: IntCounter,
    /// The self-check's trust of each checked sample (`crate::selfcheck`): how often the
    /// traffic is motion the model knows (near 1) or not (near 0).
    pub self_check_trust: Histogram,
}

fn seconds_buckets() -> Vec<f64> {
    exponential_buckets(0.0005, 2.0, 18).expect("valid buckets")
}

impl Metrics {
    fn new() -> Metrics {
        let registry = Registry::new();
        let requests = IntCounterVec::new(
            Opts::new(
                "pmg_requests_total",
                "Generation requests by protocol and outcome",
            ),
            &["protocol", "outcome"],
        )
        .expect("metric");
        let request_seconds = HistogramVec::new(
            HistogramOpts::new("pmg_request_duration_seconds", "Whole request duration")
                .buckets(seconds_buckets()),
            &["protocol"],
        )
        .expect("metric");
        let queue_seconds = Histogram::with_opts(
            HistogramOpts::new(
                "pmg_queue_duration_seconds",
                "Time a job waited before its first step",
            )
            .buckets(seconds_buckets()),
        )
        .expect("metric");
        let text_encode_seconds = Histogram::with_opts(
            HistogramOpts::new(
                "pmg_text_encode_duration_seconds",
                "Text encoder call duration",
            )
            .buckets(seconds_buckets()),
        )
        .expect("metric");
        let fsd_seconds = Histogram::with_opts(
            HistogramOpts::new(
                "pmg_fsd_duration_seconds",
                "FSD (frame-aware semantics decoder) call duration, one per stage start (one batch), \
                 with the stage graphs' prepare call",
            )
            .buckets(seconds_buckets()),
        )
        .expect("metric");
        let stage_seconds = HistogramVec::new(
            HistogramOpts::new(
                "pmg_stage_duration_seconds",
                "Duration of one stage of one job",
            )
            .buckets(seconds_buckets()),
            &["stage"],
        )
        .expect("metric");
        let step_seconds = Histogram::with_opts(
            HistogramOpts::new(
                "pmg_step_duration_seconds",
                "Duration of one denoiser step (one batch)",
            )
            .buckets(seconds_buckets()),
        )
        .expect("metric");
        let batch_size = Histogram::with_opts(
            HistogramOpts::new("pmg_batch_size", "Jobs per denoiser call")
                .buckets(vec![1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0]),
        )
        .expect("metric");
        let in_flight =
            IntGauge::new("pmg_in_flight_requests", "Requests being served").expect("metric");
        let queue_depth =
            IntGauge::new("pmg_queue_depth", "Jobs waiting in the engine queue").expect("metric");
        let cancelled = IntCounter::new(
            "pmg_cancelled_jobs_total",
            "Jobs dropped because the client went away",
        )
        .expect("metric");
        let expired = IntCounter::new(
            "pmg_expired_jobs_total",
            "Jobs dropped by the engine because their deadline passed",
        )
        .expect("metric");
        let engine_jobs = IntGauge::new(
            "pmg_engine_jobs",
            "Jobs admitted to the engine and not yet finished",
        )
        .expect("metric");
        let ready = IntGauge::new(
            "pmg_ready",
            "1 while the server is ready for generation requests",
        )
        .expect("metric");
        let unauthorized = IntCounterVec::new(
            Opts::new(
                "pmg_unauthorized_requests_total",
                "Requests refused for a missing or wrong API key",
            ),
            &["protocol"],
        )
        .expect("metric");
        let warmup_seconds = Gauge::new(
            "pmg_warmup_seconds",
            "Duration of the start-up warmup generation",
        )
        .expect("metric");
        let windows = IntCounter::new(
            "pmg_windows_total",
            "Windows queued (one per request of one window, one per window of a longer motion)",
        )
        .expect("metric");
        let self_check_trust = Histogram::with_opts(
            HistogramOpts::new(
                "pmg_self_check_trust",
                "The self-check's trust in the model's motion, per checked sample (0 to 1)",
            )
            .buckets(vec![0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.99]),
        )
        .expect("metric");
        for c in [
            Box::new(requests.clone()) as Box<dyn prometheus::core::Collector>,
            Box::new(windows.clone()),
            Box::new(request_seconds.clone()),
            Box::new(queue_seconds.clone()),
            Box::new(text_encode_seconds.clone()),
            Box::new(fsd_seconds.clone()),
            Box::new(stage_seconds.clone()),
            Box::new(step_seconds.clone()),
            Box::new(batch_size.clone()),
            Box::new(in_flight.clone()),
            Box::new(queue_depth.clone()),
            Box::new(cancelled.clone()),
            Box::new(expired.clone()),
            Box::new(engine_jobs.clone()),
            Box::new(ready.clone()),
            Box::new(unauthorized.clone()),
            Box::new(warmup_seconds.clone()),
            Box::new(self_check_trust.clone()),
        ] {
            registry.register(c).expect("unique metric names");
        }
        Metrics {
            registry,
            requests,
            request_seconds,
            queue_seconds,
            text_encode_seconds,
            fsd_seconds,
            stage_seconds,
            step_seconds,
            batch_size,
            in_flight,
            queue_depth,
            cancelled,
            expired,
            engine_jobs,
            ready,
            unauthorized,
            warmup_seconds,
            windows,
            self_check_trust,
        }
    }

    /// The Prometheus text exposition of every metric.
    pub fn render(&self) -> String {
        let mut out = Vec::new();
        TextEncoder::new()
            .encode(&self.registry.gather(), &mut out)
            .expect("text encoding of metrics");
        String::from_utf8(out).expect("prometheus text is UTF-8")
    }
}

/// The process-wide metrics.
pub static METRICS: LazyLock<Metrics> = LazyLock::new(Metrics::new);
