//! The gRPC service end to end, with the generated client: unary and stream
//! shapes, stream order, stream final == unary for the same seed, health,
//! reflection, client deadlines and metrics.

mod common;

use common::{grpc_request, server};
use pmg_server::api::grpc::proto::{self, generate_stream_response::Event};
use std::time::Duration;
use tokio_stream::StreamExt;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;
use tonic_health::pb::HealthCheckRequest;

#[tokio::test(flavor = "multi_thread")]
async fn unary_generate() {
    let mut client = common::grpc_client(server().grpc).await;
    let response = client.generate(grpc_request(40)).await.expect("Generate");
    assert!(response.metadata().get("x-request-id").is_some());
    let r = response.into_inner();
    assert_eq!(r.model_id, "pmg-tiny-random");
    assert_eq!((r.fps, r.frames, r.seed), (20.0, 40, 42));
    assert_eq!(r.samples.len(), 1);
    let s = &r.samples[0];
    assert_eq!(s.joints.len(), 40 * 22 * 3);
    assert!(s.features.is_empty());
    assert_eq!(s.feature_dim, 0);
    let mut produced: Vec<u32> = s.stages.iter().flat_map(|st| st.frames.clone()).collect();
    produced.sort();
    assert_eq!(produced, (1..39).collect::<Vec<u32>>());
    assert_eq!(
        s.keyframes.iter().map(|k| k.frame).collect::<Vec<_>>(),
        [0, 39]
    );
    assert!(r.timings.is_some());
}

#[tokio::test(flavor = "multi_thread")]
async fn features_on_request() {
    let mut client = common::grpc_client(server().grpc).await;
    let mut req = grpc_request(24);
    req.formats = vec!["joints".into(), "features".into()];
    req.samples = Some(2);
    let r = client.generate(req).await.expect("Generate").into_inner();
    assert_eq!(r.samples.len(), 2);
    for s in &r.samples {
        assert_eq!(s.feature_dim, 267);
        assert_eq!(s.features.len(), 24 * 267);
        assert_eq!(s.joints.len(), 24 * 66);
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn rotations_and_the_foot_lock_on_request() {
    let mut client = common::grpc_client(server().grpc).await;
    let mut req = grpc_request(24);
    req.formats = vec!["rotations".into()];
    req.foot_lock = Some(false);
    let r = client.generate(req).await.expect("Generate").into_inner();
    let s = &r.samples[0];
    assert!(s.joints.is_empty(), "joints were not asked for");
    assert_eq!(s.rotations.len(), 24 * 22 * 4);
    for q in s.rotations.chunks_exact(4) {
        let n = q.iter().map(|v| v * v).sum::<f32>().sqrt();
        assert!((n - 1.0).abs() < 1e-5, "unit quaternion {q:?}");
    }
    assert!(s.keyframes.iter().all(|k| k.max_joint_error < 1e-4));
}

#[tokio::test(flavor = "multi_thread")]
async fn the_self_check_is_on_by_default_and_reports_its_trust() {
    let mut client = common::grpc_client(server().grpc).await;
    let mut req = grpc_request(48);
    req.keyframes = common::golden_keyframes()
        .iter()
        .map(|k| pmg_server::api::grpc::proto::Keyframe {
            frame: k["frame"].as_u64().unwrap() as u32,
            joints: k["joints"]
                .as_array()
                .unwrap()
                .iter()
                .flat_map(|xyz| {
                    xyz.as_array()
                        .unwrap()
                        .iter()
                        .map(|v| v.as_f64().unwrap() as f32)
                })
                .collect(),
        })
        .collect();
    let checked = client
        .generate(req.clone())
        .await
        .expect("Generate")
        .into_inner();
    req.self_check = Some(false);
    let plain = client.generate(req).await.expect("Generate").into_inner();
    let trust = checked.samples[0].trust;
    assert!((0.0..=1.0).contains(&trust), "{trust}");
    assert_eq!(plain.samples[0].trust, 1.0);
    assert_eq!(
        trust < 1.0,
        checked.samples[0].joints != plain.samples[0].joints
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn stream_sends_each_stage_then_the_unary_result() {
    let mut client = common::grpc_client(server().grpc).await;
    let mut req = grpc_request(48);
    req.samples = Some(2);
    let mut stream = client
        .generate_stream(req.clone())
        .await
        .expect("GenerateStream")
        .into_inner();
    let mut updates = Vec::new();
    let mut done = None;
    while let Some(message) = stream.next().await {
        match message.expect("stream message").event.expect("an event") {
            Event::Stage(update) => {
                assert!(done.is_none(), "no stage after done");
                updates.push(update);
            }
            Event::Done(response) => done = Some(response),
            Event::Window(w) => panic!("a request of one window has no window events: {w:?}"),
        }
    }
    let done = done.expect("a final message");
    assert_eq!(done.windows.len(), 1, "one window");

    for sample in 0..2u32 {
        let mine: Vec<&proto::StageUpdate> =
            updates.iter().filter(|u| u.sample == sample).collect();
        let stages = mine[0].stages as usize;
        assert_eq!(mine.len(), stages, "one update per stage");
        let final_sample = &done.samples[sample as usize];
        assert_eq!(final_sample.stages.len(), stages);
        for (k, update) in mine.iter().enumerate() {
            assert_eq!(update.stage as usize, k + 1, "in stage order");
            assert_eq!(update.frames, final_sample.stages[k].frames);
            assert_eq!(update.joints.len(), update.frames.len() * 66);
            assert!(update.joints.iter().all(|v| v.is_finite()));
            // the output stages run on the frames obtained so far: the last stage's
            // update is the final motion's
            if k + 1 < stages {
                continue;
            }
            for (i, &f) in update.frames.iter().enumerate() {
                let streamed = &update.joints[i * 66..(i + 1) * 66];
                let last = &final_sample.joints[f as usize * 66..(f as usize + 1) * 66];
                for (a, b) in streamed.iter().zip(last) {
                    assert!((a - b).abs() <= 1e-5, "frame {f}: {a} vs {b}");
                }
            }
        }
    }

    let unary = client.generate(req).await.expect("Generate").into_inner();
    assert_eq!(unary.seed, done.seed);
    assert_eq!(unary.samples.len(), done.samples.len());
    for (a, b) in unary.samples.iter().zip(&done.samples) {
        assert_eq!(a.stages, b.stages);
        assert_eq!(a.joints.len(), b.joints.len());
        for (x, y) in a.joints.iter().zip(&b.joints) {
            assert!(
                (x - y).abs() <= 1e-5,
                "stream final differs from unary: {x} vs {y}"
            );
        }
        for (x, y) in a.keyframes.iter().zip(&b.keyframes) {
            assert_eq!(x.frame, y.frame);
            assert!((x.max_joint_error - y.max_joint_error).abs() <= 1e-5);
        }
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn health_reports_serving() {
    let mut health = HealthClient::new(common::grpc_channel(server().grpc).await);
    for service in ["", "pmg.v1.MotionGenerator"] {
        let status = health
            .check(HealthCheckRequest {
                service: service.into(),
            })
            .await
            .expect("Check")
            .into_inner()
            .status;
        assert_eq!(status, ServingStatus::Serving as i32, "service {service:?}");
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn health_follows_readiness() {
    let bundle = common::load_bundle();
    let server = common::start_server(bundle.clone(), Default::default()).await;
    let mut health = HealthClient::new(common::grpc_channel(server.grpc_addr()).await);
    let check = |health: &mut HealthClient<_>| {
        let mut health = health.clone();
        async move {
            health
                .check(HealthCheckRequest {
                    service: "pmg.v1.MotionGenerator".into(),
                })
                .await
                .unwrap()
                .into_inner()
                .status
        }
    };
    assert_eq!(check(&mut health).await, ServingStatus::NotServing as i32);
    let mut client = common::grpc_client(server.grpc_addr()).await;
    let err = client.generate(grpc_request(20)).await.unwrap_err();
    assert_eq!(err.code(), tonic::Code::Unavailable);

    common::make_ready(&server, bundle, common::engine_config(8, 8)).await;
    assert_eq!(check(&mut health).await, ServingStatus::Serving as i32);

    server.begin_shutdown().await;
    assert_eq!(check(&mut health).await, ServingStatus::NotServing as i32);
    let err = client.generate(grpc_request(20)).await.unwrap_err();
    assert_eq!(err.code(), tonic::Code::Unavailable);
    assert_eq!(
        err.metadata().get("pmg-error-type").unwrap(),
        "shutting_down"
    );
    server.stop(Duration::from_secs(10)).await.unwrap();
}

#[tokio::test(flavor = "multi_thread")]
async fn reflection_lists_the_services() {
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
    use tonic_reflection::pb::v1::ServerReflectionRequest;

    let mut client = ServerReflectionClient::new(common::grpc_channel(server().grpc).await);
    let request = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut responses = client
        .server_reflection_info(tokio_stream::once(request))
        .await
        .expect("ServerReflectionInfo")
        .into_inner();
    let response = responses.next().await.expect("a response").expect("ok");
    let Some(MessageResponse::ListServicesResponse(list)) = response.message_response else {
        panic!("unexpected reflection answer: {response:?}");
    };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    for wanted in ["pmg.v1.MotionGenerator", "grpc.health.v1.Health"] {
        assert!(names.iter().any(|n| n == wanted), "{wanted} in {names:?}");
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn client_deadlines_give_deadline_exceeded() {
    let mut client = common::grpc_client(server().grpc).await;
    let mut req = grpc_request(196);
    req.steps = Some(50);
    req.samples = Some(8);
    let mut call = tonic::Request::new(req);
    call.set_timeout(Duration::from_millis(100));
    let err = client.generate(call).await.unwrap_err();
    assert_eq!(err.code(), tonic::Code::DeadlineExceeded, "{err:?}");
}

#[tokio::test(flavor = "multi_thread")]
async fn grpc_requests_are_counted() {
    let addrs = server();
    let labels = [("protocol", "grpc"), ("outcome", "ok")];
    let before = common::metrics_text(addrs).await;
    let mut client = common::grpc_client(addrs.grpc).await;
    client.generate(grpc_request(20)).await.expect("Generate");
    let after = common::metrics_text(addrs).await;
    let name = "pmg_requests_total";
    assert!(common::metric(&after, name, &labels) > common::metric(&before, name, &labels));
}
