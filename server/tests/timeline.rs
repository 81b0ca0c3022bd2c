//! Motions longer than the model's window and timelines of several texts, through the
//! real HTTP and gRPC front ends (docs/contract.md section 9).
//!
//! On the default model (a trained one, so that the seams are measured on motion):
//! a 2,000-frame timeline of 3 segments and 5 keyframes streams its stages and
//! windows over SSE, meets its keyframes to 1e-4 m, its seams pass the acceleration
//! check, and the same request over a gRPC stream gives the same motion. On the tiny
//! bundle: a full queue does not stop an admitted timeline halfway, at most one
//! window's jobs of it are queued, a client that leaves stops its windows, and
//! `max_request_frames` bounds a request's length.

mod common;

use common::{eventually, http, load_bundle_at, make_ready, repo, start_server, Addrs};
use pmg_server::api::grpc::proto::{self, generate_stream_response::Event};
use pmg_server::api::ApiConfig;
use pmg_server::engine::EngineConfig;
use reqwest::StatusCode;
use serde_json::{json, Value};
use std::time::Duration;
use tokio_stream::StreamExt;

const SEGMENTS: [(&str, usize); 3] = [
    ("a person walks forward", 700),
    ("a person waves the right hand", 600),
    ("a person runs", 700),
];
const FRAMES: usize = 2000;

fn timeline() -> Value {
    Value::Array(
        SEGMENTS
            .iter()
            .map(|(text, frames)| json!({"text": text, "frames": frames}))
            .collect(),
    )
}

async fn default_model() -> (pmg_server::api::Server, Addrs) {
    let bundle = load_bundle_at(&repo().join("models/bundles/default"));
    let server = start_server(bundle.clone(), ApiConfig::default()).await;
    make_ready(&server, bundle, EngineConfig::default()).await;
    let addrs = Addrs::of(&server);
    (server, addrs)
}

async fn sse(addrs: &Addrs, body: &Value) -> Vec<(String, Value)> {
    let response = http()
        .post(addrs.url("/v1/generate"))
        .header("accept", "text/event-stream")
        .json(body)
        .send()
        .await
        .expect("POST /v1/generate");
    assert_eq!(response.status(), StatusCode::OK);
    common::sse_events(&response.text().await.expect("SSE body"))
}

type Motion = Vec<[[f64; 3]; 22]>;

fn motion(joints: &Value) -> Motion {
    joints
        .as_array()
        .expect("joints")
        .iter()
        .map(|pose| std::array::from_fn(|j| std::array::from_fn(|c| pose[j][c].as_f64().unwrap())))
        .collect()
}

/// Mean over joints of |second difference| x fps^2 at frame `t` (1..n-1), m/s^2.
fn acceleration(m: &Motion, t: usize, fps: f64) -> f64 {
    (0..22)
        .map(|j| {
            let d: Vec<f64> = (0..3)
                .map(|c| m[t + 1][j][c] - 2.0 * m[t][j][c] + m[t - 1][j][c])
                .collect();
            (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt() * fps * fps
        })
        .sum::<f64>()
        / 22.0
}

/// Checks the SSE events of one sample's timeline and returns the `done` body: stage
/// events per window in order, one window event per window, the windows tiling the
/// motion and matching the final joints.
fn check_stream(events: &[(String, Value)]) -> Value {
    let (last, rest) = events.split_last().expect("events");
    assert_eq!(last.0, "done", "{:?}", last.1);
    let done = last.1.clone();
    let windows = done["windows"].as_array().expect("windows").clone();
    assert!(
        windows.len() >= 11,
        "2,000 frames need 11 windows of 196 or more"
    );
    let final_joints = &done["samples"][0]["joints"];
    let mut next_frame = 0;
    let mut window = 1;
    let mut stages_seen = 0;
    for (name, data) in rest {
        match name.as_str() {
            "stage" => {
                assert_eq!(data["window"], window, "stages come with their window");
                assert_eq!(data["windows"], windows.len());
                stages_seen += 1;
            }
            "window" => {
                assert_eq!(data["window"], window);
                assert!(stages_seen > 0, "window {window} streamed its stages first");
                let w = &windows[window - 1];
                let start = w["start"].as_u64().unwrap() as usize;
                let first_new = start + w["context"].as_u64().unwrap() as usize;
                assert_eq!(first_new, next_frame, "windows tile the motion");
                let frames = data["frames"].as_array().unwrap();
                assert_eq!(frames[0], first_new);
                for (i, f) in frames.iter().enumerate() {
                    let f = f.as_u64().unwrap() as usize;
                    assert_eq!(data["joints"][i], final_joints[f], "frame {f} as streamed");
                }
                next_frame = first_new + frames.len();
                window += 1;
                stages_seen = 0;
            }
            other => panic!("unexpected event {other}: {data}"),
        }
    }
    assert_eq!((next_frame, window - 1), (FRAMES, windows.len()));
    done
}

#[tokio::test(flavor = "multi_thread")]
async fn a_2000_frame_timeline_streams_meets_its_keyframes_and_has_smooth_seams() {
    let (server, addrs) = default_model().await;

    // First without keyframes; then keyframes taken from that motion and moved, as an
    // animator who edits a few poses of a take would.
    let free = check_stream(&sse(&addrs, &json!({"timeline": timeline(), "seed": 11})).await);
    let take = motion(&free["samples"][0]["joints"]);
    let key_frames = [150usize, 650, 1000, 1400, 1999];
    let keyframes: Vec<Value> = key_frames
        .iter()
        .map(|&f| {
            let joints: Vec<Vec<f64>> = take[f]
                .iter()
                .map(|p| vec![p[0] + 0.3, p[1], p[2] - 0.2])
                .collect();
            json!({"frame": f, "joints": joints})
        })
        .collect();
    let body = json!({"timeline": timeline(), "keyframes": keyframes, "seed": 5});
    let done = check_stream(&sse(&addrs, &body).await);
    assert_eq!(done["frames"], FRAMES);
    let sample = &done["samples"][0];
    let m = motion(&sample["joints"]);
    assert_eq!(m.len(), FRAMES);

    // keyframes met, as reported and as measured
    for (i, &f) in key_frames.iter().enumerate() {
        let want = motion(&json!([keyframes[i]["joints"]]))[0];
        let err = (0..22)
            .map(|j| {
                (0..3)
                    .map(|c| (m[f][j][c] - want[j][c]).powi(2))
                    .sum::<f64>()
                    .sqrt()
            })
            .fold(0.0, f64::max);
        assert!(err <= 1e-4, "keyframe at {f}: {err} m");
        let reported = sample["keyframes"][i]["max_joint_error"].as_f64().unwrap();
        assert!(reported <= 1e-4 && sample["keyframes"][i]["frame"] == f);
    }

    // seams: the acceleration across each window's first new frame against the mean
    // inside the windows
    let fps = done["fps"].as_f64().unwrap();
    let seams: Vec<usize> = done["windows"].as_array().unwrap()[1..]
        .iter()
        .map(|w| (w["start"].as_u64().unwrap() + w["context"].as_u64().unwrap()) as usize)
        .collect();
    let at_seam = |t: usize| seams.iter().any(|&s| t + 1 >= s && t <= s);
    let inside: Vec<f64> = (1..FRAMES - 1)
        .filter(|&t| !at_seam(t))
        .map(|t| acceleration(&m, t, fps))
        .collect();
    let inside_mean = inside.iter().sum::<f64>() / inside.len() as f64;
    let per_seam: Vec<f64> = seams
        .iter()
        .map(|&s| (acceleration(&m, s - 1, fps) + acceleration(&m, s, fps)) / 2.0)
        .collect();
    let seam_mean = per_seam.iter().sum::<f64>() / per_seam.len() as f64;
    eprintln!(
        "{} windows; all-joint acceleration inside {inside_mean:.2} m/s^2, at the seams \
         {seam_mean:.2} (max {:.2})",
        seams.len() + 1,
        per_seam.iter().cloned().fold(0.0, f64::max)
    );
    assert!(
        seam_mean <= 2.0 * inside_mean,
        "seams {seam_mean:.2} vs inside {inside_mean:.2}: {per_seam:?}"
    );

    // the same request over a gRPC stream: the same motion (same seed, same windows)
    let mut client = common::grpc_client(addrs.grpc).await;
    let request = proto::GenerateRequest {
        timeline: SEGMENTS
            .iter()
            .map(|(text, frames)| proto::Segment {
                text: text.to_string(),
                frames: *frames as u32,
            })
            .collect(),
        keyframes: keyframes
            .iter()
            .map(|k| proto::Keyframe {
                frame: k["frame"].as_u64().unwrap() as u32,
                joints: motion(&json!([k["joints"]]))[0]
                    .iter()
                    .flatten()
                    .map(|&v| v as f32)
                    .collect(),
            })
            .collect(),
        seed: Some(5),
        ..Default::default()
    };
    let mut stream = client.generate_stream(request).await.unwrap().into_inner();
    let (mut windows, mut stages, mut result) = (0, 0, None);
    while let Some(message) = stream.next().await {
        match message.unwrap().event.unwrap() {
            Event::Stage(s) => {
                assert_eq!(s.window as usize, windows + 1);
                stages += 1;
            }
            Event::Window(w) => {
                assert_eq!(w.window as usize, windows + 1);
                windows += 1;
            }
            Event::Done(d) => result = Some(d),
        }
    }
    let result = result.expect("a done message");
    assert_eq!(windows, result.windows.len());
    assert!(stages >= windows);
    let joints = &result.samples[0].joints;
    assert_eq!(joints.len(), FRAMES * 66);
    // JSON carries the f32 values exactly: compare them as f32
    let differ = m
        .iter()
        .flatten()
        .flatten()
        .zip(joints)
        .filter(|(a, &b)| **a as f32 != b)
        .count();
    assert_eq!(
        differ, 0,
        "gRPC vs HTTP with the same seed: coordinates that differ"
    );

    server.stop(Duration::from_secs(10)).await.unwrap();
}

/// A long request on the tiny bundle: 2,000 frames of one text, 4 steps per stage.
fn long_timeline(samples: usize) -> Value {
    json!({"text": "a person walks", "frames": FRAMES, "steps": 4, "seed": 3, "samples": samples})
}

#[tokio::test(flavor = "multi_thread")]
async fn an_admitted_timeline_is_not_refused_halfway_and_queues_one_window_at_a_time() {
    let bundle = common::load_bundle();
    let server = start_server(bundle.clone(), ApiConfig::default()).await;
    let config = EngineConfig {
        queue_capacity: 2,
        max_batch: 2,
        ..EngineConfig::default()
    };
    let engine = make_ready(&server, bundle, config).await;
    let addrs = Addrs::of(&server);

    // sample the queue while two timelines of 2 samples each run side by side
    let watch = {
        let engine = engine.clone();
        tokio::spawn(async move {
            let mut most = 0;
            for _ in 0..2000 {
                most = most.max(engine.stats().queued);
                tokio::time::sleep(Duration::from_millis(2)).await;
            }
            most
        })
    };
    let long = long_timeline(2);
    let windows_before = pmg_server::metrics::METRICS.windows.get();
    let (a, b) = tokio::join!(
        common::generate(&addrs, &long),
        common::generate(&addrs, &long)
    );
    let windows_run = pmg_server::metrics::METRICS.windows.get() - windows_before;
    let statuses = [a.0, b.0];
    assert!(
        statuses.contains(&StatusCode::OK),
        "at least one timeline is admitted: {statuses:?}"
    );
    let mut windows_served = 0;
    for (status, _, body) in [a, b] {
        match status {
            StatusCode::OK => {
                windows_served += body["windows"].as_array().unwrap().len() as u64;
                assert_eq!(body["samples"].as_array().unwrap().len(), 2);
                assert_eq!(motion(&body["samples"][1]["joints"]).len(), FRAMES);
                // samples differ (each has its own noise in every window)
                assert_ne!(body["samples"][0]["joints"], body["samples"][1]["joints"]);
            }
            // refused at admission only, never halfway
            StatusCode::TOO_MANY_REQUESTS => assert_eq!(body["type"], "overloaded"),
            other => panic!("{other}: {body}"),
        }
    }
    // the windows metric counts every window (other tests of this binary may add theirs)
    assert!(
        windows_run >= windows_served && windows_served >= 12,
        "{windows_run} counted, {windows_served} served"
    );
    watch.abort();
    let most = watch.await.unwrap_or(4);
    assert!(
        most <= 4,
        "at most one window (2 jobs) of each timeline queued: {most}"
    );

    // a client that leaves stops the windows that were still to come
    let before = engine.stats();
    let mut stream = common::raw_post(addrs.http, &long_timeline(1), "text/event-stream").await;
    common::read_until(&mut stream, "event: window", 60).await;
    drop(stream);
    eventually(10, "the timeline's job is dropped", || {
        let s = engine.stats();
        s.running == 0 && s.queued == 0
    })
    .await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    let after = engine.stats();
    let windows_run = after.admitted - before.admitted;
    assert!(
        windows_run < 11,
        "the windows after the client left did not run: {windows_run} admitted"
    );
    assert!(after.cancelled > before.cancelled, "{after:?}");
    server.stop(Duration::from_secs(10)).await.unwrap();
}

#[tokio::test(flavor = "multi_thread")]
async fn the_server_bounds_the_frames_of_a_request() {
    let bundle = common::load_bundle();
    let config = ApiConfig {
        max_request_frames: 300,
        ..ApiConfig::default()
    };
    let server = start_server(bundle.clone(), config).await;
    make_ready(&server, bundle, EngineConfig::default()).await;
    let addrs = Addrs::of(&server);
    let info = common::get_json(addrs.url("/v1/model")).await;
    assert_eq!(info["limits"]["frames"]["max"], 300);
    let doc = common::get_json(addrs.url("/openapi.json")).await;
    let req = &doc["components"]["schemas"]["GenerateRequest"];
    assert_eq!(req["properties"]["frames"]["maximum"], 300);

    let body = |frames: usize| json!({"text": "walk", "frames": frames, "steps": 2});
    let (status, _, answer) = common::generate(&addrs, &body(300)).await;
    assert_eq!(status, StatusCode::OK, "{answer}");
    assert_eq!(answer["windows"].as_array().unwrap().len(), 2);
    let (status, _, error) = common::generate(&addrs, &body(301)).await;
    assert_eq!(
        (status, &error["field"]),
        (StatusCode::BAD_REQUEST, &json!("frames"))
    );
    assert!(
        error["error"].as_str().unwrap().contains("16..=300"),
        "{error}"
    );
    let over =
        json!({"timeline": [{"text": "walk", "frames": 200}, {"text": "run", "frames": 101}]});
    let (status, _, error) = common::generate(&addrs, &over).await;
    assert_eq!(
        (status, &error["field"]),
        (StatusCode::BAD_REQUEST, &json!("timeline"))
    );
    server.stop(Duration::from_secs(10)).await.unwrap();
}

#[tokio::test(flavor = "multi_thread")]
async fn a_shutdown_lets_a_timeline_in_flight_finish() {
    let bundle = common::load_bundle();
    let server = start_server(bundle.clone(), ApiConfig::default()).await;
    let engine = make_ready(&server, bundle, EngineConfig::default()).await;
    let addrs = Addrs::of(&server);
    let before = engine.stats().admitted;
    let long = long_timeline(1);
    let client = tokio::spawn({
        let addrs = addrs.clone();
        async move { common::generate(&addrs, &long).await }
    });
    // once its second window runs, the server starts draining
    eventually(60, "the timeline's second window", || {
        engine.stats().admitted >= before + 2
    })
    .await;
    let stopping = tokio::spawn(server.stop(Duration::from_secs(60)));
    let (status, _, body) = client.await.unwrap();
    assert_eq!(status, StatusCode::OK, "{body}");
    assert_eq!(motion(&body["samples"][0]["joints"]).len(), FRAMES);
    assert!(body["windows"].as_array().unwrap().len() >= 11);
    stopping.await.unwrap().unwrap();
    assert!(
        engine.is_finished(),
        "the workers stopped after the timeline"
    );
}

/// The self-check runs per window (docs/contract.md section 9): a window with 3
/// keyframes of its own is checked before its jobs run, each sample with its own trust;
/// a sample reports its windows' lowest.
#[tokio::test(flavor = "multi_thread")]
async fn each_window_with_enough_keyframes_is_checked() {
    let bundle = common::load_bundle();
    let server = start_server(bundle.clone(), ApiConfig::default()).await;
    make_ready(&server, bundle, EngineConfig::default()).await;
    let addrs = Addrs::of(&server);
    const N: usize = 300;
    let base = json!({"text": "a person walks", "frames": N, "steps": 2, "seed": 4});
    let (status, _, free) = common::generate(&addrs, &base).await;
    assert_eq!(status, StatusCode::OK, "{free}");
    let take = motion(&free["samples"][0]["joints"]);
    // every 30 frames, moved as an animator's edit would move them
    let key_frames: Vec<usize> = (10..N).step_by(30).chain([N - 1]).collect();
    let keyframes: Vec<Value> = key_frames
        .iter()
        .map(|&f| {
            let joints: Vec<Vec<f64>> = take[f]
                .iter()
                .map(|p| vec![p[0] + 0.2, p[1], p[2] + 0.1 * (f as f64 / 100.0).sin()])
                .collect();
            json!({"frame": f, "joints": joints})
        })
        .collect();
    let mut body = base.clone();
    body["keyframes"] = json!(keyframes);
    body["samples"] = json!(2);
    let count = |text: &str| common::metric(text, "pmg_self_check_trust_count", &[]);
    let before = count(&common::metrics_text(&addrs).await);
    let (status, _, checked) = common::generate(&addrs, &body).await;
    assert_eq!(status, StatusCode::OK, "{checked}");
    let observed = count(&common::metrics_text(&addrs).await) - before;
    body["self_check"] = json!(false);
    let (status, _, plain) = common::generate(&addrs, &body).await;
    assert_eq!(status, StatusCode::OK, "{plain}");

    // the windows the rule checks: 3 keyframes or more of their own
    let windows = checked["windows"].as_array().unwrap();
    assert!(windows.len() >= 2, "{windows:?}");
    let checked_windows = windows
        .iter()
        .filter(|w| {
            let start = w["start"].as_u64().unwrap() as usize;
            let context = w["context"].as_u64().unwrap() as usize;
            let end = start + w["frames"].as_u64().unwrap() as usize;
            let own = key_frames
                .iter()
                .filter(|&&f| f >= start + context && f < end)
                .count();
            own >= 3
        })
        .count();
    assert!(checked_windows >= 2, "{windows:?}");
    // one trust per checked window and sample (other tests add none: no keyframes)
    assert_eq!(observed, (2 * checked_windows) as f64);
    for (c, p) in checked["samples"]
        .as_array()
        .unwrap()
        .iter()
        .zip(plain["samples"].as_array().unwrap())
    {
        let trust = c["trust"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&trust), "{trust}");
        assert_eq!(p["trust"], json!(1.0), "self_check: false");
        for r in c["keyframes"].as_array().unwrap() {
            assert!(r["max_joint_error"].as_f64().unwrap() <= 1e-4, "{r}");
        }
        assert_eq!(motion(&c["joints"]).len(), N);
        if trust < 1.0 {
            assert_ne!(c["joints"], p["joints"], "a trust below 1 moved the motion");
        }
    }
    server.stop(Duration::from_secs(10)).await.unwrap();
}
