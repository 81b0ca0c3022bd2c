//! Serving under load, in-process on the tiny bundle: a client that goes away
//! (plain HTTP, SSE, a gRPC stream, a unary gRPC call) has its engine job
//! dropped and counted; deadlines drop the engine job too; a full queue is
//! RESOURCE_EXHAUSTED over gRPC; the API key (HTTP 401 with WWW-Authenticate,
//! gRPC UNAUTHENTICATED; health, readiness, metrics and the OpenAPI document
//! open); CORS off by default and per origin when configured; the gRPC
//! message size limit.

mod common;

use common::{eventually, http, long_grpc_request, long_request, Running};
use pmg_server::api::auth::ApiKey;
use pmg_server::api::ApiConfig;
use pmg_server::engine::{EngineConfig, EngineStats};
use pmg_server::metrics::METRICS;
use reqwest::StatusCode;
use serde_json::{json, Value};
use std::time::Duration;
use tokio_stream::StreamExt;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;
use tonic_health::pb::HealthCheckRequest;

async fn ready(config: ApiConfig) -> Running {
    common::start_ready(config, EngineConfig::default()).await
}

/// Waits for the job to be running in the engine.
async fn job_running(r: &Running) {
    let engine = r.engine.clone();
    eventually(20, "the job is admitted", move || {
        engine.running_jobs() == 1
    })
    .await;
}

/// The engine's stats once `cond` holds for them (within 10 s).
async fn stats_once(r: &Running, what: &str, cond: impl Fn(&EngineStats) -> bool) -> EngineStats {
    eventually(10, what, || cond(&r.engine.stats())).await;
    r.engine.stats()
}

/// After the client left: the engine dropped the job as cancelled.
async fn dropped_as_cancelled(r: &Running, global_before: u64) {
    let stats = stats_once(r, "the engine has no job left", |s| {
        s.running == 0 && s.queued == 0
    })
    .await;
    assert_eq!(
        (stats.cancelled, stats.finished, stats.expired),
        (1, 0, 0),
        "{stats:?}"
    );
    assert!(METRICS.cancelled.get() > global_before);
    let text = common::metrics_text(&r.addrs).await;
    assert!(text.contains("pmg_cancelled_jobs_total"));
    assert!(text.contains("\npmg_engine_jobs "), "the gauge is exported");
}

/// The tests below: on a fresh server a client starts a long job and goes
/// away (`leave`, which returns once it has gone and hands back what it
/// keeps); then the engine must have dropped the job as cancelled.
async fn leaving_cancels<T>(leave: impl AsyncFnOnce(&Running) -> T) -> (Running, T) {
    let r = ready(ApiConfig::default()).await;
    let before = METRICS.cancelled.get();
    let kept = leave(&r).await;
    dropped_as_cancelled(&r, before).await;
    (r, kept)
}

#[tokio::test(flavor = "multi_thread")]
async fn a_plain_http_client_that_disconnects_cancels_its_job() {
    let (r, ()) = leaving_cancels(async |r: &Running| {
        let stream = common::raw_post(r.addrs.http, &long_request(), "application/json").await;
        job_running(r).await;
        drop(stream);
    })
    .await;
    r.server.stop(Duration::from_secs(10)).await.unwrap();
}

#[tokio::test(flavor = "multi_thread")]
async fn an_sse_client_that_disconnects_cancels_its_job() {
    let (r, ()) = leaving_cancels(async |r: &Running| {
        let mut stream = common::raw_post(r.addrs.http, &long_request(), "text/event-stream").await;
        common::read_until(&mut stream, "event: stage", 30).await;
        drop(stream);
    })
    .await;
    r.server.stop(Duration::from_secs(10)).await.unwrap();
}

#[tokio::test(flavor = "multi_thread")]
async fn a_dropped_grpc_stream_cancels_its_job() {
    let (r, mut client) = leaving_cancels(async |r: &Running| {
        let mut client = common::grpc_client(r.addrs.grpc).await;
        let mut stream = client
            .generate_stream(long_grpc_request())
            .await
            .expect("GenerateStream")
            .into_inner();
        stream
            .next()
            .await
            .expect("a first message")
            .expect("a stage update");
        drop(stream);
        client
    })
    .await;
    // the connection is still fine
    client
        .generate(common::grpc_request(20))
        .await
        .expect("Generate");
    r.server.stop(Duration::from_secs(10)).await.unwrap();
}

#[tokio::test(flavor = "multi_thread")]
async fn an_abandoned_unary_grpc_call_cancels_its_job() {
    let (r, ()) = leaving_cancels(async |r: &Running| {
        let mut client = common::grpc_client(r.addrs.grpc).await;
        let call = tokio::spawn(async move { client.generate(long_grpc_request()).await });
        job_running(r).await;
        call.abort();
    })
    .await;
    r.server.stop(Duration::from_secs(10)).await.unwrap();
}

#[tokio::test(flavor = "multi_thread")]
async fn a_deadline_drops_the_engine_job_http_and_grpc() {
    let r = ready(ApiConfig {
        request_timeout: Duration::from_millis(400),
        ..ApiConfig::default()
    })
    .await;
    let expired = METRICS.expired.get();
    let (status, _, body) = common::generate(&r.addrs, &long_request()).await;
    assert_eq!(status, StatusCode::GATEWAY_TIMEOUT, "{body}");
    assert_eq!(body["type"], "deadline_exceeded");
    stats_once(&r, "the expired job left the engine", |s| {
        s.running == 0 && s.expired == 1
    })
    .await;

    let mut client = common::grpc_client(r.addrs.grpc).await;
    let mut call = tonic::Request::new(long_grpc_request());
    call.set_timeout(Duration::from_millis(300));
    let err = client.generate(call).await.unwrap_err();
    assert_eq!(err.code(), tonic::Code::DeadlineExceeded, "{err:?}");
    let stats = stats_once(&r, "the expired job left the engine", |s| {
        s.running == 0 && s.expired == 2
    })
    .await;
    assert_eq!((stats.finished, stats.cancelled), (0, 0), "{stats:?}");
    assert!(METRICS.expired.get() >= expired + 2);
    r.server.stop(Duration::from_secs(10)).await.unwrap();
}

#[tokio::test(flavor = "multi_thread")]
async fn a_full_queue_is_resource_exhausted_over_grpc() {
    let r = common::start_ready(ApiConfig::default(), common::engine_config(1, 1)).await;
    // one running, one waiting: the queue is full
    let running = common::raw_post(r.addrs.http, &long_request(), "application/json").await;
    job_running(&r).await;
    let waiting = common::raw_post(r.addrs.http, &long_request(), "application/json").await;
    let engine = r.engine.clone();
    eventually(10, "the second job waits", move || {
        engine.queue_depth() == 1
    })
    .await;

    let mut client = common::grpc_client(r.addrs.grpc).await;
    let err = client.generate(common::grpc_request(20)).await.unwrap_err();
    assert_eq!(err.code(), tonic::Code::ResourceExhausted, "{err:?}");
    assert_eq!(err.metadata().get("retry-after").unwrap(), "1");
    assert_eq!(err.metadata().get("pmg-error-type").unwrap(), "overloaded");
    let (status, headers, body) = common::generate(&r.addrs, &common::request(20)).await;
    assert_eq!(status, StatusCode::TOO_MANY_REQUESTS, "{body}");
    assert_eq!(headers["retry-after"], "1");

    drop((running, waiting));
    let stats = stats_once(&r, "both jobs dropped", |s| s.running == 0 && s.queued == 0).await;
    assert_eq!(stats.cancelled, 2);
    r.server.stop(Duration::from_secs(10)).await.unwrap();
}

const KEY: &str = "pmg-test-key-7f3a";

async fn with_key() -> Running {
    ready(ApiConfig {
        api_key: Some(ApiKey::new(KEY).unwrap()),
        ..ApiConfig::default()
    })
    .await
}

#[tokio::test(flavor = "multi_thread")]
async fn the_api_key_guards_v1_over_http() {
    let r = with_key().await;
    let url = |path: &str| r.addrs.url(path);
    let refused_before = common::metric(
        &common::metrics_text(&r.addrs).await,
        "pmg_unauthorized_requests_total",
        &[("protocol", "http")],
    );
    for auth in [
        None,
        Some("Bearer wrong-key".to_string()),
        Some(format!("Basic {KEY}")),
        Some(format!("Bearer {}", KEY.to_uppercase())),
        Some(KEY.to_string()),
    ] {
        for request in [
            http().get(url("/v1/model")),
            http().post(url("/v1/generate")).json(&common::request(20)),
        ] {
            let request = match &auth {
                Some(value) => request.header("authorization", value),
                None => request,
            };
            let response = request.send().await.unwrap();
            assert_eq!(response.status(), StatusCode::UNAUTHORIZED, "{auth:?}");
            let challenge = response.headers()["www-authenticate"].to_str().unwrap();
            assert!(challenge.starts_with("Bearer"), "{challenge}");
            let body: Value = response.json().await.unwrap();
            assert_eq!(body["type"], "unauthorized", "{body}");
            assert_eq!(body["field"], Value::Null);
            assert!(body["error"].as_str().unwrap().contains("Bearer") || auth.is_some());
        }
    }
    let refused_after = common::metric(
        &common::metrics_text(&r.addrs).await,
        "pmg_unauthorized_requests_total",
        &[("protocol", "http")],
    );
    assert!(refused_after >= refused_before + 10.0);

    // the right key, in either case of the scheme name
    for scheme in ["Bearer", "bearer"] {
        let response = http()
            .get(url("/v1/model"))
            .header("authorization", format!("{scheme} {KEY}"))
            .send()
            .await
            .unwrap();
        assert_eq!(response.status(), StatusCode::OK);
        let info: Value = response.json().await.unwrap();
        assert_eq!(info["limits"]["api_key_required"], true);
    }
    let response = http()
        .post(url("/v1/generate"))
        .bearer_auth(KEY)
        .json(&common::request(20))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), StatusCode::OK);

    // probes, metrics and the document stay open
    for path in ["/healthz", "/readyz", "/metrics", "/openapi.json"] {
        let response = http().get(url(path)).send().await.unwrap();
        assert_eq!(response.status(), StatusCode::OK, "{path}");
    }
    let doc = common::get_json(url("/openapi.json")).await;
    assert_eq!(
        doc["components"]["securitySchemes"]["bearer"]["scheme"],
        "bearer"
    );
    assert!(doc["paths"]["/v1/generate"]["post"]["responses"]["401"].is_object());
    assert!(doc["paths"]["/healthz"]["get"].get("security").is_none());
    r.server.stop(Duration::from_secs(10)).await.unwrap();
}

#[tokio::test(flavor = "multi_thread")]
async fn the_api_key_guards_the_grpc_service() {
    let r = with_key().await;
    let mut client = common::grpc_client(r.addrs.grpc).await;
    for auth in [None, Some("Bearer nope".to_string()), Some(KEY.to_string())] {
        let mut call = tonic::Request::new(common::grpc_request(20));
        if let Some(value) = &auth {
            call.metadata_mut()
                .insert("authorization", value.parse().unwrap());
        }
        let err = client.generate(call).await.unwrap_err();
        assert_eq!(
            err.code(),
            tonic::Code::Unauthenticated,
            "{auth:?}: {err:?}"
        );
        assert_eq!(
            err.metadata().get("pmg-error-type").unwrap(),
            "unauthorized"
        );

        let mut call = tonic::Request::new(common::grpc_request(20));
        if let Some(value) = &auth {
            call.metadata_mut()
                .insert("authorization", value.parse().unwrap());
        }
        let err = client.generate_stream(call).await.unwrap_err();
        assert_eq!(err.code(), tonic::Code::Unauthenticated);
    }
    let mut call = tonic::Request::new(common::grpc_request(20));
    call.metadata_mut()
        .insert("authorization", format!("Bearer {KEY}").parse().unwrap());
    let response = client
        .generate(call)
        .await
        .expect("the right key")
        .into_inner();
    assert_eq!(response.frames, 20);
    // health stays open
    let mut health = HealthClient::new(common::grpc_channel(r.addrs.grpc).await);
    let status = health
        .check(HealthCheckRequest {
            service: "pmg.v1.MotionGenerator".into(),
        })
        .await
        .expect("health without a key")
        .into_inner()
        .status;
    assert_eq!(status, ServingStatus::Serving as i32);
    r.server.stop(Duration::from_secs(10)).await.unwrap();
}

/// A CORS preflight from `origin` for a POST with a key.
async fn preflight(url: String, origin: &str) -> reqwest::Response {
    http()
        .request(reqwest::Method::OPTIONS, url)
        .header("origin", origin)
        .header("access-control-request-method", "POST")
        .header(
            "access-control-request-headers",
            "content-type, authorization",
        )
        .send()
        .await
        .unwrap()
}

/// The origin an answer lets read it, if any.
fn allowed_origin(response: &reqwest::Response) -> Option<&reqwest::header::HeaderValue> {
    response.headers().get("access-control-allow-origin")
}

#[tokio::test(flavor = "multi_thread")]
async fn cors_is_off_unless_origins_are_given() {
    let addrs = common::server();
    let response = preflight(addrs.url("/v1/generate"), "https://app.example").await;
    assert!(allowed_origin(&response).is_none());
    let response = http()
        .get(addrs.url("/v1/model"))
        .header("origin", "https://app.example")
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), StatusCode::OK);
    assert!(allowed_origin(&response).is_none());
}

#[tokio::test(flavor = "multi_thread")]
async fn cors_allows_the_configured_origins_only() {
    let r = ready(ApiConfig {
        cors_origins: vec!["https://app.example".into(), "http://localhost:3000".into()],
        api_key: Some(ApiKey::new(KEY).unwrap()),
        ..ApiConfig::default()
    })
    .await;
    for origin in ["https://app.example", "http://localhost:3000"] {
        // a preflight needs no key
        let response = preflight(r.addrs.url("/v1/generate"), origin).await;
        assert!(response.status().is_success(), "{}", response.status());
        let h = response.headers();
        assert_eq!(h["access-control-allow-origin"], origin);
        let methods = h["access-control-allow-methods"].to_str().unwrap();
        assert!(methods.contains("POST"), "{methods}");
        let headers = h["access-control-allow-headers"]
            .to_str()
            .unwrap()
            .to_ascii_lowercase();
        assert!(headers.contains("authorization"), "{headers}");
        // answers (errors included) carry the header, so the page can read them
        let response = http()
            .post(r.addrs.url("/v1/generate"))
            .header("origin", origin)
            .json(&common::request(20))
            .send()
            .await
            .unwrap();
        assert_eq!(response.status(), StatusCode::UNAUTHORIZED);
        assert_eq!(response.headers()["access-control-allow-origin"], origin);
    }
    let response = preflight(r.addrs.url("/v1/generate"), "https://evil.example").await;
    assert!(allowed_origin(&response).is_none());
    r.server.stop(Duration::from_secs(10)).await.unwrap();
}

#[tokio::test(flavor = "multi_thread")]
async fn bad_cors_origins_are_refused_at_start() {
    let bundle = common::load_bundle();
    for bad in ["app.example", "https://app.example/", "https://", "ftp://x"] {
        let config = ApiConfig {
            cors_origins: vec![bad.into()],
            ..ApiConfig::default()
        };
        let local = std::net::SocketAddr::from(([127, 0, 0, 1], 0));
        let err = pmg_server::api::Server::bind(bundle.clone(), local, local, config)
            .await
            .err()
            .unwrap_or_else(|| panic!("{bad:?} accepted"));
        assert!(err.to_string().contains("--cors-origin"), "{err}");
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn request_size_limits_hold_for_grpc_too() {
    let r = ready(ApiConfig {
        body_limit: 4096,
        ..ApiConfig::default()
    })
    .await;
    let mut big = common::grpc_request(20);
    big.text = "a ".repeat(4000);
    let mut client = common::grpc_client(r.addrs.grpc).await;
    let err = client.generate(big.clone()).await.unwrap_err();
    assert_eq!(err.code(), tonic::Code::OutOfRange, "{err:?}");
    let err = client.generate_stream(big).await.unwrap_err();
    assert_eq!(err.code(), tonic::Code::OutOfRange, "{err:?}");
    // a message under the limit is served
    client
        .generate(common::grpc_request(20))
        .await
        .expect("a small message");

    let mut req = common::request(20);
    req["text"] = json!("a ".repeat(4000));
    let (status, _, body) = common::generate(&r.addrs, &req).await;
    assert_eq!(status, StatusCode::PAYLOAD_TOO_LARGE);
    assert_eq!(body["type"], "payload_too_large");
    r.server.stop(Duration::from_secs(10)).await.unwrap();
}
