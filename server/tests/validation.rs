//! One test per request rule, through the real HTTP server: the status, the
//! `field` of the error body, and that the message names the rule. A few
//! rules are also checked through gRPC (INVALID_ARGUMENT), including the
//! non-finite coordinates that only protobuf can carry.

mod common;

use common::{flat_pose, generate, pose, request, server};
use pmg_server::api::grpc::proto;
use reqwest::StatusCode;
use serde_json::{json, Value};

/// Sends `body`; asserts the status, `type`, `field` and that `error` contains `rule`.
async fn refused_raw(body: Value, status: StatusCode, kind: &str, field: Option<&str>, rule: &str) {
    let (got, _, error) = generate(server(), &body).await;
    assert_eq!(got, status, "{error}");
    assert_eq!(error["type"], kind, "{error}");
    assert_eq!(
        error["field"],
        field.map_or(Value::Null, |f| json!(f)),
        "{error}"
    );
    let message = error["error"].as_str().expect("error is a string");
    assert!(
        message.contains(rule),
        "message {message:?} does not name {rule:?}"
    );
}

/// A 400 `invalid_request` on `field`.
async fn refused(body: Value, field: &str, rule: &str) {
    refused_raw(
        body,
        StatusCode::BAD_REQUEST,
        "invalid_request",
        Some(field),
        rule,
    )
    .await
}

fn with(mut body: Value, key: &str, value: Value) -> Value {
    body[key] = value;
    body
}

fn keyframe_pose(joints: Value) -> Value {
    with(
        request(40),
        "keyframes",
        json!([{"frame": 10, "joints": joints}]),
    )
}

fn edited_pose(edit: impl FnOnce(&mut Vec<Value>)) -> Value {
    let mut joints = pose().as_array().unwrap().clone();
    edit(&mut joints);
    Value::Array(joints)
}

// text

#[tokio::test(flavor = "multi_thread")]
async fn text_must_not_be_empty() {
    refused(
        with(request(40), "text", json!("  \t ")),
        "text",
        "must not be empty",
    )
    .await;
}

#[tokio::test(flavor = "multi_thread")]
async fn text_must_fit_the_token_limit() {
    let long = vec!["walk"; 40].join(" ");
    // 40 words + the two special tokens: the count is reported.
    refused(
        with(request(40), "text", json!(long)),
        "text",
        "42 tokens long",
    )
    .await;
    refused(
        with(request(40), "text", json!(vec!["walk"; 40].join(" "))),
        "text",
        "at most 32 (max_tokens)",
    )
    .await;
}

// frames

#[tokio::test(flavor = "multi_thread")]
async fn frames_below_min_frames() {
    let body = json!({"text": "walk", "frames": 15});
    refused(body, "frames", "frames must be in 16..=2400").await;
}

#[tokio::test(flavor = "multi_thread")]
async fn frames_above_the_timeline_limit() {
    let body = json!({"text": "walk", "frames": 2401});
    refused(body, "frames", "frames must be in 16..=2400").await;
}

// timelines

#[tokio::test(flavor = "multi_thread")]
async fn timeline_rules() {
    let seg = |text: &str, frames: i64| json!({"text": text, "frames": frames});
    refused(json!({"timeline": []}), "timeline", "1..=64 segments").await;
    refused(
        json!({"timeline": [seg("walk", 10), seg("run", 50)]}),
        "timeline[0].frames",
        "must be in 16..=2400",
    )
    .await;
    refused(
        json!({"timeline": [seg("walk", 50), seg("run", 0)]}),
        "timeline[1].frames",
        "must be in 1..=2400",
    )
    .await;
    refused(
        json!({"timeline": [seg("walk", 50), seg(" ", 20)]}),
        "timeline[1].text",
        "must not be empty",
    )
    .await;
    refused(
        json!({"timeline": [seg("walk", 2000), seg("run", 401)]}),
        "timeline",
        "add up to 2401",
    )
    .await;
    refused(
        json!({"text": "walk", "timeline": [seg("walk", 50)]}),
        "text",
        "not both",
    )
    .await;
    refused(
        json!({"frames": 51, "timeline": [seg("walk", 50)]}),
        "frames",
        "sum of the timeline's frames (50)",
    )
    .await;
    refused(
        json!({"timeline": [seg("walk", 50), seg("run", 10)], "keyframes": [{"frame": 60, "joints": pose()}]}),
        "keyframes[0].frame",
        "must be in 0..60",
    )
    .await;
    refused_raw(
        json!({"timeline": [{"text": "walk"}]}),
        StatusCode::UNPROCESSABLE_ENTITY,
        "schema_mismatch",
        Some("timeline[0].frames"),
        "missing field `frames`",
    )
    .await;
}

// keyframes

#[tokio::test(flavor = "multi_thread")]
async fn keyframe_frame_must_be_below_frames() {
    let body = with(
        request(40),
        "keyframes",
        json!([{"frame": 40, "joints": pose()}]),
    );
    refused(body, "keyframes[0].frame", "must be in 0..40").await;
}

#[tokio::test(flavor = "multi_thread")]
async fn keyframe_frame_must_not_be_negative() {
    let body = with(
        request(40),
        "keyframes",
        json!([{"frame": -1, "joints": pose()}]),
    );
    refused(body, "keyframes[0].frame", "must be in 0..40").await;
}

#[tokio::test(flavor = "multi_thread")]
async fn keyframe_frames_must_be_unique() {
    let body = with(
        request(40),
        "keyframes",
        json!([{"frame": 3, "joints": pose()}, {"frame": 9, "joints": pose()}, {"frame": 3, "joints": pose()}]),
    );
    refused(body, "keyframes[2].frame", "must be unique").await;
}

#[tokio::test(flavor = "multi_thread")]
async fn keyframe_needs_22_joints() {
    let body = keyframe_pose(edited_pose(|j| {
        j.pop();
    }));
    refused(body, "keyframes[0].joints", "must have 22 joints").await;
}

#[tokio::test(flavor = "multi_thread")]
async fn keyframe_joint_needs_3_coordinates() {
    let body = keyframe_pose(edited_pose(|j| j[5] = json!([0.1, 0.2])));
    refused(body, "keyframes[0].joints[5]", "must have 3 coordinates").await;
}

#[tokio::test(flavor = "multi_thread")]
async fn keyframe_coordinates_are_bounded() {
    // Shift the whole pose so that only the magnitude rule can fire.
    let body = keyframe_pose(edited_pose(|joints| {
        for j in joints.iter_mut() {
            j[0] = json!(j[0].as_f64().unwrap() + 1500.0);
        }
    }));
    refused(body, "keyframes[0].joints[0]", "|value| <= 1000").await;
}

#[tokio::test(flavor = "multi_thread")]
async fn keyframe_joints_stay_near_the_root() {
    let body = keyframe_pose(edited_pose(|j| {
        j[15][1] = json!(j[0][1].as_f64().unwrap() + 6.0)
    }));
    refused(
        body,
        "keyframes[0].joints",
        "within 5 m of the root (joint 0)",
    )
    .await;
}

#[tokio::test(flavor = "multi_thread")]
async fn keyframe_needs_a_facing_direction() {
    let column: Vec<Value> = (0..22)
        .map(|j| json!([0.0, 0.05 * j as f64, 0.0]))
        .collect();
    refused(
        keyframe_pose(json!(column)),
        "keyframes[0].joints",
        "no facing direction",
    )
    .await;
}

// options

#[tokio::test(flavor = "multi_thread")]
async fn stages_in_range() {
    refused(
        with(request(40), "stages", json!(0)),
        "stages",
        "stages must be in 1..=8",
    )
    .await;
    refused(
        with(request(40), "stages", json!(9)),
        "stages",
        "stages must be in 1..=8",
    )
    .await;
}

#[tokio::test(flavor = "multi_thread")]
async fn steps_in_range() {
    refused(
        with(request(40), "steps", json!(0)),
        "steps",
        "steps must be in 1..=50",
    )
    .await;
    refused(
        with(request(40), "steps", json!(51)),
        "steps",
        "steps must be in 1..=50",
    )
    .await;
}

#[tokio::test(flavor = "multi_thread")]
async fn guidance_in_range() {
    refused(
        with(request(40), "guidance", json!(10.01)),
        "guidance",
        "in 0..=10",
    )
    .await;
    refused(
        with(request(40), "guidance", json!(-1)),
        "guidance",
        "in 0..=10",
    )
    .await;
}

#[tokio::test(flavor = "multi_thread")]
async fn samples_in_range() {
    refused(
        with(request(40), "samples", json!(0)),
        "samples",
        "samples must be in 1..=8",
    )
    .await;
    refused(
        with(request(40), "samples", json!(9)),
        "samples",
        "samples must be in 1..=8",
    )
    .await;
}

#[tokio::test(flavor = "multi_thread")]
async fn formats_are_known_and_distinct() {
    refused(
        with(request(40), "formats", json!(["fbx"])),
        "formats[0]",
        "must be one of",
    )
    .await;
    refused(
        with(request(40), "formats", json!([])),
        "formats",
        "at least one",
    )
    .await;
    refused(
        with(request(40), "formats", json!(["joints", "joints"])),
        "formats[1]",
        "listed twice",
    )
    .await;
}

// the JSON itself

#[tokio::test(flavor = "multi_thread")]
async fn unknown_fields_are_refused() {
    let body = with(request(40), "temperature", json!(0.7));
    refused_raw(
        body,
        StatusCode::UNPROCESSABLE_ENTITY,
        "schema_mismatch",
        Some("temperature"),
        "unknown field `temperature`",
    )
    .await;
    let body = with(
        request(40),
        "keyframes",
        json!([{"frame": 1, "joints": pose(), "weight": 1}]),
    );
    refused_raw(
        body,
        StatusCode::UNPROCESSABLE_ENTITY,
        "schema_mismatch",
        Some("keyframes[0].weight"),
        "unknown field `weight`",
    )
    .await;
}

#[tokio::test(flavor = "multi_thread")]
async fn missing_fields_are_named() {
    let body = json!({"frames": 40});
    refused_raw(
        body,
        StatusCode::UNPROCESSABLE_ENTITY,
        "schema_mismatch",
        Some("text"),
        "missing field `text`",
    )
    .await;
    let body = with(request(40), "keyframes", json!([{"frame": 1}]));
    refused_raw(
        body,
        StatusCode::UNPROCESSABLE_ENTITY,
        "schema_mismatch",
        Some("keyframes[0].joints"),
        "missing field `joints`",
    )
    .await;
}

#[tokio::test(flavor = "multi_thread")]
async fn wrong_types_are_named() {
    refused_raw(
        with(request(40), "frames", json!("40")),
        StatusCode::UNPROCESSABLE_ENTITY,
        "schema_mismatch",
        Some("frames"),
        "invalid type: string",
    )
    .await;
    refused_raw(
        with(request(40), "seed", json!(-5)),
        StatusCode::UNPROCESSABLE_ENTITY,
        "schema_mismatch",
        Some("seed"),
        "invalid value: integer `-5`",
    )
    .await;
    for switch in ["foot_lock", "self_check"] {
        refused_raw(
            with(request(40), switch, json!("yes")),
            StatusCode::UNPROCESSABLE_ENTITY,
            "schema_mismatch",
            Some(switch),
            "expected a boolean",
        )
        .await;
    }
    let bad_pose = keyframe_pose(edited_pose(|j| j[2][1] = json!("high")));
    refused_raw(
        bad_pose,
        StatusCode::UNPROCESSABLE_ENTITY,
        "schema_mismatch",
        Some("keyframes[0].joints[2][1]"),
        "invalid type: string",
    )
    .await;
    refused_raw(
        json!(["walk", 40]),
        StatusCode::UNPROCESSABLE_ENTITY,
        "schema_mismatch",
        None,
        "must be a JSON object",
    )
    .await;
}

#[tokio::test(flavor = "multi_thread")]
async fn malformed_json_is_400() {
    let response = common::http()
        .post(server().url("/v1/generate"))
        .header("content-type", "application/json")
        .body(r#"{"text": "walk", "frames": 40"#)
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), StatusCode::BAD_REQUEST);
    let body: Value = response.json().await.unwrap();
    assert_eq!(body["type"], "malformed_json");
    assert_eq!(body["field"], Value::Null);
    assert!(body["error"].as_str().unwrap().contains("EOF"), "{body}");
}

// the same rules over gRPC

async fn grpc_refused(request: proto::GenerateRequest, field: &str, rule: &str) {
    let mut client = common::grpc_client(server().grpc).await;
    let status = client.generate(request).await.expect_err("refused");
    assert_eq!(status.code(), tonic::Code::InvalidArgument, "{status:?}");
    assert_eq!(
        status
            .metadata()
            .get("pmg-error-field")
            .and_then(|v| v.to_str().ok()),
        Some(field)
    );
    assert_eq!(
        status.metadata().get("pmg-error-type").unwrap(),
        "invalid_request"
    );
    assert!(
        status.message().contains(rule),
        "{:?} does not name {rule:?}",
        status.message()
    );
}

fn grpc_request(keyframe: Vec<f32>) -> proto::GenerateRequest {
    proto::GenerateRequest {
        text: "walk".into(),
        frames: 40,
        keyframes: vec![proto::Keyframe {
            frame: 5,
            joints: keyframe,
        }],
        ..Default::default()
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn grpc_frames_rule() {
    let mut req = grpc_request(flat_pose());
    req.frames = 0;
    grpc_refused(req, "frames", "frames must be in 16..=2400").await;
}

#[tokio::test(flavor = "multi_thread")]
async fn grpc_timeline_rules() {
    let mut req = grpc_request(flat_pose());
    req.text = String::new();
    req.frames = 0;
    req.timeline = vec![
        proto::Segment {
            text: "walk".into(),
            frames: 50,
        },
        proto::Segment {
            text: String::new(),
            frames: 20,
        },
    ];
    grpc_refused(req.clone(), "timeline[1].text", "must not be empty").await;
    req.text = "walk".into();
    grpc_refused(req, "text", "not both").await;
}

#[tokio::test(flavor = "multi_thread")]
async fn grpc_pose_needs_66_values() {
    let mut pose = flat_pose();
    pose.pop();
    grpc_refused(
        grpc_request(pose),
        "keyframes[0].joints",
        "must have 66 values",
    )
    .await;
}

#[tokio::test(flavor = "multi_thread")]
async fn grpc_coordinates_must_be_finite() {
    let mut pose = flat_pose();
    pose[7] = f32::NAN;
    grpc_refused(
        grpc_request(pose),
        "keyframes[0].joints[2]",
        "must be finite",
    )
    .await;
}

#[tokio::test(flavor = "multi_thread")]
async fn grpc_guidance_must_be_a_number() {
    let mut req = grpc_request(flat_pose());
    req.guidance = Some(f32::INFINITY);
    grpc_refused(req, "guidance", "in 0..=10").await;
}
