//! Property-based fuzzing of request decoding and validation, both front ends (issue 13):
//! whatever bytes or values a client sends, `parse_json` / the protobuf decoder,
//! `body_from_proto` and `validate` never panic; every rejection is a 4xx (an
//! INVALID_ARGUMENT over gRPC) that names a field or says the body is malformed; every
//! acceptance is a request the engine can run (its own checks pass).
//!
//! Inputs: raw bytes; JSON documents built near the schema (the known keys with values of
//! every type, unknown keys, deep nesting, huge, negative and non-finite numbers, odd
//! strings, keyframes of every shape); protobuf messages with arbitrary field values, and
//! their encodings truncated or corrupted.
//!
//! Cases per property: `PMG_FUZZ_CASES` (default 32,768: about a minute for all of them in
//! the test command's debug build); `scripts/fuzz.sh` runs many more. Cases that ever
//! failed are kept by proptest in `tests/fuzz.proptest-regressions` (committed) and replayed
//! first.

use std::path::PathBuf;
use std::sync::OnceLock;

use proptest::prelude::*;
use proptest::test_runner::{Config, FileFailurePersistence};
use prost::Message;
use serde_json::{json, Map, Value};

use pmg_server::api::error::ApiError;
use pmg_server::api::grpc::{body_from_proto, proto};
use pmg_server::api::validate::{
    bundle_tokenizer, parse_json, validate, Limits, MAX_TIMELINE_FRAMES,
};
use pmg_server::bundle::{Bundle, LoadOptions};

mod common;

fn bundle() -> &'static Bundle {
    static B: OnceLock<Bundle> = OnceLock::new();
    B.get_or_init(|| {
        let dir: PathBuf = common::repo().join("models/bundles/tiny");
        // the tokenizer and the manifest are what validation reads; no graph is run
        Bundle::load_with(
            &dir,
            &LoadOptions {
                verify_hashes: false,
                check_graphs: false,
                ort_dylib: None,
            },
        )
        .expect("tiny bundle loads")
    })
}

fn config() -> Config {
    let cases = std::env::var("PMG_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(32_768);
    Config {
        cases,
        failure_persistence: Some(Box::new(FileFailurePersistence::WithSource(
            "proptest-regressions",
        ))),
        ..Config::default()
    }
}

/// The property every outcome must have.
fn check_outcome(result: Result<(), ApiError>) -> Result<(), TestCaseError> {
    let Err(e) = result else { return Ok(()) };
    let status = e.http_status();
    prop_assert!(status.is_client_error(), "{status} for {e:?}");
    prop_assert_eq!(e.grpc_code(), tonic::Code::InvalidArgument, "{:?}", e);
    match &e {
        ApiError::MalformedJson { message } => prop_assert!(message.contains("malformed")),
        ApiError::Invalid { field, message } | ApiError::Schema { field, message } => {
            let named = field.as_deref().is_some_and(|f| !f.is_empty());
            prop_assert!(
                named || message.contains("request body"),
                "no field named: {e:?}"
            );
            prop_assert!(!message.is_empty());
        }
        other => prop_assert!(false, "unexpected error kind {other:?}"),
    }
    Ok(())
}

/// Validate a parsed body with the tiny bundle's limits and tokenizer; an accepted one
/// must also pass the engine's own checks.
fn through_validation(body: pmg_server::api::validate::GenerateBody) -> Result<(), ApiError> {
    let b = bundle();
    let v = validate(body, &Limits::of(b), bundle_tokenizer(b))?;
    let req = &v.request;
    let (min, max) = (b.manifest.motion.min_frames, b.manifest.motion.max_frames);
    assert!(req.frames >= min && req.frames <= MAX_TIMELINE_FRAMES);
    assert_eq!(
        v.segments.iter().map(|s| s.frames).sum::<usize>(),
        req.frames
    );
    // the windows tile the motion, each fits the model (what the engine will check)
    let mut next = 0;
    for w in &v.windows {
        assert!(
            w.frames >= min && w.frames <= max && w.first_new() == next,
            "{w:?}"
        );
        next = w.end();
    }
    assert_eq!(next, req.frames);
    assert!(req.keyframes.iter().all(|k| k.frame < req.frames));
    assert!(req.guidance.is_finite() && req.samples >= 1 && req.stages >= 1 && req.steps >= 1);
    for k in &req.keyframes {
        assert!(k.joints.iter().flatten().all(|c| c.is_finite()));
    }
    Ok(())
}

fn json_bytes(bytes: &[u8]) -> Result<(), ApiError> {
    through_validation(parse_json(bytes)?)
}

// ---- strategies ------------------------------------------------------------------------

/// Numbers a client might send: small and huge, negative, fractional, and the spellings
/// serde_json accepts (it refuses NaN and Infinity, which arrive as strings or nulls).
fn number() -> impl Strategy<Value = Value> {
    prop_oneof![
        (-300i64..300).prop_map(Value::from),
        any::<i64>().prop_map(Value::from),
        any::<u64>().prop_map(Value::from),
        (-1e3f64..1e3).prop_map(Value::from),
        any::<f64>()
            .prop_map(|f| serde_json::Number::from_f64(f).map_or(Value::Null, Value::Number)),
        Just(json!(1e308)),
        Just(json!(-0.0)),
        Just(json!(5e-324)),
    ]
}

fn text() -> impl Strategy<Value = String> {
    prop_oneof![
        Just("a person walks forward".to_string()),
        "[a-z ]{0,40}",
        ".{0,20}",
        "\\PC{0,300}",
        Just(" \t\n ".to_string()),
        Just("walk ".repeat(60)),
        Just("\u{0}\u{feff}\u{202e}e\u{301}".to_string()),
    ]
}

fn scalar() -> impl Strategy<Value = Value> {
    prop_oneof![
        Just(Value::Null),
        any::<bool>().prop_map(Value::from),
        number(),
        text().prop_map(Value::from),
        Just(json!("NaN")),
        Just(json!("Infinity")),
        Just(json!("-inf")),
    ]
}

/// Any JSON value, nested up to `depth`.
fn any_json(depth: u32) -> impl Strategy<Value = Value> {
    scalar().prop_recursive(depth, 64, 8, |inner| {
        prop_oneof![
            prop::collection::vec(inner.clone(), 0..8).prop_map(Value::Array),
            prop::collection::btree_map("[a-z_]{0,8}", inner, 0..6)
                .prop_map(|m| Value::Object(m.into_iter().collect())),
        ]
    })
}

/// One joint row: usually 3 coordinates, sometimes another count or type.
fn joint_row() -> impl Strategy<Value = Value> {
    prop_oneof![
        8 => prop::collection::vec((-2.0f64..2.0).prop_map(Value::from), 3).prop_map(Value::Array),
        1 => prop::collection::vec(number(), 0..6).prop_map(Value::Array),
        1 => scalar(),
    ]
}

fn keyframe() -> impl Strategy<Value = Value> {
    let joints = prop_oneof![
        8 => prop::collection::vec(joint_row(), 22).prop_map(Value::Array),
        1 => prop::collection::vec(joint_row(), 0..30).prop_map(Value::Array),
        1 => any_json(2),
    ];
    let frame = prop_oneof![4 => (-5i64..250).prop_map(Value::from), 1 => scalar()];
    (frame, joints, prop::option::of(("[a-z]{1,6}", scalar()))).prop_map(|(f, j, extra)| {
        let mut o = Map::new();
        o.insert("frame".into(), f);
        o.insert("joints".into(), j);
        if let Some((k, v)) = extra {
            o.insert(k, v);
        }
        Value::Object(o)
    })
}

/// A document near the schema: each known key present or not, with a plausible value or
/// any value; sometimes an unknown key.
fn near_schema() -> impl Strategy<Value = Value> {
    let field = |good: BoxedStrategy<Value>| prop_oneof![3 => good.prop_map(Some), 1 => any_json(2).prop_map(Some), 1 => Just(None)];
    (
        field(text().prop_map(Value::from).boxed()),
        field((0i64..260).prop_map(Value::from).boxed()),
        field(
            prop::collection::vec(keyframe(), 0..4)
                .prop_map(Value::Array)
                .boxed(),
        ),
        field((0i64..10).prop_map(Value::from).boxed()),
        field((0i64..60).prop_map(Value::from).boxed()),
        field((-1.0f64..12.0).prop_map(Value::from).boxed()),
        field(any::<u64>().prop_map(Value::from).boxed()),
        field((0i64..10).prop_map(Value::from).boxed()),
        field(
            prop::collection::vec(
                prop_oneof![
                    Just(json!("joints")),
                    Just(json!("bvh")),
                    Just(json!("glb")),
                    scalar()
                ],
                0..4,
            )
            .prop_map(Value::Array)
            .boxed(),
        ),
        field(any::<bool>().prop_map(Value::from).boxed()),
        field(
            prop::collection::vec(
                (text(), prop_oneof![0i64..300, any::<i64>()])
                    .prop_map(|(t, f)| json!({"text": t, "frames": f})),
                0..4,
            )
            .prop_map(Value::Array)
            .boxed(),
        ),
        prop::option::of(("[a-z]{1,8}", scalar())),
    )
        .prop_map(
            |(
                text,
                frames,
                kfs,
                stages,
                steps,
                guidance,
                seed,
                samples,
                formats,
                foot_lock,
                timeline,
                extra,
            )| {
                let mut o = Map::new();
                for (k, v) in [
                    ("text", text),
                    ("frames", frames),
                    ("timeline", timeline),
                    ("keyframes", kfs),
                    ("stages", stages),
                    ("steps", steps),
                    ("guidance", guidance),
                    ("seed", seed),
                    ("samples", samples),
                    ("formats", formats),
                    ("foot_lock", foot_lock),
                ] {
                    if let Some(v) = v {
                        o.insert(k.into(), v);
                    }
                }
                if let Some((k, v)) = extra {
                    o.insert(k, v);
                }
                Value::Object(o)
            },
        )
}

/// A body pose: random joints near a root, with hips and shoulders placed so that the
/// facing direction is defined (the one rule random joints can break by chance).
fn body_pose() -> impl Strategy<Value = Value> {
    let root = (-50.0f64..50.0, 0.5f64..1.5, -50.0f64..50.0);
    (
        root,
        prop::collection::vec((-0.8f64..0.8, -0.9f64..0.9, -0.8f64..0.8), 22),
    )
        .prop_map(|((x, y, z), offsets)| {
            let mut rows: Vec<Value> = offsets
                .iter()
                .map(|&(dx, dy, dz)| json!([x + dx, y + dy, z + dz]))
                .collect();
            rows[0] = json!([x, y, z]);
            for (j, dx, dy) in [
                (1, 0.1, -0.05),
                (2, -0.1, -0.05),
                (16, 0.15, 0.4),
                (17, -0.15, 0.4),
            ] {
                rows[j] = json!([x + dx, y + dy, z]);
            }
            Value::Array(rows)
        })
}

/// A request every rule accepts (for the tiny bundle: 16..=2400 frames, windows of at
/// most 196, 32 tokens): one text, or a timeline of the same frames cut in segments.
fn valid_request() -> impl Strategy<Value = Value> {
    let texts = prop::sample::select(vec![
        "a person walks forward",
        "someone jumps twice",
        "  a man waves his right hand  ",
        "walk",
    ]);
    prop_oneof![16usize..=196, 197usize..=MAX_TIMELINE_FRAMES].prop_flat_map(move |frames| {
        // cuts after the first 16 frames (the tiny model's min_frames) make a timeline
        let cuts = prop::option::of(prop::collection::btree_set(16..frames.max(17), 0..4));
        let kfs = prop::collection::btree_set(0..frames, 0..4).prop_flat_map(|set| {
            let frames: Vec<usize> = set.into_iter().collect();
            prop::collection::vec(body_pose(), frames.len()).prop_map(move |poses| {
                frames
                    .iter()
                    .zip(poses)
                    .map(|(&f, p)| json!({"frame": f, "joints": p}))
                    .collect::<Vec<_>>()
            })
        });
        let formats = prop::sample::subsequence(
            vec!["joints", "features", "rotations", "bvh", "glb", "glb_bones"],
            1..=3,
        );
        (
            texts.clone(),
            kfs,
            prop::option::of(1i64..=8),
            prop::option::of(1i64..=50),
            prop::option::of(0.0f64..=10.0),
            prop::option::of(any::<u64>()),
            prop::option::of(1i64..=8),
            prop::option::of(formats),
            prop::option::of(any::<bool>()),
            cuts,
        )
            .prop_map(
                move |(
                    text,
                    kfs,
                    stages,
                    steps,
                    guidance,
                    seed,
                    samples,
                    formats,
                    foot_lock,
                    cuts,
                )| {
                    let mut o = Map::new();
                    match cuts {
                        None => {
                            o.insert("text".into(), json!(text));
                            o.insert("frames".into(), json!(frames));
                        }
                        Some(cuts) => {
                            let ends = cuts.into_iter().filter(|&c| c < frames).chain([frames]);
                            let mut start = 0;
                            let segments: Vec<Value> = ends
                                .map(|end| {
                                    let seg = json!({"text": text, "frames": end - start});
                                    start = end;
                                    seg
                                })
                                .collect();
                            o.insert("timeline".into(), Value::Array(segments));
                        }
                    }
                    o.insert("keyframes".into(), Value::Array(kfs));
                    for (k, v) in [
                        ("stages", stages.map(Value::from)),
                        ("steps", steps.map(Value::from)),
                        ("guidance", guidance.map(Value::from)),
                        ("seed", seed.map(Value::from)),
                        ("samples", samples.map(Value::from)),
                        ("formats", formats.map(|f| json!(f))),
                        ("foot_lock", foot_lock.map(Value::from)),
                    ] {
                        if let Some(v) = v {
                            o.insert(k.into(), v);
                        }
                    }
                    Value::Object(o)
                },
            )
    })
}

/// A valid request with one thing changed: a field's value replaced by any value, a
/// field removed, or a key added.
fn one_field_off() -> impl Strategy<Value = Value> {
    const KEYS: [&str; 13] = [
        "text",
        "frames",
        "timeline",
        "keyframes",
        "stages",
        "steps",
        "guidance",
        "seed",
        "samples",
        "formats",
        "foot_lock",
        "self_check",
        "extra",
    ];
    (valid_request(), 0..KEYS.len(), any_json(3), any::<bool>()).prop_map(
        |(mut doc, k, v, remove)| {
            let o = doc.as_object_mut().expect("an object");
            if remove {
                o.remove(KEYS[k]);
            } else {
                o.insert(KEYS[k].into(), v);
            }
            doc
        },
    )
}

fn proto_request() -> impl Strategy<Value = proto::GenerateRequest> {
    let coords = prop_oneof![
        8 => prop::collection::vec(-2.0f32..2.0, 66),
        1 => prop::collection::vec(any::<f32>(), 0..80),
    ];
    let kf = (any::<u32>().prop_map(|f| f % 300), coords)
        .prop_map(|(frame, joints)| proto::Keyframe { frame, joints });
    (
        text(),
        prop_oneof![0u32..260, any::<u32>()],
        prop::collection::vec(kf, 0..4),
        prop::option::of(any::<u32>().prop_map(|v| v % 12)),
        prop::option::of(any::<u32>().prop_map(|v| v % 70)),
        prop::option::of(prop_oneof![-1.0f32..12.0, any::<f32>()]),
        prop::option::of(any::<u64>()),
        prop::option::of(any::<u32>().prop_map(|v| v % 12)),
        prop::collection::vec(
            prop_oneof![Just("joints".to_string()), "[a-z_]{0,10}"],
            0..4,
        ),
        prop::option::of(any::<bool>()),
        prop::collection::vec(
            (text(), prop_oneof![0u32..300, any::<u32>()])
                .prop_map(|(text, frames)| proto::Segment { text, frames }),
            0..4,
        ),
    )
        .prop_map(
            |(
                text,
                frames,
                keyframes,
                stages,
                steps,
                guidance,
                seed,
                samples,
                formats,
                foot_lock,
                timeline,
            )| {
                proto::GenerateRequest {
                    text,
                    frames,
                    keyframes,
                    stages,
                    steps,
                    guidance,
                    seed,
                    samples,
                    formats,
                    foot_lock,
                    timeline,
                    // its parse is proto3's own; the fields around it vary
                    self_check: None,
                }
            },
        )
}

/// The protobuf form of a valid JSON request (joints flattened joint-major).
fn as_proto(doc: &Value) -> proto::GenerateRequest {
    let u32_of = |k: &str| doc.get(k).and_then(Value::as_u64).map(|v| v as u32);
    proto::GenerateRequest {
        text: doc["text"].as_str().unwrap_or_default().to_string(),
        frames: u32_of("frames").unwrap_or(0),
        timeline: doc["timeline"]
            .as_array()
            .into_iter()
            .flatten()
            .map(|s| proto::Segment {
                text: s["text"].as_str().unwrap().to_string(),
                frames: s["frames"].as_u64().unwrap() as u32,
            })
            .collect(),
        keyframes: doc["keyframes"]
            .as_array()
            .unwrap()
            .iter()
            .map(|k| proto::Keyframe {
                frame: k["frame"].as_u64().unwrap() as u32,
                joints: k["joints"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .flat_map(|row| {
                        row.as_array()
                            .unwrap()
                            .iter()
                            .map(|c| c.as_f64().unwrap() as f32)
                    })
                    .collect(),
            })
            .collect(),
        stages: u32_of("stages"),
        steps: u32_of("steps"),
        guidance: doc
            .get("guidance")
            .and_then(Value::as_f64)
            .map(|g| g as f32),
        seed: doc.get("seed").and_then(Value::as_u64),
        samples: u32_of("samples"),
        formats: doc
            .get("formats")
            .and_then(Value::as_array)
            .map(|f| f.iter().map(|s| s.as_str().unwrap().to_string()).collect())
            .unwrap_or_default(),
        foot_lock: doc.get("foot_lock").and_then(Value::as_bool),
        self_check: doc.get("self_check").and_then(Value::as_bool),
    }
}

fn grpc_message(request: proto::GenerateRequest) -> Result<(), ApiError> {
    through_validation(body_from_proto(request)?)
}

// ---- properties ------------------------------------------------------------------------

proptest! {
    #![proptest_config(config())]

    #[test]
    fn json_bytes_never_break_the_rules(bytes in prop::collection::vec(any::<u8>(), 0..512)) {
        check_outcome(json_bytes(&bytes))?;
    }

    #[test]
    fn any_json_document_is_answered_by_the_rules(doc in any_json(6)) {
        check_outcome(json_bytes(&serde_json::to_vec(&doc).unwrap()))?;
    }

    #[test]
    fn near_schema_documents_are_answered_by_the_rules(doc in near_schema()) {
        check_outcome(json_bytes(&serde_json::to_vec(&doc).unwrap()))?;
    }

    #[test]
    fn valid_requests_are_accepted(doc in valid_request()) {
        let bytes = serde_json::to_vec(&doc).unwrap();
        prop_assert_eq!(json_bytes(&bytes), Ok(()), "{}", doc);
    }

    #[test]
    fn a_valid_request_with_one_field_off_is_answered_by_the_rules(doc in one_field_off()) {
        check_outcome(json_bytes(&serde_json::to_vec(&doc).unwrap()))?;
    }

    #[test]
    fn damaged_json_is_malformed_or_answered(doc in near_schema(), cut in any::<prop::sample::Index>(),
                                             junk in any::<u8>()) {
        let mut bytes = serde_json::to_vec(&doc).unwrap();
        let at = cut.index(bytes.len().max(1));
        if bytes.is_empty() { bytes.push(junk) } else { bytes[at] = junk; bytes.truncate(at + 1) }
        check_outcome(json_bytes(&bytes))?;
    }

    #[test]
    fn valid_grpc_messages_are_accepted(doc in valid_request()) {
        let bytes = as_proto(&doc).encode_to_vec();
        let decoded = proto::GenerateRequest::decode(bytes.as_slice()).expect("our own encoding decodes");
        prop_assert_eq!(grpc_message(decoded), Ok(()), "{}", doc);
    }

    #[test]
    fn grpc_messages_are_answered_by_the_rules(request in proto_request()) {
        check_outcome(grpc_message(request))?;
    }

    #[test]
    fn grpc_bytes_decode_or_are_refused(request in proto_request(),
                                        edits in prop::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 0..6),
                                        cut in prop::option::of(any::<prop::sample::Index>())) {
        let mut bytes = request.encode_to_vec();
        for (at, b) in &edits {
            if !bytes.is_empty() {
                let i = at.index(bytes.len());
                bytes[i] = *b;
            }
        }
        if let Some(c) = cut {
            let n = c.index(bytes.len() + 1);
            bytes.truncate(n);
        }
        // tonic answers a message prost cannot decode with INVALID_ARGUMENT (or
        // INTERNAL for its own framing); one that decodes meets the rules
        if let Ok(decoded) = proto::GenerateRequest::decode(bytes.as_slice()) {
            check_outcome(grpc_message(decoded))?;
        }
    }
}

#[test]
fn deep_nesting_is_refused_not_overflowed() {
    // serde_json stops at 128 levels; the error is a malformed body, not a crash
    for depth in [100usize, 127, 129, 10_000, 100_000] {
        let doc = format!(
            "{{\"text\": \"walk\", \"frames\": 40, \"keyframes\": {}{}}}",
            "[".repeat(depth),
            "]".repeat(depth)
        );
        let e = json_bytes(doc.as_bytes()).expect_err("a nested keyframes list is refused");
        assert!(e.http_status().is_client_error(), "{depth}: {e:?}");
    }
}
