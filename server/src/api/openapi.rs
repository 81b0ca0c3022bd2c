//! The OpenAPI 3.1 document served at `/openapi.json`. It is written by hand
//! from the same constants the validator uses, and built per bundle, so the
//! limits it states (frames, tokens) are the ones this server enforces.

use super::error::ERROR_KINDS;
use super::validate::{
    DEFAULT_FOOT_LOCK, DEFAULT_SELF_CHECK, FILE_FORMATS, FORMATS, GUIDANCE, JOINTS,
    MAX_ABS_COORDINATE, MAX_JOINT_SPREAD, MAX_SEGMENTS, SAMPLES, STAGES, STEPS,
};
use super::ApiConfig;
use crate::bundle::Bundle;
use serde_json::{json, Value};

pub fn document(bundle: &Bundle, config: &ApiConfig) -> Value {
    let m = &bundle.manifest;
    let (min_frames, max_frames) = (m.motion.min_frames, m.motion.max_frames);
    let max_request = config.max_request_frames;
    let max_tokens = m.text_encoder.max_tokens;
    let feature_dim = m.motion.feature_dim;
    let d = &m.defaults;

    let error_response = |description: &str| {
        json!({
            "description": description,
            "content": {"application/json": {"schema": {"$ref": "#/components/schemas/Error"}}}
        })
    };
    let number_array = |len: usize| json!({"type": "array", "items": {"type": "number"}, "minItems": len, "maxItems": len});

    let mut doc = json!({
        "openapi": "3.1.0",
        "info": {
            "title": "PMG motion generation",
            "version": env!("CARGO_PKG_VERSION"),
            "description": format!(
                "Progressive Motion Generation: text plus optional keyframes to 3D human motion \
                 (model {}). Poses are {JOINTS} joints (HumanML3D order) x (x, y, z) in metres, +Y up. \
                 Every error is the Error object, naming the field and the rule. The same service is \
                 offered over gRPC as pmg.v1.MotionGenerator (proto/pmg/v1/pmg.proto).",
                m.model_id
            ),
            "license": {"name": "MIT", "identifier": "MIT"},
        },
        "paths": {
            "/v1/generate": {
                "post": {
                    "operationId": "generate",
                    "summary": "Generate motion",
                    "description": "Generates `samples` motions. With `Accept: text/event-stream` the answer is a \
                        stream of Server-Sent Events: one `stage` event (data: StageEvent) per stage of each \
                        sample as it finishes (and, for a motion of several windows, one `window` event, data: \
                        WindowEvent, per window and sample as it is final), then one `done` event (data: GenerateResponse, the same as the \
                        JSON answer), or an `error` event (data: Error) if generation fails after the stream \
                        started. Errors found before generation starts are plain HTTP errors in both modes. \
                        With `?format=bvh|glb|glb_bones`, or `Accept: application/x-bvh` or `model/gltf-binary`, \
                        the answer is that file itself (one sample), as a download. \
                        The `x-request-id` header is echoed (or assigned).",
                    "parameters": [{
                        "name": "x-request-id", "in": "header", "required": false,
                        "description": "Request id for logs (1 to 128 visible ASCII characters); assigned when absent.",
                        "schema": {"type": "string", "maxLength": 128}
                    }, {
                        "name": "format", "in": "query", "required": false,
                        "description": "Answer with this file instead of JSON (adds it to `formats`; `samples` must be 1).",
                        "schema": {"type": "string", "enum": FILE_FORMATS}
                    }],
                    "requestBody": {
                        "required": true,
                        "content": {"application/json": {"schema": {"$ref": "#/components/schemas/GenerateRequest"}}}
                    },
                    "responses": {
                        "200": {
                            "description": "The generated motion, or (text/event-stream) the events described above.",
                            "content": {
                                "application/json": {"schema": {"$ref": "#/components/schemas/GenerateResponse"}},
                                "text/event-stream": {
                                    "schema": {"type": "string", "description": "SSE: `event: stage` (StageEvent) repeated, with `event: window` (WindowEvent) after each window of a motion of several windows, then `event: done` (GenerateResponse) or `event: error` (Error)."}
                                },
                                "application/x-bvh": {
                                    "schema": {"type": "string", "description": "The BVH file of the only sample (`format=bvh`)."}
                                },
                                "model/gltf-binary": {
                                    "schema": {"type": "string", "format": "binary", "description": "The binary glTF file of the only sample (`format=glb` or `glb_bones`)."}
                                }
                            }
                        },
                        "400": error_response("A value breaks a rule (type `invalid_request`), or the body is not JSON (type `malformed_json`)."),
                        "413": error_response(&format!("The body is larger than {} bytes (type `payload_too_large`).", config.body_limit)),
                        "415": error_response("Content-Type is not application/json (type `unsupported_media_type`)."),
                        "422": error_response("JSON of the wrong shape: a wrong type, a missing or an unknown field (type `schema_mismatch`)."),
                        "429": {
                            "description": "The generation queue is full (type `overloaded`); retry after Retry-After seconds.",
                            "headers": {"Retry-After": {"schema": {"type": "integer"}, "description": "Seconds to wait."}},
                            "content": {"application/json": {"schema": {"$ref": "#/components/schemas/Error"}}}
                        },
                        "500": error_response("Generation failed (type `internal`)."),
                        "503": error_response("The model is still loading (type `not_ready`) or the server is shutting down (type `shutting_down`)."),
                        "504": error_response(&format!(
                            "The request did not finish within {} ms (type `deadline_exceeded`).",
                            config.request_timeout.as_millis()
                        )),
                    }
                }
            },
            "/v1/model": {
                "get": {
                    "operationId": "model",
                    "summary": "The model and the limits this server enforces",
                    "responses": {"200": {
                        "description": "Model summary.",
                        "content": {"application/json": {"schema": {"$ref": "#/components/schemas/ModelInfo"}}}
                    }}
                }
            },
            "/healthz": {
                "get": {
                    "operationId": "healthz",
                    "summary": "Liveness: the process serves HTTP",
                    "responses": {"200": {
                        "description": "Alive.",
                        "content": {"application/json": {"schema": {
                            "type": "object", "required": ["status"],
                            "properties": {"status": {"const": "ok"}}
                        }}}
                    }}
                }
            },
            "/readyz": {
                "get": {
                    "operationId": "readyz",
                    "summary": "Readiness: the engine has started and the server is not shutting down",
                    "responses": {
                        "200": {
                            "description": "Ready.",
                            "content": {"application/json": {"schema": {"$ref": "#/components/schemas/Readiness"}}}
                        },
                        "503": {
                            "description": "Not ready (status `not_ready` or `shutting_down`).",
                            "content": {"application/json": {"schema": {"$ref": "#/components/schemas/Readiness"}}}
                        }
                    }
                }
            },
            "/metrics": {
                "get": {
                    "operationId": "metrics",
                    "summary": "Prometheus metrics (text exposition format 0.0.4)",
                    "responses": {"200": {
                        "description": "Metrics.",
                        "content": {"text/plain": {"schema": {"type": "string"}}}
                    }}
                }
            },
            "/openapi.json": {
                "get": {
                    "operationId": "openapi",
                    "summary": "This document",
                    "responses": {"200": {"description": "OpenAPI 3.1 document.", "content": {"application/json": {}}}}
                }
            }
        }
    });

    let mut schemas = serde_json::Map::new();
    schemas.insert("GenerateRequest".into(), json!({
                "type": "object",
                "additionalProperties": false,
                "description": "Either `text` and `frames` (one text for the whole motion) or `timeline` (segments, each with its own text and frames).",
                "anyOf": [{"required": ["text", "frames"]}, {"required": ["timeline"]}],
                "not": {"required": ["text", "timeline"]},
                "properties": {
                    "text": {
                        "type": "string", "minLength": 1,
                        "description": format!("Prompt for the whole motion. Must not be empty after trimming whitespace, and must be at most {max_tokens} tokens of the model's tokenizer (special tokens included); longer texts are refused with the token count, never truncated.")
                    },
                    "frames": {
                        "type": "integer", "minimum": min_frames, "maximum": max_request,
                        "description": format!("Motion length in frames ({} fps). More than the model's window ({max_frames}) run in windows, each conditioned on the end of the one before (docs/contract.md section 9). With `timeline`, leave it out or give the sum of its frames.", m.motion.fps)
                    },
                    "timeline": {
                        "type": "array", "minItems": 1, "maxItems": MAX_SEGMENTS,
                        "items": {"$ref": "#/components/schemas/Segment"},
                        "description": format!("Instead of `text`: segments in time order, each with its own text and frames. The first has at least {min_frames} frames; all together at most {max_request}. The text changes at each segment boundary; a segment's first window takes the end of the one before as given frames.")
                    },
                    "keyframes": {
                        "type": ["array", "null"], "maxItems": max_request,
                        "items": {"$ref": "#/components/schemas/Keyframe"},
                        "description": "Poses the motion must pass through, anywhere on the whole motion. Frames must be unique."
                    },
                    "stages": {
                        "type": ["integer", "null"], "minimum": STAGES.start(), "maximum": STAGES.end(), "default": d.stages,
                        "description": "Number of progressive stages K (frames far from keyframes come in later stages). Fewer stages run when the keyframes leave fewer distance levels."
                    },
                    "steps": {
                        "type": ["integer", "null"], "minimum": STEPS.start(), "maximum": STEPS.end(), "default": d.steps,
                        "description": "Denoising (UniPC) steps per stage."
                    },
                    "guidance": {
                        "type": ["number", "null"], "minimum": GUIDANCE.start(), "maximum": GUIDANCE.end(), "default": d.guidance,
                        "description": "Classifier-free guidance scale."
                    },
                    "seed": {
                        "type": ["integer", "null"], "minimum": 0, "maximum": u64::MAX, "format": "uint64",
                        "description": "Noise seed (sample i uses seed + i). Random when absent; the response reports it."
                    },
                    "samples": {
                        "type": ["integer", "null"], "minimum": SAMPLES.start(), "maximum": SAMPLES.end(), "default": 1,
                        "description": "Independent motions to generate."
                    },
                    "formats": {
                        "type": ["array", "null"], "minItems": 1, "uniqueItems": true,
                        "items": {"type": "string", "enum": FORMATS},
                        "default": ["joints"],
                        "description": "Outputs per sample: `joints` (world-space positions), `features` (the model's de-normalized per-frame features), `rotations` (per-joint unit quaternions, see Rotations), and files: `bvh` (BVH text), `glb` (binary glTF with a skinned box figure, base64) and `glb_bones` (binary glTF, the joints' node hierarchy only, base64)."
                    },
                    "foot_lock": {
                        "type": ["boolean", "null"], "default": DEFAULT_FOOT_LOCK,
                        "description": "Pin a foot while the model's foot-contact channels say it is planted, so it does not slide (two-bone leg IK, carried from one step to the next across the swing), step it from one keyframe's position to the next where two keyframes plant it apart (instead of a glide), and raise it in each swing so that it clears the floor; keyframes are never moved. Absent or null means true."
                    },
                    "self_check": {
                        "type": ["boolean", "null"], "default": DEFAULT_SELF_CHECK,
                        "description": "From 3 keyframes on (in a timeline, per window with 3 keyframes of its own): generate once more per keyframe without it (8 of them at most, evenly spread), and move the motion toward the keyframes' smooth interpolation (a cubic spline through them) as far as the model missed the hidden ones; each sample's `trust` says how far the model was trusted (in a timeline, its windows' lowest). On motion unlike the model's training data this keeps it from being worse than the interpolation; it costs one generation per hidden keyframe. Absent or null means true."
                    }
                }
            }));
    schemas.insert("Keyframe".into(), json!({
                "type": "object",
                "additionalProperties": false,
                "required": ["frame", "joints"],
                "properties": {
                    "frame": {"type": "integer", "minimum": 0, "description": "0-based frame index, below `frames`."},
                    "joints": {"$ref": "#/components/schemas/KeyframePose"}
                }
            }));
    schemas.insert("KeyframePose".into(), json!({
                "type": "array", "minItems": JOINTS, "maxItems": JOINTS,
                "items": {
                    "type": "array", "minItems": 3, "maxItems": 3,
                    "items": {"type": "number", "minimum": -MAX_ABS_COORDINATE, "maximum": MAX_ABS_COORDINATE}
                },
                "description": format!(
                    "{JOINTS} joints x (x, y, z), metres, world space. Coordinates are finite with |value| <= {MAX_ABS_COORDINATE}; \
                     every joint is within {MAX_JOINT_SPREAD} m of the root (joint 0); and the hips and shoulders give a facing \
                     direction ((joint 2 - joint 1) + (joint 17 - joint 16) is not vertical or zero)."
                )
            }));
    schemas.insert(
        "Pose".into(),
        json!({
            "type": "array", "minItems": JOINTS, "maxItems": JOINTS,
            "items": number_array(3),
            "description": format!("{JOINTS} joints x (x, y, z), metres, world space.")
        }),
    );
    schemas.insert("Segment".into(), json!({
                "type": "object", "additionalProperties": false, "required": ["text", "frames"],
                "properties": {
                    "text": {"type": "string", "minLength": 1, "description": format!("This segment's prompt (the same rules as `text`: at most {max_tokens} tokens).")},
                    "frames": {"type": "integer", "minimum": 1, "maximum": max_request}
                }
            }));
    schemas.insert("Window".into(), json!({
                "type": "object", "required": ["segment", "start", "context", "frames"],
                "description": "One window of the motion: frames start..start+frames, of which the first `context` were given from the windows before and the rest generated.",
                "properties": {
                    "segment": {"type": "integer", "minimum": 0, "description": "0-based segment whose text the window has."},
                    "start": {"type": "integer", "minimum": 0},
                    "context": {"type": "integer", "minimum": 0},
                    "frames": {"type": "integer", "minimum": 1}
                }
            }));
    schemas.insert("WindowEvent".into(), json!({
                "type": "object", "required": ["sample", "window", "windows", "frames", "joints"],
                "description": "Data of an SSE `window` event (requests of several windows only): the final frames one window of one sample added to the motion.",
                "properties": {
                    "sample": {"type": "integer", "minimum": 0},
                    "window": {"type": "integer", "minimum": 1},
                    "windows": {"type": "integer", "minimum": 1},
                    "frames": {"type": "array", "items": {"type": "integer", "minimum": 0}},
                    "joints": {"type": "array", "items": {"$ref": "#/components/schemas/Pose"}, "description": "One pose per entry of `frames`."}
                }
            }));
    schemas.insert("GenerateResponse".into(), json!({
                "type": "object",
                "required": ["model_id", "fps", "frames", "seed", "samples", "windows", "timings"],
                "properties": {
                    "model_id": {"type": "string"},
                    "fps": {"type": "number"},
                    "frames": {"type": "integer"},
                    "seed": {"type": "integer", "format": "uint64", "description": "The seed used; sample i used seed + i."},
                    "samples": {"type": "array", "items": {"$ref": "#/components/schemas/Sample"}},
                    "windows": {"type": "array", "items": {"$ref": "#/components/schemas/Window"}, "description": "How the motion was generated: one window unless it is longer than the model's or has several segments."},
                    "timings": {"$ref": "#/components/schemas/Timings"}
                }
            }));
    schemas.insert("Sample".into(), json!({
                "type": "object",
                "required": ["stages", "keyframes", "trust"],
                "properties": {
                    "joints": {
                        "type": "array", "items": {"$ref": "#/components/schemas/Pose"},
                        "description": "One pose per frame; present when `formats` includes `joints`."
                    },
                    "stages": {"type": "array", "items": {"$ref": "#/components/schemas/StageFrames"}, "description": "Which frames each stage produced, in stage order."},
                    "keyframes": {"type": "array", "items": {"$ref": "#/components/schemas/KeyframeReport"}},
                    "trust": {
                        "type": "number", "minimum": 0, "maximum": 1,
                        "description": "The self-check's trust in the model's motion: the motion is the keyframes' interpolation plus this share of the model's difference from it (before the skeleton and the foot lock). 1 when the check did not run (`self_check` false or too few keyframes); in a motion of several windows, the lowest of its windows'."
                    },
                    "features": {
                        "type": "array", "items": number_array(feature_dim),
                        "description": format!("One {feature_dim}-value feature row per frame; present when `formats` includes `features`.")
                    },
                    "rotations": {
                        "type": "array", "items": {"$ref": "#/components/schemas/Rotations"},
                        "description": "One Rotations per frame; present when `formats` includes `rotations`."
                    },
                    "bvh": {"type": "string", "description": "The BVH file (docs/motion.md \"BVH\"); present when `formats` includes `bvh`."},
                    "glb": {"type": "string", "contentEncoding": "base64", "description": "The binary glTF file, base64; present when `formats` includes `glb`."},
                    "glb_bones": {"type": "string", "contentEncoding": "base64", "description": "The binary glTF file without skin and mesh, base64; present when `formats` includes `glb_bones`."}
                }
            }));
    schemas.insert(
        "Rotations".into(),
        json!({
            "type": "array", "minItems": JOINTS, "maxItems": JOINTS,
            "items": number_array(4),
            "description": format!(
                "{JOINTS} unit quaternions (w, x, y, z) rotating column vectors, the BVH/glTF layout: joint J's rotation \
                 moves each of its children c by a fixed offset, p_c = p_J + G_J offset_c, with G_J = G_parent(J) q_J and \
                 G_0 = q_0 the pelvis's global rotation (a body frame, as is the upper chest's, joint 9); a joint with one \
                 child turns by the shortest arc from its rest direction, a joint with none has the identity; the rest \
                 pose is a T-pose facing +Z (docs/motion.md, \"Rotations\")."
            )
        }),
    );
    schemas.insert(
        "StageFrames".into(),
        json!({
            "type": "object", "required": ["stage", "frames"],
            "properties": {
                "stage": {"type": "integer", "minimum": 1},
                "frames": {"type": "array", "items": {"type": "integer", "minimum": 0}}
            }
        }),
    );
    schemas.insert("KeyframeReport".into(), json!({
                "type": "object", "required": ["frame", "max_joint_error"],
                "properties": {
                    "frame": {"type": "integer", "minimum": 0},
                    "max_joint_error": {"type": "number", "description": "Largest distance (m) between a requested joint and the generated one at that frame."}
                }
            }));
    schemas.insert("Timings".into(), json!({
                "type": "object", "required": ["queue_ms", "text_ms", "stage_ms", "total_ms"],
                "properties": {
                    "queue_ms": {"type": "number"},
                    "text_ms": {"type": "number"},
                    "stage_ms": {"type": "array", "items": {"type": "number"}, "description": "Wall time of each stage (the samples step together); for a motion of several windows, summed over its windows."},
                    "total_ms": {"type": "number"}
                }
            }));
    schemas.insert("StageEvent".into(), json!({
                "type": "object", "required": ["sample", "stage", "stages", "window", "windows", "frames", "joints"],
                "description": "Data of an SSE `stage` event: the frames one stage of one sample produced (in one window of the motion).",
                "properties": {
                    "sample": {"type": "integer", "minimum": 0},
                    "stage": {"type": "integer", "minimum": 1},
                    "stages": {"type": "integer", "minimum": 1},
                    "window": {"type": "integer", "minimum": 1},
                    "windows": {"type": "integer", "minimum": 1},
                    "frames": {"type": "array", "items": {"type": "integer", "minimum": 0}},
                    "joints": {"type": "array", "items": {"$ref": "#/components/schemas/Pose"}, "description": "One pose per entry of `frames`."}
                }
            }));
    schemas.insert("Error".into(), json!({
                "type": "object", "required": ["error", "type", "field"],
                "properties": {
                    "error": {"type": "string", "description": "What is wrong, naming the rule."},
                    "type": {"type": "string", "enum": ERROR_KINDS},
                    "field": {"type": ["string", "null"], "description": "The request field, as a path such as `keyframes[2].joints[5]`, or null."}
                }
            }));
    schemas.insert(
        "Readiness".into(),
        json!({
            "type": "object", "required": ["status"],
            "properties": {
                "status": {"type": "string", "enum": ["ready", "not_ready", "shutting_down"]},
                "reason": {"type": "string"}
            }
        }),
    );
    schemas.insert("ModelInfo".into(), json!({
                "type": "object",
                "required": ["model_id", "description", "motion", "defaults", "limits", "text_encoder", "data"],
                "properties": {
                    "model_id": {"type": "string"},
                    "description": {"type": "string"},
                    "motion": {
                        "type": "object",
                        "properties": {
                            "fps": {"type": "number"}, "joints": {"type": "integer"}, "feature_dim": {"type": "integer"},
                            "min_frames": {"type": "integer"}, "max_frames": {"type": "integer"}
                        }
                    },
                    "defaults": {
                        "type": "object",
                        "properties": {
                            "stages": {"type": "integer"}, "steps": {"type": "integer"}, "guidance": {"type": "number"},
                            "samples": {"type": "integer"}, "formats": {"type": "array", "items": {"type": "string"}},
                            "foot_lock": {"type": "boolean"}, "self_check": {"type": "boolean"}
                        }
                    },
                    "limits": {
                        "type": "object",
                        "description": "The rules of GenerateRequest, as numbers.",
                        "properties": {
                            "frames": {"$ref": "#/components/schemas/Range"},
                            "max_tokens": {"type": "integer"},
                            "stages": {"$ref": "#/components/schemas/Range"},
                            "steps": {"$ref": "#/components/schemas/Range"},
                            "guidance": {"$ref": "#/components/schemas/Range"},
                            "samples": {"$ref": "#/components/schemas/Range"},
                            "formats": {"type": "array", "items": {"type": "string"}},
                            "max_abs_coordinate_m": {"type": "number"},
                            "max_joint_spread_m": {"type": "number"},
                            "body_limit_bytes": {"type": "integer"},
                            "request_timeout_ms": {"type": "integer"},
                            "queue_capacity": {"type": "integer"},
                            "engine_workers": {"type": "integer", "description": "Engine workers: each runs jobs on its own ONNX Runtime sessions, all fed from one queue."},
                            "intra_op_threads": {"type": "integer", "description": "ONNX Runtime intra-op threads per session (0: ONNX Runtime's choice)."},
                            "stage_graphs": {"type": "boolean", "description": "Whether the engine runs the denoiser split at the stage boundary (the bundle's prepare and step graphs: what a stage's steps share is computed once per stage). Same motion either way."},
                            "api_key_required": {"type": "boolean", "description": "Whether /v1/* needs `Authorization: Bearer <key>`."}
                        }
                    },
                    "text_encoder": {
                        "type": "object",
                        "properties": {"kind": {"type": "string"}, "max_tokens": {"type": "integer"}, "dim": {"type": "integer"}}
                    },
                    "data": {
                        "type": "object",
                        "description": "The training data's name, license and attribution.",
                        "required": ["name", "license", "attribution"],
                        "properties": {"name": {"type": "string"}, "license": {"type": "string"}, "attribution": {"type": "string"}}
                    }
                }
            }));
    schemas.insert(
        "Range".into(),
        json!({
            "type": "object", "required": ["min", "max"],
            "properties": {"min": {"type": "number"}, "max": {"type": "number"}},
            "description": "Inclusive bounds."
        }),
    );
    doc["components"] = json!({ "schemas": schemas });
    if config.api_key.is_some() {
        // Documented only when this server has a key: then every /v1 operation needs it.
        doc["components"]["securitySchemes"] = json!({
            "bearer": {"type": "http", "scheme": "bearer", "description": "The server's API key (--api-key)."}
        });
        let unauthorized = json!({
            "description": "No API key, or a wrong one (type `unauthorized`).",
            "headers": {"WWW-Authenticate": {"schema": {"type": "string"}, "description": "`Bearer realm=\"pmg\"`"}},
            "content": {"application/json": {"schema": {"$ref": "#/components/schemas/Error"}}}
        });
        for (path, method) in [("/v1/generate", "post"), ("/v1/model", "get")] {
            let op = &mut doc["paths"][path][method];
            op["security"] = json!([{"bearer": []}]);
            op["responses"]["401"] = unauthorized.clone();
        }
    }
    doc
}
