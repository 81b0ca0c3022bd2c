//! The HTTP API end to end, on in-process servers with the tiny bundle:
//! response shapes, SSE order and equality with the unary answer, model
//! info, health, readiness through a shutdown, metrics, the OpenAPI document,
//! the transport-level errors (404, 413, 415, 429, 503, 504) and the web studio.

mod common;

use common::{assert_close, generate, get_json, http, request, server, without_timings, Addrs};
use pmg_server::api::ApiConfig;
use reqwest::StatusCode;
use serde_json::{json, Value};
use std::time::Duration;

fn count(v: &Value) -> usize {
    v.as_array().map_or(usize::MAX, Vec::len)
}

/// With no keyframes the motion starts at the origin facing +Z (DESIGN section 2),
/// for every sample, whatever the (random-weight) model put in its root channels.
#[tokio::test(flavor = "multi_thread")]
async fn text_only_motion_starts_at_the_origin_facing_z() {
    let addrs = server();
    let body = json!({"text": "a person walks forward", "frames": 40, "seed": 9, "samples": 2});
    let (status, _, body) = generate(addrs, &body).await;
    assert_eq!(status, StatusCode::OK, "{body}");
    for sample in body["samples"].as_array().unwrap() {
        let first: [[f64; 3]; 22] = std::array::from_fn(|j| {
            std::array::from_fn(|c| sample["joints"][0][j][c].as_f64().unwrap())
        });
        assert!(
            first[0][0].abs() < 1e-5 && first[0][2].abs() < 1e-5,
            "frame 0 root {:?}",
            first[0]
        );
        let yaw = pmg_server::motion::facing_yaw(&first);
        assert!(yaw.abs() < 1e-4, "frame 0 faces +Z: yaw {yaw}");
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn generate_answers_the_documented_shape() {
    let addrs = server();
    let (status, headers, body) = generate(addrs, &request(40)).await;
    assert_eq!(status, StatusCode::OK, "{body}");
    assert!(headers.contains_key("x-request-id"));
    assert_eq!(body["model_id"], "pmg-tiny-random");
    assert_eq!(body["fps"], 20.0);
    assert_eq!(body["frames"], 40);
    assert_eq!(body["seed"], 42);
    assert_eq!(count(&body["samples"]), 1);

    let sample = &body["samples"][0];
    assert_eq!(count(&sample["joints"]), 40);
    for pose in sample["joints"].as_array().unwrap() {
        assert_eq!(count(pose), 22);
        assert!(pose.as_array().unwrap().iter().all(|j| count(j) == 3));
    }
    assert!(sample.get("features").is_none(), "features only when asked");

    // Every non-given frame is produced by exactly one stage.
    let mut produced: Vec<u64> = sample["stages"]
        .as_array()
        .unwrap()
        .iter()
        .enumerate()
        .flat_map(|(k, s)| {
            assert_eq!(s["stage"], k as u64 + 1);
            s["frames"]
                .as_array()
                .unwrap()
                .iter()
                .map(|f| f.as_u64().unwrap())
        })
        .collect();
    produced.sort();
    assert_eq!(produced, (1..39).collect::<Vec<u64>>());

    let reports = sample["keyframes"].as_array().unwrap();
    assert_eq!(
        reports
            .iter()
            .map(|r| r["frame"].clone())
            .collect::<Vec<_>>(),
        [json!(0), json!(39)]
    );
    assert!(reports
        .iter()
        .all(|r| r["max_joint_error"].as_f64().is_some_and(|e| e >= 0.0)));

    let t = &body["timings"];
    for key in ["queue_ms", "text_ms", "total_ms"] {
        assert!(
            t[key].as_f64().is_some_and(|v| v >= 0.0),
            "timings.{key}: {t}"
        );
    }
    assert!(t["stage_ms"].is_array());
}

#[tokio::test(flavor = "multi_thread")]
async fn samples_and_formats() {
    let addrs = server();
    let mut req = request(24);
    req["samples"] = json!(2);
    req["formats"] = json!(["features"]);
    let (status, _, body) = generate(addrs, &req).await;
    assert_eq!(status, StatusCode::OK, "{body}");
    assert_eq!(count(&body["samples"]), 2);
    for sample in body["samples"].as_array().unwrap() {
        assert!(sample.get("joints").is_none(), "joints were not asked for");
        assert_eq!(count(&sample["features"]), 24);
        assert_eq!(count(&sample["features"][0]), 267);
    }
    // Different samples use different noise.
    assert_ne!(
        body["samples"][0]["features"],
        body["samples"][1]["features"]
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn rotations_and_the_foot_lock() {
    let addrs = server();
    let mut req = request(24);
    req["formats"] = json!(["joints", "rotations"]);
    let (status, _, locked) = generate(addrs, &req).await;
    assert_eq!(status, StatusCode::OK, "{locked}");
    let sample = &locked["samples"][0];
    assert_eq!(count(&sample["rotations"]), 24);
    for pose in sample["rotations"].as_array().unwrap() {
        assert_eq!(count(pose), 22);
        for q in pose.as_array().unwrap() {
            let q: Vec<f64> = q
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect();
            assert_eq!(q.len(), 4);
            let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
            assert!((n - 1.0).abs() < 1e-5, "unit quaternion {q:?}");
        }
    }
    req["foot_lock"] = json!(false);
    let (status, _, unlocked) = generate(addrs, &req).await;
    assert_eq!(status, StatusCode::OK, "{unlocked}");
    for body in [&locked, &unlocked] {
        assert!(body["samples"][0]["keyframes"]
            .as_array()
            .unwrap()
            .iter()
            .all(|r| r["max_joint_error"].as_f64().unwrap() < 1e-4));
    }
    req["foot_lock"] = json!(true);
    let (status, _, again) = generate(addrs, &req).await;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(
        without_timings(again),
        without_timings(locked),
        "foot_lock: true is the default"
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn a_missing_seed_is_chosen_and_reported() {
    let mut req = request(20);
    req.as_object_mut().unwrap().remove("seed");
    let (status, _, body) = generate(server(), &req).await;
    assert_eq!(status, StatusCode::OK, "{body}");
    assert!(body["seed"].is_u64());
}

/// A POST of `body` to /v1/generate that asks for an SSE stream.
fn sse_request(addrs: &Addrs, body: &Value) -> reqwest::RequestBuilder {
    http()
        .post(addrs.url("/v1/generate"))
        .header("accept", "text/event-stream")
        .json(body)
}

/// Reads a whole SSE body into (event, data) pairs.
async fn events(response: reqwest::Response) -> Vec<(String, Value)> {
    common::sse_events(&response.text().await.expect("SSE body"))
}

#[tokio::test(flavor = "multi_thread")]
async fn sse_streams_stages_then_the_unary_result() {
    let addrs = server();
    let mut req = request(48);
    req["samples"] = json!(2);
    let response = sse_request(addrs, &req).send().await.unwrap();
    assert_eq!(response.status(), StatusCode::OK);
    assert!(response.headers()["content-type"]
        .to_str()
        .unwrap()
        .starts_with("text/event-stream"));
    let events = events(response).await;

    let (last, stages) = events.split_last().expect("some events");
    assert_eq!(last.0, "done", "the last event is done: {:?}", last.0);
    assert!(
        stages.iter().all(|(name, _)| name == "stage"),
        "only stage events before done"
    );
    let done = &last.1;

    for sample in 0..2u64 {
        let mine: Vec<&Value> = stages
            .iter()
            .map(|(_, d)| d)
            .filter(|d| d["sample"] == sample)
            .collect();
        let stage_count = mine[0]["stages"].as_u64().unwrap() as usize;
        assert_eq!(
            mine.len(),
            stage_count,
            "one event per stage of sample {sample}"
        );
        let final_stages = &done["samples"][sample as usize]["stages"];
        assert_eq!(count(final_stages), stage_count);
        for (k, event) in mine.iter().enumerate() {
            assert_eq!(event["stage"], k as u64 + 1, "stages in order");
            assert_eq!(event["frames"], final_stages[k]["frames"]);
            assert_eq!(count(&event["joints"]), count(&event["frames"]));
            // The output stages run on the frames obtained so far: the last stage's
            // event is the final motion's.
            if k + 1 < stage_count {
                continue;
            }
            for (i, frame) in event["frames"].as_array().unwrap().iter().enumerate() {
                let f = frame.as_u64().unwrap() as usize;
                assert_close(
                    &event["joints"][i],
                    &done["samples"][sample as usize]["joints"][f],
                    1e-5,
                    &format!("sample {sample} frame {f}"),
                );
            }
        }
    }

    let (status, _, unary) = generate(addrs, &req).await;
    assert_eq!(status, StatusCode::OK);
    assert_close(
        &without_timings(done.clone()),
        &without_timings(unary),
        1e-5,
        "done vs unary",
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn sse_request_errors_are_plain_json() {
    let mut req = request(40);
    req["frames"] = json!(5);
    let response = sse_request(server(), &req).send().await.unwrap();
    assert_eq!(response.status(), StatusCode::BAD_REQUEST);
    let body: Value = response.json().await.unwrap();
    assert_eq!(body["field"], "frames");
}

#[tokio::test(flavor = "multi_thread")]
async fn model_info_summarises_the_manifest() {
    let info = get_json(server().url("/v1/model")).await;
    assert_eq!(info["model_id"], "pmg-tiny-random");
    assert_eq!(info["motion"]["fps"], 20.0);
    assert_eq!(info["motion"]["joints"], 22);
    assert_eq!(info["limits"]["frames"], json!({"min": 16, "max": 2400}));
    assert_eq!(info["limits"]["window_frames"], 196);
    assert_eq!(info["limits"]["context_frames"], 20);
    assert_eq!(info["limits"]["segments"], json!({"min": 1, "max": 64}));
    assert_eq!(info["limits"]["max_tokens"], 32);
    assert_eq!(info["limits"]["stages"], json!({"min": 1, "max": 8}));
    assert_eq!(info["defaults"]["stages"], 3);
    assert_eq!(info["text_encoder"]["kind"], "tiny-random");
    for key in ["name", "license", "attribution"] {
        assert!(info["data"][key].is_string(), "data.{key}");
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn health_and_readiness() {
    let addrs = server();
    let live = http().get(addrs.url("/healthz")).send().await.unwrap();
    assert_eq!(live.status(), StatusCode::OK);
    let ready = http().get(addrs.url("/readyz")).send().await.unwrap();
    assert_eq!(ready.status(), StatusCode::OK);
    assert_eq!(ready.json::<Value>().await.unwrap()["status"], "ready");
}

#[tokio::test(flavor = "multi_thread")]
async fn metrics_count_requests() {
    let addrs = server();
    let ok = [("protocol", "http"), ("outcome", "ok")];
    let invalid = [("protocol", "http"), ("outcome", "invalid")];
    let before = common::metrics_text(addrs).await;
    let (status, _, _) = generate(addrs, &request(20)).await;
    assert_eq!(status, StatusCode::OK);
    let (status, _, _) = generate(addrs, &json!({"text": "", "frames": 20})).await;
    assert_eq!(status, StatusCode::BAD_REQUEST);
    let after = common::metrics_text(addrs).await;

    let name = "pmg_requests_total";
    assert!(
        common::metric(&after, name, &ok) > common::metric(&before, name, &ok),
        "{after}"
    );
    assert!(common::metric(&after, name, &invalid) > common::metric(&before, name, &invalid));
    let hist = "pmg_request_duration_seconds_count";
    assert!(
        common::metric(&after, hist, &[("protocol", "http")])
            > common::metric(&before, hist, &[("protocol", "http")])
    );
    assert!(after.contains("pmg_in_flight_requests"));
    // Each ONNX graph the request ran has its call-duration histogram.
    for graph in [
        "pmg_text_encode_duration_seconds_count",
        "pmg_fsd_duration_seconds_count",
        "pmg_step_duration_seconds_count",
    ] {
        assert!(
            common::metric(&after, graph, &[]) > common::metric(&before, graph, &[]),
            "{graph} did not grow:\n{after}"
        );
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn openapi_documents_what_the_server_accepts() {
    let addrs = server();
    let doc = get_json(addrs.url("/openapi.json")).await;
    assert!(doc["openapi"].as_str().unwrap().starts_with("3."));
    for path in [
        "/v1/generate",
        "/v1/model",
        "/healthz",
        "/readyz",
        "/metrics",
        "/openapi.json",
    ] {
        assert!(doc["paths"].get(path).is_some(), "{path} is documented");
    }
    let schemas = &doc["components"]["schemas"];
    let req = &schemas["GenerateRequest"];
    assert_eq!(req["additionalProperties"], false);
    assert_eq!(req["properties"]["frames"]["minimum"], 16);
    assert_eq!(req["properties"]["frames"]["maximum"], 2400);

    // A request using every documented property is accepted ...
    let mut full = request(30);
    full["guidance"] = json!(2.5);
    full["samples"] = json!(1);
    full["formats"] = json!(["joints", "features", "rotations", "bvh", "glb", "glb_bones"]);
    full["foot_lock"] = json!(false);
    full["self_check"] = json!(true);
    // (`timeline` replaces `text`: it is sent below)
    let documented: Vec<&String> = req["properties"].as_object().unwrap().keys().collect();
    let mut sent: Vec<&String> = full.as_object().unwrap().keys().collect();
    let timeline = "timeline".to_string();
    sent.push(&timeline);
    let (mut d, mut s) = (documented.clone(), sent.clone());
    d.sort();
    s.sort();
    assert_eq!(d, s, "the test sends exactly the documented properties");
    let (status, _, body) = generate(addrs, &full).await;
    assert_eq!(status, StatusCode::OK, "{body}");
    // ... with every documented response property, and the required ones.
    for key in schemas["GenerateResponse"]["required"].as_array().unwrap() {
        assert!(
            body.get(key.as_str().unwrap()).is_some(),
            "response has {key}"
        );
    }
    for key in schemas["Sample"]["properties"].as_object().unwrap().keys() {
        assert!(body["samples"][0].get(key).is_some(), "sample has {key}");
    }
    // ... and so is one with a timeline in place of the text
    let mut with_timeline = full.clone();
    let o = with_timeline.as_object_mut().unwrap();
    o.remove("text");
    o.insert(
        "timeline".into(),
        json!([{"text": "walk", "frames": 20}, {"text": "wave", "frames": 10}]),
    );
    let (status, _, body) = generate(addrs, &with_timeline).await;
    assert_eq!(status, StatusCode::OK, "{body}");
    assert_eq!(body["windows"].as_array().unwrap().len(), 2);
    // ... and the required properties are required (text and frames, without a timeline).
    assert_eq!(req["anyOf"][1]["required"], json!(["timeline"]));
    for key in req["anyOf"][0]["required"].as_array().unwrap() {
        let mut missing = full.clone();
        missing
            .as_object_mut()
            .unwrap()
            .remove(key.as_str().unwrap());
        let (status, _, body) = generate(addrs, &missing).await;
        assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY);
        assert_eq!(body["field"], *key);
    }
    let kinds = &schemas["Error"]["properties"]["type"]["enum"];
    assert!(kinds
        .as_array()
        .unwrap()
        .contains(&json!("invalid_request")));
}

#[tokio::test(flavor = "multi_thread")]
async fn unknown_routes_and_methods_get_json_errors() {
    let addrs = server();
    let r = http().get(addrs.url("/v2/nothing")).send().await.unwrap();
    assert_eq!(r.status(), StatusCode::NOT_FOUND);
    assert_eq!(r.json::<Value>().await.unwrap()["type"], "not_found");
    let r = http().get(addrs.url("/v1/generate")).send().await.unwrap();
    assert_eq!(r.status(), StatusCode::METHOD_NOT_ALLOWED);
    assert_eq!(
        r.json::<Value>().await.unwrap()["type"],
        "method_not_allowed"
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn wrong_content_type_is_415() {
    let r = http()
        .post(server().url("/v1/generate"))
        .header("content-type", "text/plain")
        .body(request(20).to_string())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::UNSUPPORTED_MEDIA_TYPE);
    let body: Value = r.json().await.unwrap();
    assert_eq!(body["type"], "unsupported_media_type");
    assert!(body["error"].as_str().unwrap().contains("application/json"));
}

#[tokio::test(flavor = "multi_thread")]
async fn oversized_bodies_are_413() {
    let mut req = request(20);
    req["text"] = json!("a ".repeat(1_200_000)); // 2.4 MB > the 2 MiB default
    let (status, _, body) = generate(server(), &req).await;
    assert_eq!(status, StatusCode::PAYLOAD_TOO_LARGE);
    assert_eq!(body["type"], "payload_too_large");
    assert_eq!(body["field"], Value::Null);
}

#[tokio::test(flavor = "multi_thread")]
async fn lifecycle_not_ready_ready_deadline_shutting_down() {
    let bundle = common::load_bundle();
    let config = ApiConfig {
        // Nothing finishes in 1 ms: every generation hits the deadline.
        request_timeout: Duration::from_millis(1),
        ..ApiConfig::default()
    };
    let server = common::start_server(bundle.clone(), config).await;
    let addrs = Addrs::of(&server);
    let status_of = |path: &'static str| {
        let url = addrs.url(path);
        async move { http().get(url).send().await.unwrap().status() }
    };

    assert_eq!(status_of("/healthz").await, StatusCode::OK);
    assert_eq!(status_of("/readyz").await, StatusCode::SERVICE_UNAVAILABLE);
    let (status, _, body) = generate(&addrs, &request(20)).await;
    assert_eq!(status, StatusCode::SERVICE_UNAVAILABLE);
    assert_eq!(body["type"], "not_ready");

    common::make_ready(&server, bundle, common::engine_config(8, 8)).await;
    assert_eq!(status_of("/readyz").await, StatusCode::OK);

    let mut slow = request(196);
    slow["steps"] = json!(50);
    slow["samples"] = json!(8);
    let (status, _, body) = generate(&addrs, &slow).await;
    assert_eq!(status, StatusCode::GATEWAY_TIMEOUT, "{body}");
    assert_eq!(body["type"], "deadline_exceeded");

    // After the stream has started, the deadline is an error event.
    let response = sse_request(&addrs, &slow).send().await.unwrap();
    assert_eq!(response.status(), StatusCode::OK);
    let streamed = events(response).await;
    let (name, data) = streamed.last().expect("an event");
    assert_eq!(name, "error");
    assert_eq!(data["type"], "deadline_exceeded");

    server.begin_shutdown().await;
    assert_eq!(status_of("/readyz").await, StatusCode::SERVICE_UNAVAILABLE);
    assert_eq!(status_of("/healthz").await, StatusCode::OK);
    let (status, _, body) = generate(&addrs, &request(20)).await;
    assert_eq!(status, StatusCode::SERVICE_UNAVAILABLE);
    assert_eq!(body["type"], "shutting_down");
    server.stop(Duration::from_secs(10)).await.unwrap();
}

#[tokio::test(flavor = "multi_thread")]
async fn a_full_queue_is_429_with_retry_after() {
    // One job runs, one waits; the rest must be refused.
    let r = common::start_ready(ApiConfig::default(), common::engine_config(1, 1)).await;
    // Long enough (about a second) that all requests arrive while the first runs.
    let mut heavy = request(196);
    heavy["steps"] = json!(20);
    heavy["samples"] = json!(8);
    let calls = (0..6).map(|_| {
        let (addrs, heavy) = (r.addrs.clone(), heavy.clone());
        tokio::spawn(async move { generate(&addrs, &heavy).await })
    });
    let mut refused = 0;
    for call in calls.collect::<Vec<_>>() {
        let (status, headers, body) = call.await.unwrap();
        if status == StatusCode::TOO_MANY_REQUESTS {
            refused += 1;
            assert_eq!(body["type"], "overloaded");
            assert_eq!(headers["retry-after"], "1");
        } else {
            assert_eq!(status, StatusCode::OK, "{body}");
        }
    }
    assert!(
        refused >= 1,
        "with a queue of one, 6 concurrent heavy requests see a 429"
    );
    r.server.stop(Duration::from_secs(60)).await.unwrap();
}

#[tokio::test(flavor = "multi_thread")]
async fn shutdown_drains_in_flight_requests() {
    let r = common::start_ready(ApiConfig::default(), common::engine_config(8, 8)).await;
    let mut req = request(120);
    req["steps"] = json!(20);
    req["stages"] = json!(3);
    let mut response = sse_request(&r.addrs, &req)
        .header("x-request-id", "drain-test-1")
        .send()
        .await
        .unwrap();
    assert_eq!(response.headers()["x-request-id"], "drain-test-1");
    // The first stage event proves the job is running; then shut down.
    let first = response.chunk().await.unwrap().expect("a first event");
    assert!(String::from_utf8_lossy(&first).contains("event: stage"));
    let stopping = tokio::spawn(r.server.stop(Duration::from_secs(60)));
    let rest = events(response).await;
    let (name, data) = rest.last().expect("more events");
    assert_eq!(name, "done", "the in-flight request finished: {data}");
    stopping.await.unwrap().unwrap();
}

/// The web studio: `/` and its files need no API key (the page asks for it), carry
/// content types and ETags, and `studio: false` (`--no-studio`) leaves them out.
#[tokio::test(flavor = "multi_thread")]
async fn the_studio_is_served_without_the_key_and_can_be_turned_off() {
    use pmg_server::api::auth::ApiKey;
    let bundle = common::load_bundle();
    let keyed = common::start_server(
        bundle.clone(),
        ApiConfig {
            api_key: Some(ApiKey::new("studio-key-1").unwrap()),
            ..ApiConfig::default()
        },
    )
    .await;
    let addrs = Addrs::of(&keyed);
    let page = http().get(addrs.url("/")).send().await.unwrap();
    assert_eq!(page.status(), StatusCode::OK);
    assert_eq!(page.headers()["content-type"], "text/html; charset=utf-8");
    let etag = page.headers()["etag"].clone();
    assert!(page.text().await.unwrap().contains("studio/studio.js"));
    for (file, kind) in [
        ("studio.js", "text/javascript; charset=utf-8"),
        ("three.module.js", "text/javascript; charset=utf-8"),
        ("three.core.js", "text/javascript; charset=utf-8"),
        ("OrbitControls.js", "text/javascript; charset=utf-8"),
        ("studio.css", "text/css; charset=utf-8"),
        ("poses.json", "application/json"),
    ] {
        let r = http()
            .get(addrs.url(&format!("/studio/{file}")))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::OK, "{file}");
        assert_eq!(r.headers()["content-type"], kind, "{file}");
        assert!(!r.bytes().await.unwrap().is_empty(), "{file}");
    }
    let again = http()
        .get(addrs.url("/"))
        .header("if-none-match", etag)
        .send()
        .await
        .unwrap();
    assert_eq!(again.status(), StatusCode::NOT_MODIFIED);
    let missing = get_json(addrs.url("/studio/nothing.js")).await;
    assert_eq!(missing["type"], "not_found");
    let model = http().get(addrs.url("/v1/model")).send().await.unwrap();
    assert_eq!(model.status(), StatusCode::UNAUTHORIZED);
    keyed.stop(Duration::from_secs(5)).await.unwrap();

    let off = common::start_server(
        bundle,
        ApiConfig {
            studio: false,
            ..ApiConfig::default()
        },
    )
    .await;
    let addrs = Addrs::of(&off);
    for path in ["/", "/studio/studio.js"] {
        let r = http().get(addrs.url(path)).send().await.unwrap();
        assert_eq!(r.status(), StatusCode::NOT_FOUND, "{path}");
        let body: Value = r.json().await.unwrap();
        assert_eq!(body["type"], "not_found", "{path}");
    }
    assert_eq!(
        http()
            .get(addrs.url("/healthz"))
            .send()
            .await
            .unwrap()
            .status(),
        StatusCode::OK
    );
    off.stop(Duration::from_secs(5)).await.unwrap();
}

/// `formats: ["bvh", "glb", "glb_bones"]` put the files in the JSON (BVH text, glb as
/// base64); `?format=` and the Accept header return the file itself, byte for byte the
/// same; gRPC carries the same bytes. The files' content is checked by the Python end
/// to end tests (pmg.bvh, Blender, the Khronos validator).
#[tokio::test(flavor = "multi_thread")]
async fn files_in_json_as_downloads_and_over_grpc() {
    use base64::Engine as _;
    let addrs = server();
    let mut req = request(24);
    req["seed"] = json!(3);
    req["formats"] = json!(["bvh", "glb", "glb_bones"]);
    let (status, _, body) = generate(addrs, &req).await;
    assert_eq!(status, StatusCode::OK, "{body}");
    let sample = &body["samples"][0];
    assert!(sample.get("joints").is_none() && sample.get("rotations").is_none());
    let bvh = sample["bvh"].as_str().unwrap().to_owned();
    assert!(
        bvh.starts_with("HIERARCHY\nROOT Hips\n")
            && bvh.contains("Frames: 24\nFrame Time: 0.050000\n")
    );
    let b64 = base64::engine::general_purpose::STANDARD;
    let glb = b64.decode(sample["glb"].as_str().unwrap()).unwrap();
    let bones = b64.decode(sample["glb_bones"].as_str().unwrap()).unwrap();
    assert_eq!(&glb[..4], b"glTF");
    assert!(bones.len() < glb.len(), "no mesh, smaller file");

    req["formats"] = json!(null);
    for (query, accept, media, want) in [
        ("?format=bvh", None, "application/x-bvh", bvh.as_bytes()),
        (
            "",
            Some("application/x-bvh"),
            "application/x-bvh",
            bvh.as_bytes(),
        ),
        ("?format=glb", None, "model/gltf-binary", &glb[..]),
        ("", Some("model/gltf-binary"), "model/gltf-binary", &glb[..]),
        ("?format=glb_bones", None, "model/gltf-binary", &bones[..]),
    ] {
        let mut call = http()
            .post(addrs.url(&format!("/v1/generate{query}")))
            .json(&req);
        if let Some(a) = accept {
            call = call.header("accept", a);
        }
        let r = call.send().await.unwrap();
        assert_eq!(r.status(), StatusCode::OK, "{query} {accept:?}");
        assert_eq!(r.headers()["content-type"], media);
        let disposition = r.headers()["content-disposition"]
            .to_str()
            .unwrap()
            .to_owned();
        assert!(
            disposition.starts_with("attachment; filename=\"pmg-3."),
            "{disposition}"
        );
        assert_eq!(&r.bytes().await.unwrap()[..], want, "{query} {accept:?}");
    }

    for (query, extra, field, rule) in [
        (
            "?format=fbx",
            json!({}),
            "format",
            "must be one of \"bvh\", \"glb\", \"glb_bones\"",
        ),
        ("?fmt=bvh", json!({}), "fmt", "unknown query parameter"),
        (
            "?format=bvh",
            json!({"samples": 2}),
            "samples",
            "samples must be 1",
        ),
    ] {
        let mut body = req.clone();
        for (k, v) in extra.as_object().unwrap() {
            body[k] = v.clone();
        }
        let r = http()
            .post(addrs.url(&format!("/v1/generate{query}")))
            .json(&body)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::BAD_REQUEST, "{query}");
        let err: Value = r.json().await.unwrap();
        assert_eq!(err["field"], field, "{err}");
        assert!(err["error"].as_str().unwrap().contains(rule), "{err}");
    }

    let mut client = common::grpc_client(addrs.grpc).await;
    let mut g = common::grpc_request(24);
    g.seed = Some(3);
    g.formats = vec!["bvh".into(), "glb".into(), "glb_bones".into()];
    let reply = client.generate(g).await.unwrap().into_inner();
    let s = &reply.samples[0];
    assert!(s.joints.is_empty() && s.rotations.is_empty());
    assert_eq!(
        (s.bvh.as_slice(), s.glb.as_slice(), s.glb_bones.as_slice()),
        (bvh.as_bytes(), &glb[..], &bones[..])
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn the_self_check_runs_from_three_keyframes_and_reports_its_trust() {
    let addrs = server();
    let mut req = request(48);
    req["keyframes"] = json!(common::golden_keyframes());
    assert_eq!(req["keyframes"].as_array().unwrap().len(), 3);
    req["samples"] = json!(2);
    let count = |text: &str| common::metric(text, "pmg_self_check_trust_count", &[]);
    let before = count(&common::metrics_text(addrs).await);
    let (status, _, checked) = generate(addrs, &req).await;
    assert_eq!(status, StatusCode::OK, "{checked}");
    // one observation per checked sample (other tests share the server: at least)
    assert!(count(&common::metrics_text(addrs).await) >= before + 2.0);
    req["self_check"] = json!(false);
    let (status, _, plain) = generate(addrs, &req).await;
    assert_eq!(status, StatusCode::OK, "{plain}");
    for (c, p) in checked["samples"]
        .as_array()
        .unwrap()
        .iter()
        .zip(plain["samples"].as_array().unwrap())
    {
        let trust = c["trust"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&trust), "{trust}");
        assert_eq!(p["trust"], json!(1.0), "self_check: false");
        assert!(c["keyframes"]
            .as_array()
            .unwrap()
            .iter()
            .all(|r| r["max_joint_error"].as_f64().unwrap() < 1e-4));
        // the same noise: the motions differ only by the trust's move
        if trust < 1.0 {
            assert_ne!(c["joints"], p["joints"]);
        } else {
            assert_eq!(c["joints"], p["joints"]);
        }
    }
    // two keyframes: nothing to hide
    let (status, _, two) = generate(addrs, &request(24)).await;
    assert_eq!(status, StatusCode::OK, "{two}");
    assert_eq!(two["samples"][0]["trust"], json!(1.0));
}
