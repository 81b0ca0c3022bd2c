//! The gRPC API (tonic): `pmg.v1.MotionGenerator` with unary `Generate` and
//! server-streaming `GenerateStream`. Requests are mapped onto the same
//! `GenerateBody` the HTTP API parses, so validation is shared.

use super::auth::{self, ApiKey};
use super::error::ApiError;
use super::observe::{request_id, RequestObserver};
use super::pipeline::{self, Deadline, Progress, Submitted};
use super::types::sample_file;
use super::validate::{GenerateBody, KeyframeBody, SegmentBody, JOINTS};
use super::AppState;
use crate::request::{GenerateResult, Pose, StageUpdate};
use futures::Stream;
use std::pin::Pin;
use std::sync::Arc;
use std::time::Duration;
use tonic::{Request, Response, Status};
use tracing::Instrument;

/// Code generated from `proto/pmg/v1/pmg.proto`.
pub mod proto {
    tonic::include_proto!("pmg.v1");

    /// The encoded descriptor set, for the reflection service.
    pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("pmg_v1_descriptor");
}

use proto::generate_stream_response::Event;
use proto::motion_generator_server::{MotionGenerator, MotionGeneratorServer};

/// How much earlier than the client's `grpc-timeout` this server gives up,
/// so that the client gets our DEADLINE_EXCEEDED rather than tonic's own
/// timeout (which answers CANCELLED).
const CLIENT_DEADLINE_MARGIN: Duration = Duration::from_millis(20);

pub struct GrpcApi {
    app: Arc<AppState>,
}

/// Checks the `authorization: Bearer <key>` metadata when the server has a key
/// (before the message is decoded): UNAUTHENTICATED otherwise.
#[derive(Clone)]
pub struct KeyCheck {
    key: Option<ApiKey>,
}

impl tonic::service::Interceptor for KeyCheck {
    fn call(&mut self, request: Request<()>) -> Result<Request<()>, Status> {
        let given = request
            .metadata()
            .get("authorization")
            .map(|v| v.as_bytes());
        match auth::authorize(self.key.as_ref(), given, "grpc") {
            Ok(()) => Ok(request),
            Err(err) => Err(err.to_status()),
        }
    }
}

pub type Service =
    tonic::service::interceptor::InterceptedService<MotionGeneratorServer<GrpcApi>, KeyCheck>;

/// The service, with the message size limit set to the body limit (a larger
/// message is refused with OUT_OF_RANGE) and the API key check.
pub fn service(app: Arc<AppState>) -> Service {
    let limit = app.config.body_limit;
    let key = KeyCheck {
        key: app.config.api_key.clone(),
    };
    let server = MotionGeneratorServer::new(GrpcApi { app }).max_decoding_message_size(limit);
    tonic::service::interceptor::InterceptedService::new(server, key)
}

type EventStream =
    Pin<Box<dyn Stream<Item = Result<proto::GenerateStreamResponse, Status>> + Send>>;

#[tonic::async_trait]
impl MotionGenerator for GrpcApi {
    async fn generate(
        &self,
        request: Request<proto::GenerateRequest>,
    ) -> Result<Response<proto::GenerateResponse>, Status> {
        let (id, mut observer) = start(&self.app, &request);
        let span = observer.span().clone();
        let outcome = async {
            let mut job = self.prepare(request, &observer).await?;
            let result = job.finish().await?;
            response_proto(result, &job).map_err(ApiError::internal)
        }
        .instrument(span)
        .await;
        match outcome {
            Ok(message) => {
                observer.succeed();
                Ok(with_request_id(Response::new(message), &id))
            }
            Err(err) => {
                observer.fail(&err);
                Err(err.to_status())
            }
        }
    }

    type GenerateStreamStream = EventStream;

    async fn generate_stream(
        &self,
        request: Request<proto::GenerateRequest>,
    ) -> Result<Response<EventStream>, Status> {
        let (id, mut observer) = start(&self.app, &request);
        let span = observer.span().clone();
        let mut job = match self
            .prepare(request, &observer)
            .instrument(span.clone())
            .await
        {
            Ok(job) => job,
            Err(err) => {
                observer.fail(&err);
                return Err(err.to_status());
            }
        };
        let events = async_stream::stream! {
            loop {
                match job.next().instrument(span.clone()).await {
                    Ok(Progress::Stage(update)) => {
                        yield Ok(proto::GenerateStreamResponse {
                            event: Some(Event::Stage(stage_proto(update))),
                        });
                    }
                    Ok(Progress::Window(update)) => {
                        yield Ok(proto::GenerateStreamResponse {
                            event: Some(Event::Window(proto::WindowUpdate {
                                sample: update.sample as u32,
                                window: update.window as u32,
                                windows: update.windows as u32,
                                frames: indices(&update.frames),
                                joints: flat(&update.joints),
                            })),
                        });
                    }
                    Ok(Progress::Done(result)) => {
                        match response_proto(result, &job) {
                            Ok(done) => {
                                observer.succeed();
                                yield Ok(proto::GenerateStreamResponse { event: Some(Event::Done(done)) });
                            }
                            Err(message) => {
                                let err = ApiError::internal(message);
                                observer.fail(&err);
                                yield Err(err.to_status());
                            }
                        }
                        break;
                    }
                    Err(err) => {
                        observer.fail(&err);
                        yield Err(err.to_status());
                        break;
                    }
                }
            }
        };
        Ok(with_request_id(
            Response::new(Box::pin(events) as EventStream),
            &id,
        ))
    }
}

fn start<T>(app: &AppState, request: &Request<T>) -> (String, RequestObserver) {
    let given = request
        .metadata()
        .get("x-request-id")
        .and_then(|v| v.to_str().ok());
    let id = request_id(given);
    let observer = app.observe("grpc", &id);
    (id, observer)
}

fn with_request_id<T>(mut response: Response<T>, id: &str) -> Response<T> {
    if let Ok(value) = id.parse() {
        response.metadata_mut().insert("x-request-id", value);
    }
    response
}

impl GrpcApi {
    async fn prepare(
        &self,
        request: Request<proto::GenerateRequest>,
        observer: &RequestObserver,
    ) -> Result<Submitted, ApiError> {
        let client_budget = grpc_timeout(request.metadata());
        let body = body_from_proto(request.into_inner())?;
        observer.describe(&body);
        let engine = self.app.engine()?;
        let budget = match client_budget {
            Some(client) => client
                .saturating_sub(CLIENT_DEADLINE_MARGIN)
                .min(self.app.config.request_timeout),
            None => self.app.config.request_timeout,
        };
        pipeline::submit(
            engine,
            body,
            self.app.config.max_request_frames,
            Deadline::after(budget),
            self.app.accepted(),
        )
        .await
    }
}

/// The client's deadline from the `grpc-timeout` header ("<digits><unit>",
/// unit one of H M S m u n); `None` when absent or unreadable.
fn grpc_timeout(metadata: &tonic::metadata::MetadataMap) -> Option<Duration> {
    let value = metadata.get("grpc-timeout")?.to_str().ok()?;
    let unit_at = value.len().checked_sub(1)?;
    let (digits, unit) = (value.get(..unit_at)?, value.get(unit_at..)?);
    if digits.is_empty() || digits.len() > 8 {
        return None;
    }
    let n: u64 = digits.parse().ok()?;
    Some(match unit {
        "H" => Duration::from_secs(n * 3600),
        "M" => Duration::from_secs(n * 60),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    })
}

/// Maps the protobuf request onto the HTTP body type. Only the flat pose
/// layout is gRPC-specific; every other rule is `validate`'s.
pub fn body_from_proto(request: proto::GenerateRequest) -> Result<GenerateBody, ApiError> {
    let values_per_pose = JOINTS * 3;
    let keyframes = request
        .keyframes
        .into_iter()
        .enumerate()
        .map(|(i, kf)| {
            if kf.joints.len() != values_per_pose {
                return Err(ApiError::invalid(
                    format!("keyframes[{i}].joints"),
                    format!(
                        "keyframes[{i}].joints must have {values_per_pose} values ({JOINTS} joints x 3 coordinates, joint-major), got {}",
                        kf.joints.len()
                    ),
                ));
            }
            Ok(KeyframeBody {
                frame: i64::from(kf.frame),
                joints: kf
                    .joints
                    .chunks(3)
                    .map(|xyz| xyz.iter().map(|&v| f64::from(v)).collect())
                    .collect(),
            })
        })
        .collect::<Result<Vec<_>, _>>()?;
    // proto3 cannot tell an empty string or 0 from an absent field: with a timeline
    // they mean absent, without one they are checked (and refused) as sent.
    let timeline = !request.timeline.is_empty();
    Ok(GenerateBody {
        text: (!timeline || !request.text.is_empty()).then_some(request.text),
        frames: (!timeline || request.frames != 0).then_some(i64::from(request.frames)),
        timeline: timeline.then(|| {
            request
                .timeline
                .into_iter()
                .map(|s| SegmentBody {
                    text: s.text,
                    frames: i64::from(s.frames),
                })
                .collect()
        }),
        keyframes: Some(keyframes),
        stages: request.stages.map(i64::from),
        steps: request.steps.map(i64::from),
        guidance: request.guidance.map(f64::from),
        seed: request.seed,
        samples: request.samples.map(i64::from),
        // proto3 cannot tell an empty list from an absent one: both mean the default.
        formats: (!request.formats.is_empty()).then_some(request.formats),
        foot_lock: request.foot_lock,
        self_check: request.self_check,
    })
}

fn flat(poses: &[Pose]) -> Vec<f32> {
    poses.iter().flatten().flatten().copied().collect()
}

fn indices(frames: &[usize]) -> Vec<u32> {
    // Frame indices are below the timeline limit, far inside u32.
    frames.iter().map(|&f| f as u32).collect()
}

fn stage_proto(update: StageUpdate) -> proto::StageUpdate {
    proto::StageUpdate {
        sample: update.sample as u32,
        stage: update.stage as u32,
        stages: update.stages as u32,
        window: update.window as u32,
        windows: update.windows as u32,
        frames: indices(&update.frames),
        joints: flat(&update.joints),
    }
}

pub fn response_proto(
    result: GenerateResult,
    job: &Submitted,
) -> Result<proto::GenerateResponse, String> {
    let f = &job.formats;
    let samples = result
        .samples
        .into_iter()
        .map(|s| -> Result<proto::Sample, String> {
            let file = |on: bool, format: &str| -> Result<Vec<u8>, String> {
                if on {
                    sample_file(&s, format, job.fps)
                } else {
                    Ok(Vec::new())
                }
            };
            let (bvh, glb, glb_bones) = (
                file(f.bvh, "bvh")?,
                file(f.glb, "glb")?,
                file(f.glb_bones, "glb_bones")?,
            );
            let feature_dim = s
                .features
                .as_ref()
                .and_then(|f| f.first())
                .map_or(0, Vec::len);
            Ok(proto::Sample {
                joints: if f.joints {
                    flat(&s.joints)
                } else {
                    Vec::new()
                },
                stages: s
                    .stage_frames
                    .iter()
                    .enumerate()
                    .map(|(k, frames)| proto::StageFrames {
                        stage: k as u32 + 1,
                        frames: indices(frames),
                    })
                    .collect(),
                keyframes: s
                    .keyframes
                    .iter()
                    .map(|k| proto::KeyframeReport {
                        frame: k.frame as u32,
                        max_joint_error: k.max_joint_error,
                    })
                    .collect(),
                features: s.features.into_iter().flatten().flatten().collect(),
                feature_dim: feature_dim as u32,
                rotations: s
                    .rotations
                    .filter(|_| f.rotations)
                    .into_iter()
                    .flatten()
                    .flatten()
                    .flatten()
                    .collect(),
                bvh,
                glb,
                glb_bones,
                trust: s.trust,
            })
        })
        .collect::<Result<_, _>>()?;
    let t = result.timings;
    Ok(proto::GenerateResponse {
        model_id: result.model_id,
        fps: job.fps,
        frames: job.frames as u32,
        seed: result.seed,
        samples,
        timings: Some(proto::Timings {
            queue_ms: t.queue_ms,
            text_ms: t.text_ms,
            stage_ms: t.stage_ms,
            total_ms: t.total_ms,
        }),
        windows: job
            .windows
            .iter()
            .map(|w| proto::Window {
                segment: w.segment as u32,
                start: w.start as u32,
                context: w.context as u32,
                frames: w.frames as u32,
            })
            .collect(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grpc_timeouts_parse() {
        let parse = |v: &'static str| {
            let mut m = tonic::metadata::MetadataMap::new();
            m.insert("grpc-timeout", v.parse().unwrap());
            grpc_timeout(&m)
        };
        assert_eq!(parse("1500m"), Some(Duration::from_millis(1500)));
        assert_eq!(parse("2S"), Some(Duration::from_secs(2)));
        assert_eq!(parse("3H"), Some(Duration::from_secs(3 * 3600)));
        assert_eq!(parse("S"), None);
        assert_eq!(parse("123456789S"), None);
        assert_eq!(parse("10x"), None);
        assert_eq!(grpc_timeout(&tonic::metadata::MetadataMap::new()), None);
    }

    #[test]
    fn flat_poses_become_rows() {
        let request = proto::GenerateRequest {
            text: "walk".into(),
            frames: 60,
            keyframes: vec![proto::Keyframe {
                frame: 3,
                joints: (0..66).map(|v| v as f32).collect(),
            }],
            ..Default::default()
        };
        let body = body_from_proto(request).unwrap();
        let kf = &body.keyframes.unwrap()[0];
        assert_eq!(kf.frame, 3);
        assert_eq!(kf.joints.len(), 22);
        assert_eq!(kf.joints[1], vec![3.0, 4.0, 5.0]);
        assert_eq!(body.formats, None);
        assert_eq!(body.foot_lock, None, "absent: the default (on)");
        let off = body_from_proto(proto::GenerateRequest {
            foot_lock: Some(false),
            ..Default::default()
        })
        .unwrap();
        assert_eq!(off.foot_lock, Some(false));

        let short = proto::GenerateRequest {
            keyframes: vec![proto::Keyframe {
                frame: 0,
                joints: vec![0.0; 65],
            }],
            ..Default::default()
        };
        let err = body_from_proto(short).unwrap_err();
        assert_eq!(err.field(), Some("keyframes[0].joints"));
        assert!(err.to_string().contains("must have 66 values"), "{err}");
    }
}
