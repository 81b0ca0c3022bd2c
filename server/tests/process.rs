//! The real `pmg` binary: start-up (warmup before readiness, the batching
//! flags reaching the engine, the API key file, CORS from the environment),
//! SIGTERM / SIGINT shutdown (readiness false, new work refused, in-flight
//! work drained or, past --drain-timeout, dropped; exit status 0), and the
//! start-up failures that must be loud: --device cuda without a CUDA-enabled
//! ONNX Runtime, and bad security flags.

mod common;

use serde_json::Value;
use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;
use tonic_health::pb::HealthCheckRequest;

fn pmg() -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_pmg"));
    cmd.env_remove("PMG_API_KEY")
        .env_remove("PMG_API_KEY_FILE")
        .env_remove("PMG_CORS_ORIGIN")
        .env_remove("PMG_DEVICE")
        .env_remove("PMG_WORKERS")
        .env("RUST_LOG", "info");
    cmd
}

fn model_args() -> Vec<String> {
    vec![
        "--bundle".into(),
        common::bundle_dir().display().to_string(),
        "--ort-dylib".into(),
        common::ort_dylib().display().to_string(),
        "--threads".into(),
        "1".into(),
    ]
}

/// A running `pmg serve` with JSON logs collected from stderr.
struct Served {
    child: Child,
    http: SocketAddr,
    grpc: SocketAddr,
    logs: Arc<Mutex<Vec<Value>>>,
}

impl Served {
    fn start(extra: &[&str], env: &[(&str, &str)]) -> Served {
        let mut cmd = pmg();
        cmd.arg("--log-format")
            .arg("json")
            .arg("serve")
            .args(model_args())
            .args(["--host", "127.0.0.1", "--port", "0", "--grpc-port", "0"])
            .args(extra)
            .envs(env.iter().copied())
            .stdout(Stdio::null())
            .stderr(Stdio::piped());
        let mut child = cmd.spawn().expect("spawn target/debug/pmg");
        let stderr = child.stderr.take().expect("stderr");
        let logs = Arc::new(Mutex::new(Vec::new()));
        let sink = logs.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                let value = serde_json::from_str(&line).unwrap_or(Value::String(line));
                sink.lock().unwrap().push(value);
            }
        });
        let mut served = Served {
            child,
            http: SocketAddr::from(([0, 0, 0, 0], 0)),
            grpc: SocketAddr::from(([0, 0, 0, 0], 0)),
            logs,
        };
        let listening = served.wait_log("listening", 60);
        let addr = |key: &str| {
            listening["fields"][key]
                .as_str()
                .and_then(|a| a.parse().ok())
                .unwrap_or_else(|| panic!("no {key} in {listening}"))
        };
        served.http = addr("http_addr");
        served.grpc = addr("grpc_addr");
        served.wait_log("ready", 120);
        served
    }

    fn messages(&self) -> Vec<String> {
        self.logs
            .lock()
            .unwrap()
            .iter()
            .map(|v| match v["fields"]["message"].as_str() {
                Some(m) => m.to_string(),
                None => v.to_string(),
            })
            .collect()
    }

    /// The first log record whose message is `message`, waiting for it.
    fn wait_log(&mut self, message: &str, secs: u64) -> Value {
        let until = Instant::now() + Duration::from_secs(secs);
        loop {
            if let Some(v) = self
                .logs
                .lock()
                .unwrap()
                .iter()
                .find(|v| v["fields"]["message"] == message)
            {
                return v.clone();
            }
            if let Some(status) = self.child.try_wait().unwrap() {
                panic!(
                    "pmg exited ({status}) before logging {message:?}: {:#?}",
                    self.messages()
                );
            }
            assert!(
                Instant::now() < until,
                "no {message:?} log within {secs} s: {:#?}",
                self.messages()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    fn url(&self, path: &str) -> String {
        format!("http://{}{path}", self.http)
    }

    fn signal(&self, name: &str) {
        let status = Command::new("kill")
            .arg(format!("-{name}"))
            .arg(self.child.id().to_string())
            .status()
            .expect("run kill");
        assert!(status.success(), "kill -{name} failed");
    }

    fn wait_exit(&mut self, secs: u64) -> ExitStatus {
        let until = Instant::now() + Duration::from_secs(secs);
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                return status;
            }
            assert!(
                Instant::now() < until,
                "pmg still running {secs} s later: {:#?}",
                self.messages()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Served {
    fn drop(&mut self) {
        if self.child.try_wait().ok().flatten().is_none() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

async fn get(url: String) -> (reqwest::StatusCode, String) {
    let r = common::http().get(url).send().await.expect("GET");
    let status = r.status();
    (status, r.text().await.unwrap_or_default())
}

async fn health(grpc: SocketAddr) -> i32 {
    let mut client = HealthClient::new(common::grpc_channel(grpc).await);
    client
        .check(HealthCheckRequest {
            service: "pmg.v1.MotionGenerator".into(),
        })
        .await
        .expect("health check")
        .into_inner()
        .status
}

/// Parses an SSE body into (event, data) pairs.
fn sse_events(text: &str) -> Vec<(String, Value)> {
    text.split("\n\n")
        .filter_map(|block| {
            let mut event = None;
            let mut data = String::new();
            for line in block.lines() {
                if let Some(e) = line.strip_prefix("event:") {
                    event = Some(e.trim().to_string());
                } else if let Some(d) = line.strip_prefix("data:") {
                    data.push_str(d.trim_start());
                }
            }
            Some((event?, serde_json::from_str(&data).unwrap_or(Value::Null)))
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread")]
async fn sigterm_drains_in_flight_work_then_exits_zero() {
    let mut served = Served::start(&["--drain-timeout", "120"], &[]);
    // by default, one engine worker per core available
    let started = served.wait_log("engine started", 5);
    let cores = std::thread::available_parallelism().unwrap().get();
    assert_eq!(
        (
            &started["fields"]["workers"],
            &started["fields"]["intra_op_threads"]
        ),
        (&Value::from(cores), &Value::from(1)),
        "{started}"
    );

    // the warmup ran before readiness
    let messages = served.messages();
    let warm = messages.iter().position(|m| m == "warmup done");
    let ready = messages.iter().position(|m| m == "ready");
    assert!(
        matches!((warm, ready), (Some(w), Some(r)) if w < r),
        "{messages:#?}"
    );
    let (_, metrics) = get(served.url("/metrics")).await;
    assert_eq!(common::metric(&metrics, "pmg_ready", &[]), 1.0);
    assert!(common::metric(&metrics, "pmg_warmup_seconds", &[]) > 0.0);
    assert_eq!(health(served.grpc).await, ServingStatus::Serving as i32);

    // a long request in flight
    let mut stream =
        common::raw_post(served.http, &common::long_request(), "text/event-stream").await;
    common::read_until(&mut stream, "event: stage", 60).await;
    let t0 = Instant::now();
    served.signal("TERM");

    // readiness false, new work refused, while the request goes on
    let until = Instant::now() + Duration::from_secs(10);
    loop {
        let (status, body) = get(served.url("/readyz")).await;
        if status == reqwest::StatusCode::SERVICE_UNAVAILABLE {
            assert!(body.contains("shutting_down"), "{body}");
            break;
        }
        assert!(Instant::now() < until, "readiness still {status}");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let addrs = common::Addrs {
        http: served.http,
        grpc: served.grpc,
    };
    let (status, _, body) = common::generate(&addrs, &common::request(20)).await;
    assert_eq!(status, reqwest::StatusCode::SERVICE_UNAVAILABLE, "{body}");
    assert_eq!(body["type"], "shutting_down");
    assert_eq!(health(served.grpc).await, ServingStatus::NotServing as i32);
    let (_, metrics) = get(served.url("/metrics")).await;
    assert_eq!(common::metric(&metrics, "pmg_ready", &[]), 0.0);
    assert_eq!(common::metric(&metrics, "pmg_engine_jobs", &[]), 1.0);
    let (status, _) = get(served.url("/healthz")).await;
    assert_eq!(
        status,
        reqwest::StatusCode::OK,
        "still alive while draining"
    );

    // the in-flight request finishes, then the process exits 0
    let text = read_to_end(&mut stream, 120).await;
    let events = sse_events(&text);
    let (name, data) = events.last().expect("events after SIGTERM");
    assert_eq!(name, "done", "{data}");
    let status = served.wait_exit(30);
    assert!(status.success(), "exit status {status}");
    let messages = served.messages();
    assert!(messages
        .iter()
        .any(|m| m == "drained: no request in flight"));
    assert!(messages.iter().any(|m| m == "stopped"), "{messages:#?}");
    println!("drained and exited {:?} after SIGTERM", t0.elapsed());
}

async fn read_to_end(stream: &mut tokio::net::TcpStream, secs: u64) -> String {
    use tokio::io::AsyncReadExt;
    let mut all = Vec::new();
    tokio::time::timeout(Duration::from_secs(secs), stream.read_to_end(&mut all))
        .await
        .expect("the response ends")
        .expect("read");
    String::from_utf8_lossy(&all).into_owned()
}

#[tokio::test(flavor = "multi_thread")]
async fn past_the_drain_timeout_unfinished_work_is_dropped() {
    let mut served = Served::start(&["--drain-timeout", "1"], &[]);
    let mut stream =
        common::raw_post(served.http, &common::long_request(), "text/event-stream").await;
    common::read_until(&mut stream, "event: stage", 60).await;
    let t0 = Instant::now();
    served.signal("INT");
    let text = read_to_end(&mut stream, 30).await;
    let status = served.wait_exit(30);
    let took = t0.elapsed();
    assert!(status.success(), "exit status {status}");
    assert!(took < Duration::from_secs(12), "{took:?}");
    let events = sse_events(&text);
    let (name, data) = events.last().expect("events");
    assert_eq!(name, "error", "{data}");
    assert_eq!(data["type"], "shutting_down", "{data}");
    let messages = served.messages();
    assert!(
        messages
            .iter()
            .any(|m| m.starts_with("requests still running after the drain timeout")),
        "{messages:#?}"
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn flags_and_variables_reach_the_server() {
    let dir = std::env::temp_dir().join(format!("pmg-process-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let key_file = dir.join("key");
    std::fs::write(&key_file, "file-key-42\n").unwrap();
    let served = Served::start(
        &[
            "--api-key-file",
            key_file.to_str().unwrap(),
            "--max-batch",
            "3",
            "--max-batch-frames",
            "5000",
            "--no-warmup",
        ],
        &[
            ("PMG_MAX_QUEUE_DELAY_MS", "7"),
            ("PMG_WORKERS", "3"),
            ("PMG_NO_STAGE_CACHE", "true"),
            ("PMG_CORS_ORIGIN", "https://a.example,https://b.example"),
        ],
    );
    let started = served
        .logs
        .lock()
        .unwrap()
        .iter()
        .find(|v| v["fields"]["message"] == "engine started")
        .cloned()
        .expect("engine started log");
    let f = &started["fields"];
    assert_eq!(
        (
            &f["max_batch"],
            &f["max_batch_frames"],
            &f["max_queue_delay_ms"],
            &f["device"],
            &f["workers"],
        ),
        (
            &Value::from(3),
            &Value::from(5000),
            &Value::from(7),
            &Value::from("cpu"),
            &Value::from(3),
        ),
        "{started}"
    );
    assert!(!served.messages().iter().any(|m| m == "warmup done"));

    let (status, _) = get(served.url("/v1/model")).await;
    assert_eq!(status, reqwest::StatusCode::UNAUTHORIZED);
    let r = common::http()
        .get(served.url("/v1/model"))
        .bearer_auth("file-key-42")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), reqwest::StatusCode::OK);
    let limits = r.json::<Value>().await.unwrap()["limits"].clone();
    assert_eq!(
        (
            &limits["engine_workers"],
            &limits["intra_op_threads"],
            &limits["stage_graphs"]
        ),
        (&Value::from(3), &Value::from(1), &Value::from(false)),
        "{limits}"
    );
    assert_eq!(f["stage_graphs"], Value::from(false), "{started}");
    for origin in ["https://a.example", "https://b.example"] {
        let r = common::http()
            .get(served.url("/healthz"))
            .header("origin", origin)
            .send()
            .await
            .unwrap();
        assert_eq!(r.headers()["access-control-allow-origin"], origin);
    }
    served.signal("TERM");
    let mut served = served;
    assert!(served.wait_exit(30).success());
    let _ = std::fs::remove_dir_all(&dir);
}

/// Runs `pmg` to completion; returns its exit status and stderr.
fn run(args: &[String], secs: u64) -> (ExitStatus, String) {
    let mut child = pmg()
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn pmg");
    let stderr = child.stderr.take().unwrap();
    let reader = std::thread::spawn(move || std::io::read_to_string(stderr).unwrap_or_default());
    let until = Instant::now() + Duration::from_secs(secs);
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if Instant::now() > until {
            let _ = child.kill();
            panic!("pmg {args:?} still running after {secs} s");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    (status, reader.join().unwrap())
}

fn serve_args(extra: &[&str]) -> Vec<String> {
    let mut args: Vec<String> = vec!["serve".into()];
    args.extend(model_args());
    args.extend(
        ["--host", "127.0.0.1", "--port", "0", "--grpc-port", "0"]
            .iter()
            .chain(extra)
            .map(|s| s.to_string()),
    );
    args
}

#[test]
fn cuda_without_a_cuda_onnx_runtime_fails_loudly() {
    // This machine's library is the CPU-only onnxruntime wheel.
    let (status, stderr) = run(&serve_args(&["--device", "cuda"]), 120);
    assert!(!status.success(), "exit status {status}: {stderr}");
    assert!(
        stderr.contains("--device cuda") && stderr.contains("no CUDA execution provider"),
        "{stderr}"
    );
    assert!(
        stderr.contains("onnxruntime-gpu"),
        "says what to install: {stderr}"
    );

    let out = std::env::temp_dir().join(format!("pmg-cuda-{}.json", std::process::id()));
    let mut args: Vec<String> = vec!["generate".into()];
    args.extend(model_args());
    args.extend(
        [
            "--device",
            "cuda:0",
            "--text",
            "a person walks",
            "--out",
            out.to_str().unwrap(),
        ]
        .iter()
        .map(|s| s.to_string()),
    );
    let (status, stderr) = run(&args, 120);
    assert_eq!(status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("--device cuda"), "{stderr}");
    assert!(!out.exists());

    let (status, stderr) = run(&serve_args(&["--device", "tpu"]), 30);
    assert_eq!(status.code(), Some(2), "a usage error: {stderr}");
    assert!(stderr.contains("cpu, cuda or cuda:N"), "{stderr}");
}

#[test]
fn bad_security_flags_fail_at_start() {
    for (extra, says) in [
        (vec!["--api-key", ""], "the API key is empty"),
        (vec!["--api-key", "two words"], "visible ASCII"),
        (
            vec!["--api-key-file", "/nonexistent/pmg-key"],
            "cannot read the API key file",
        ),
        (vec!["--cors-origin", "app.example"], "is not an origin"),
    ] {
        let (status, stderr) = run(&serve_args(&extra), 60);
        assert!(!status.success(), "{extra:?}: {stderr}");
        assert!(stderr.contains(says), "{extra:?}: {stderr}");
    }
    let (status, stderr) = run(
        &serve_args(&["--api-key", "a", "--api-key-file", "/tmp/k"]),
        30,
    );
    assert_eq!(status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("cannot be used with"), "{stderr}");
}
