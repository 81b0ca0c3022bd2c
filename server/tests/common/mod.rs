//! Shared set-up of the server tests: the tiny bundle, the ONNX Runtime
//! library, and in-process servers on 127.0.0.1 port 0.
//!
//! `server()` is one server per test binary, started on its own runtime
//! thread so that it outlives each test's runtime. Tests that need special
//! settings (a tiny queue, a short deadline, a shutdown) start their own with
//! `start_server` on their runtime.
//!
//! A missing bundle or library fails the tests with a message; it never
//! skips them.

#![allow(dead_code)] // each test binary uses a different part of this module

use pmg_server::api::grpc::proto::motion_generator_client::MotionGeneratorClient;
use pmg_server::api::{ApiConfig, Server};
use pmg_server::bundle::{Bundle, LoadOptions};
use pmg_server::engine::{Engine, EngineConfig, EngineHandle};
use serde_json::{json, Value};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};
use tonic::transport::Channel;

pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("server/ has a parent")
        .to_path_buf()
}

/// `ORT_DYLIB_PATH`, else the onnxruntime wheel in `models/.venv`.
pub fn ort_dylib() -> PathBuf {
    if let Some(path) = std::env::var_os("ORT_DYLIB_PATH").filter(|p| !p.is_empty()) {
        let path = PathBuf::from(path);
        assert!(
            path.is_file(),
            "ORT_DYLIB_PATH={} is not a file: point it at libonnxruntime.so from the onnxruntime wheel",
            path.display()
        );
        return path;
    }
    let lib = repo().join("models/.venv/lib");
    let found = std::fs::read_dir(&lib).ok().and_then(|pythons| {
        pythons.flatten().find_map(|py| {
            let capi = py.path().join("site-packages/onnxruntime/capi");
            std::fs::read_dir(capi)
                .ok()?
                .flatten()
                .map(|e| e.path())
                .find(|p| {
                    p.file_name()
                        .and_then(|n| n.to_str())
                        .is_some_and(|n| n.starts_with("libonnxruntime.so"))
                })
        })
    });
    found.unwrap_or_else(|| {
        panic!(
            "ONNX Runtime library not found: set ORT_DYLIB_PATH to libonnxruntime.so (from the \
             onnxruntime wheel); nothing under {}",
            lib.display()
        )
    })
}

pub fn bundle_dir() -> PathBuf {
    let dir = repo().join("models/bundles/tiny");
    assert!(
        dir.join("manifest.json").is_file(),
        "the tiny bundle is missing at {} (build it with the models/ tooling) — the server tests need it",
        dir.display()
    );
    dir
}

pub fn load_bundle() -> Arc<Bundle> {
    load_bundle_at(&bundle_dir())
}

/// The bundle at `dir` (the tiny one, or the default model for tests of the motion).
pub fn load_bundle_at(dir: &Path) -> Arc<Bundle> {
    let options = LoadOptions {
        ort_dylib: Some(ort_dylib()),
        ..LoadOptions::default()
    };
    Arc::new(
        Bundle::load_with(dir, &options)
            .unwrap_or_else(|e| panic!("the bundle at {} does not load: {e}", dir.display())),
    )
}

/// An engine config with this queue and batch size, the rest default.
pub fn engine_config(queue_capacity: usize, max_batch: usize) -> EngineConfig {
    EngineConfig {
        queue_capacity,
        max_batch,
        ..EngineConfig::default()
    }
}

pub fn start_engine(bundle: Arc<Bundle>, queue_capacity: usize, max_batch: usize) -> EngineHandle {
    start_engine_with(bundle, engine_config(queue_capacity, max_batch))
}

/// An engine with `config` (the library and one intra-op thread filled in).
pub fn start_engine_with(bundle: Arc<Bundle>, config: EngineConfig) -> EngineHandle {
    Engine::start(
        bundle,
        EngineConfig {
            ort_dylib: Some(ort_dylib()),
            intra_threads: 1,
            ..config
        },
    )
    .unwrap_or_else(|e| panic!("the engine does not start on the tiny bundle: {e}"))
}

/// A ready server of its own, on the caller's runtime, and its engine.
pub struct Running {
    pub server: Server,
    pub engine: EngineHandle,
    pub addrs: Addrs,
}

pub async fn start_ready(config: ApiConfig, engine: EngineConfig) -> Running {
    let bundle = load_bundle();
    let server = start_server(bundle.clone(), config).await;
    let engine = make_ready(&server, bundle, engine).await;
    Running {
        addrs: Addrs::of(&server),
        server,
        engine,
    }
}

/// Starts an engine with `config` and makes `server` ready with it. The start
/// runs on a blocking thread: loading the graphs must not stall the runtime.
pub async fn make_ready(
    server: &Server,
    bundle: Arc<Bundle>,
    config: EngineConfig,
) -> EngineHandle {
    let engine = tokio::task::spawn_blocking(move || start_engine_with(bundle, config))
        .await
        .expect("engine start-up");
    server
        .set_ready(engine.clone())
        .await
        .expect("first engine");
    engine
}

/// Polls `cond` every 20 ms for up to `secs` seconds; panics with `what` when
/// it never holds.
pub async fn eventually(secs: u64, what: &str, mut cond: impl FnMut() -> bool) {
    let until = std::time::Instant::now() + std::time::Duration::from_secs(secs);
    while !cond() {
        assert!(
            std::time::Instant::now() < until,
            "not within {secs} s: {what}"
        );
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
}

fn local() -> SocketAddr {
    SocketAddr::from(([127, 0, 0, 1], 0))
}

/// A server on the caller's runtime, not yet ready (no engine).
pub async fn start_server(bundle: Arc<Bundle>, config: ApiConfig) -> Server {
    Server::bind(bundle, local(), local(), config)
        .await
        .unwrap_or_else(|e| panic!("cannot start a test server: {e}"))
}

#[derive(Debug, Clone)]
pub struct Addrs {
    pub http: SocketAddr,
    pub grpc: SocketAddr,
}

impl Addrs {
    pub fn of(server: &Server) -> Addrs {
        Addrs {
            http: server.http_addr(),
            grpc: server.grpc_addr(),
        }
    }

    pub fn url(&self, path: &str) -> String {
        format!("http://{}{path}", self.http)
    }
}

/// The shared, ready server of this test binary.
pub fn server() -> &'static Addrs {
    static SERVER: OnceLock<Addrs> = OnceLock::new();
    SERVER.get_or_init(|| {
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let runtime = tokio::runtime::Builder::new_multi_thread()
                .worker_threads(2)
                .enable_all()
                .build()
                .expect("a tokio runtime for the test server");
            runtime.block_on(async move {
                let running = start_ready(ApiConfig::default(), engine_config(64, 8)).await;
                let _ = tx.send(running.addrs.clone());
                // Serve until the test process exits.
                std::future::pending::<()>().await;
            });
        });
        rx.recv()
            .expect("the test server did not start; its panic message is above")
    })
}

pub fn http() -> reqwest::Client {
    reqwest::Client::new()
}

/// GETs `url` and reads the body as JSON.
pub async fn get_json(url: String) -> Value {
    http().get(url).send().await.unwrap().json().await.unwrap()
}

pub async fn grpc_channel(addr: SocketAddr) -> Channel {
    Channel::from_shared(format!("http://{addr}"))
        .expect("valid URI")
        .connect()
        .await
        .unwrap_or_else(|e| panic!("cannot connect to gRPC at {addr}: {e}"))
}

pub async fn grpc_client(addr: SocketAddr) -> MotionGeneratorClient<Channel> {
    MotionGeneratorClient::new(grpc_channel(addr).await)
}

/// POSTs `body` as JSON to /v1/generate; returns the status, headers and JSON.
pub async fn generate(
    addrs: &Addrs,
    body: &Value,
) -> (reqwest::StatusCode, reqwest::header::HeaderMap, Value) {
    let response = http()
        .post(addrs.url("/v1/generate"))
        .json(body)
        .send()
        .await
        .expect("POST /v1/generate");
    let status = response.status();
    let headers = response.headers().clone();
    let text = response.text().await.expect("response body");
    let json = serde_json::from_str(&text)
        .unwrap_or_else(|e| panic!("response is not JSON ({e}): {text}"));
    (status, headers, json)
}

/// Parses a whole SSE body into (event, data) pairs.
pub fn sse_events(text: &str) -> Vec<(String, Value)> {
    let mut out = Vec::new();
    for block in text.split("\n\n") {
        let mut name = String::from("message");
        let mut data = String::new();
        for line in block.lines() {
            if let Some(v) = line.strip_prefix("event:") {
                name = v.trim().to_owned();
            } else if let Some(v) = line.strip_prefix("data:") {
                data.push_str(v.trim_start());
            }
        }
        if !data.is_empty() {
            let value =
                serde_json::from_str(&data).unwrap_or_else(|e| panic!("bad data ({e}): {data}"));
            out.push((name, value));
        }
    }
    out
}

/// Keyframe poses of the bundle's golden case with three keyframes: real
/// poses from the data, so they pass every rule.
pub fn golden_keyframes() -> Vec<Value> {
    let path = bundle_dir().join("golden/cases.json");
    let text = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()));
    let cases: Value = serde_json::from_str(&text).expect("cases.json is JSON");
    let case = cases["cases"]
        .as_array()
        .and_then(|cases| {
            cases
                .iter()
                .max_by_key(|c| c["keyframes"].as_array().map_or(0, Vec::len))
        })
        .expect("cases.json has cases");
    case["keyframes"]
        .as_array()
        .expect("keyframes")
        .iter()
        .map(|k| json!({"frame": k["frame"], "joints": k["joints"]}))
        .collect()
}

/// One valid pose (22 x 3).
pub fn pose() -> Value {
    golden_keyframes()[0]["joints"].clone()
}

/// A valid request: `frames` frames with keyframes at 0 and frames-1.
pub fn request(frames: usize) -> Value {
    json!({
        "text": "a person walks forward and waves",
        "frames": frames,
        "keyframes": [
            {"frame": 0, "joints": pose()},
            {"frame": frames - 1, "joints": pose()},
        ],
        "stages": 3,
        "steps": 4,
        "seed": 42,
    })
}

/// The value of one Prometheus sample, e.g.
/// `pmg_requests_total{outcome="ok",protocol="http"}`; 0 when absent.
pub fn metric(text: &str, name: &str, labels: &[(&str, &str)]) -> f64 {
    text.lines()
        .filter(|l| !l.starts_with('#'))
        .filter_map(|l| l.rsplit_once(' '))
        .filter(|(series, _)| {
            let (metric_name, rest) = series.split_once('{').unwrap_or((series, ""));
            metric_name == name
                && labels
                    .iter()
                    .all(|(k, v)| rest.contains(&format!("{k}=\"{v}\"")))
        })
        .filter_map(|(_, value)| value.parse::<f64>().ok())
        .sum()
}

pub async fn metrics_text(addrs: &Addrs) -> String {
    http()
        .get(addrs.url("/metrics"))
        .send()
        .await
        .expect("GET /metrics")
        .text()
        .await
        .expect("metrics body")
}

/// Asserts two JSON values are equal, numbers within `tol`.
pub fn assert_close(a: &Value, b: &Value, tol: f64, at: &str) {
    match (a, b) {
        (Value::Number(x), Value::Number(y)) => {
            let (x, y) = (
                x.as_f64().unwrap_or(f64::NAN),
                y.as_f64().unwrap_or(f64::NAN),
            );
            assert!((x - y).abs() <= tol, "{at}: {x} != {y}");
        }
        (Value::Array(x), Value::Array(y)) => {
            assert_eq!(x.len(), y.len(), "{at}: lengths differ");
            for (i, (x, y)) in x.iter().zip(y).enumerate() {
                assert_close(x, y, tol, &format!("{at}[{i}]"));
            }
        }
        (Value::Object(x), Value::Object(y)) => {
            let mut kx: Vec<_> = x.keys().collect();
            let mut ky: Vec<_> = y.keys().collect();
            kx.sort();
            ky.sort();
            assert_eq!(kx, ky, "{at}: keys differ");
            for (k, v) in x {
                assert_close(v, &y[k], tol, &format!("{at}.{k}"));
            }
        }
        _ => assert_eq!(a, b, "{at}"),
    }
}

/// The response without its timings (which differ from run to run).
pub fn without_timings(mut response: Value) -> Value {
    if let Some(map) = response.as_object_mut() {
        map.remove("timings");
    }
    response
}

/// `pose()` flat, as the protobuf messages carry it (66 values).
pub fn flat_pose() -> Vec<f32> {
    pose()
        .as_array()
        .expect("a pose")
        .iter()
        .flat_map(|j| {
            j.as_array()
                .expect("a joint")
                .iter()
                .map(|v| v.as_f64().expect("a number") as f32)
                .collect::<Vec<_>>()
        })
        .collect()
}

/// `request(frames)` as protobuf (keyframes at 0 and frames-1).
pub fn grpc_request(frames: u32) -> pmg_server::api::grpc::proto::GenerateRequest {
    use pmg_server::api::grpc::proto;
    let pose = flat_pose();
    proto::GenerateRequest {
        text: "a person walks forward and waves".into(),
        frames,
        keyframes: vec![
            proto::Keyframe {
                frame: 0,
                joints: pose.clone(),
            },
            proto::Keyframe {
                frame: frames - 1,
                joints: pose,
            },
        ],
        stages: Some(3),
        steps: Some(4),
        seed: Some(42),
        ..Default::default()
    }
}

/// A request that keeps the engine busy for seconds (196 frames, 8 stages of 50
/// steps, 8 samples), in small steps, so a cancellation lands mid-job.
pub fn long_request() -> Value {
    let mut r = request(196);
    r["stages"] = json!(8);
    r["steps"] = json!(50);
    r["samples"] = json!(8);
    r
}

pub fn long_grpc_request() -> pmg_server::api::grpc::proto::GenerateRequest {
    let mut r = grpc_request(196);
    r.stages = Some(8);
    r.steps = Some(50);
    r.samples = Some(8);
    r
}

/// A raw HTTP/1.1 POST of `body` to /v1/generate on a fresh connection (so
/// that dropping the stream is a client disconnect).
pub async fn raw_post(addr: SocketAddr, body: &Value, accept: &str) -> tokio::net::TcpStream {
    use tokio::io::AsyncWriteExt;
    let body = body.to_string();
    let mut stream = tokio::net::TcpStream::connect(addr)
        .await
        .expect("connect to the HTTP port");
    let head = format!(
        "POST /v1/generate HTTP/1.1\r\nhost: {addr}\r\ncontent-type: application/json\r\n\
         accept: {accept}\r\ncontent-length: {}\r\n\r\n",
        body.len()
    );
    stream.write_all(head.as_bytes()).await.expect("write");
    stream.write_all(body.as_bytes()).await.expect("write");
    stream
}

/// Reads from `stream` until `needle` has arrived (or panics after `secs`).
pub async fn read_until(stream: &mut tokio::net::TcpStream, needle: &str, secs: u64) -> String {
    use tokio::io::AsyncReadExt;
    let mut seen = Vec::new();
    let mut buf = [0u8; 8192];
    let until = tokio::time::Instant::now() + std::time::Duration::from_secs(secs);
    loop {
        let text = String::from_utf8_lossy(&seen).into_owned();
        if text.contains(needle) {
            return text;
        }
        let n = tokio::time::timeout_at(until, stream.read(&mut buf))
            .await
            .unwrap_or_else(|_| panic!("no {needle:?} within {secs} s; got {text:?}"))
            .expect("read");
        assert!(n > 0, "connection closed before {needle:?}; got {text:?}");
        seen.extend_from_slice(&buf[..n]);
    }
}
