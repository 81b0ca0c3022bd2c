//! gRPC-level abuse (issue 13, item 3), in-process on the tiny bundle, with a raw HTTP/2
//! client (h2) so that nothing tidies the frames: gRPC messages whose length prefix lies,
//! that claim compression, that are not protobuf, that exceed the size limit; the wrong
//! content type; bytes that are not HTTP/2 after the preface; a thousand streams opened
//! and left hanging. Each gets a non-OK gRPC status, a reset stream or a closed
//! connection; the server stays up and a well-behaved client is served afterwards and
//! meanwhile. (A message that frames but does not decode is INVALID_ARGUMENT, 3, from
//! `api::codec`; one tonic cannot frame is its own INTERNAL, 13; the size limit is
//! OUT_OF_RANGE, 11. The test prints each.)

mod common;

use std::net::SocketAddr;
use std::time::Duration;

use bytes::Bytes;
use common::{grpc_client, grpc_request, Running};
use pmg_server::api::ApiConfig;
use pmg_server::engine::EngineConfig;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

const PATH: &str = "/pmg.v1.MotionGenerator/Generate";

/// What a raw gRPC exchange ended with.
#[derive(Debug, PartialEq)]
enum Outcome {
    /// HTTP status and grpc-status (from the headers or the trailers).
    Answered { http: u16, grpc: Option<String> },
    /// The stream was reset, or the connection closed.
    Refused(String),
}

async fn connect(addr: SocketAddr) -> h2::client::SendRequest<Bytes> {
    let tcp = TcpStream::connect(addr).await.expect("connect");
    let (client, conn) = h2::client::handshake(tcp).await.expect("h2 handshake");
    tokio::spawn(async move {
        let _ = conn.await;
    });
    client
}

/// One request with `content_type` and `body` sent as the whole DATA of the stream.
async fn raw_call(addr: SocketAddr, content_type: &str, body: Vec<u8>) -> Outcome {
    let client = connect(addr).await;
    let mut client = match client.ready().await {
        Ok(c) => c,
        Err(e) => return Outcome::Refused(e.to_string()),
    };
    let request = http::Request::post(format!("http://{addr}{PATH}"))
        .header("content-type", content_type)
        .header("te", "trailers")
        .body(())
        .unwrap();
    let (response, mut send) = match client.send_request(request, false) {
        Ok(x) => x,
        Err(e) => return Outcome::Refused(e.to_string()),
    };
    if let Err(e) = send.send_data(Bytes::from(body), true) {
        return Outcome::Refused(e.to_string());
    }
    let response = match tokio::time::timeout(Duration::from_secs(30), response).await {
        Err(_) => panic!("no answer within 30 s"),
        Ok(Err(e)) => return Outcome::Refused(e.to_string()),
        Ok(Ok(r)) => r,
    };
    let http = response.status().as_u16();
    let mut grpc = response
        .headers()
        .get("grpc-status")
        .map(|v| v.to_str().unwrap().to_string());
    let mut body = response.into_body();
    while let Some(chunk) = body.data().await {
        if chunk.is_err() {
            break;
        }
    }
    if let Ok(Some(trailers)) = body.trailers().await {
        if let Some(v) = trailers.get("grpc-status") {
            grpc = Some(v.to_str().unwrap().to_string());
        }
    }
    Outcome::Answered { http, grpc }
}

/// A gRPC length-prefixed message: flag byte, big-endian length, payload.
fn frame(compressed: u8, declared: u32, payload: &[u8]) -> Vec<u8> {
    let mut v = vec![compressed];
    v.extend_from_slice(&declared.to_be_bytes());
    v.extend_from_slice(payload);
    v
}

/// The server is alive and serves a well-behaved client.
async fn still_serving(r: &Running) {
    let mut client = grpc_client(r.addrs.grpc).await;
    let mut req = grpc_request(40);
    req.steps = Some(2);
    let reply = client
        .generate(req)
        .await
        .expect("a valid request is served");
    assert_eq!(reply.into_inner().samples.len(), 1);
}

#[tokio::test(flavor = "multi_thread")]
async fn malformed_grpc_gets_a_status_or_a_reset_and_the_server_serves_on() {
    let r = common::start_ready(ApiConfig::default(), EngineConfig::default()).await;
    let addr = r.addrs.grpc;
    let valid = {
        use prost::Message;
        let mut req = grpc_request(40);
        req.steps = Some(2);
        req.encode_to_vec()
    };
    let cases: Vec<(&str, &str, Vec<u8>)> = vec![
        (
            "length prefix past the data",
            "application/grpc",
            frame(0, 1000, &valid),
        ),
        (
            "length prefix short of the data",
            "application/grpc",
            frame(0, 3, &valid),
        ),
        ("half a prefix", "application/grpc", vec![0, 0, 0]),
        (
            "compressed without an encoding",
            "application/grpc",
            frame(1, valid.len() as u32, &valid),
        ),
        (
            "flag byte 7",
            "application/grpc",
            frame(7, valid.len() as u32, &valid),
        ),
        (
            "not protobuf",
            "application/grpc",
            frame(0, 64, &[0xff; 64]),
        ),
        (
            "wire type 7",
            "application/grpc",
            frame(0, 2, &[0x0f, 0x01]),
        ),
        (
            "declared 4 GB",
            "application/grpc",
            frame(0, u32::MAX, &[0; 16]),
        ),
        ("over the size limit", "application/grpc", {
            let big = vec![0x0a_u8; 5 * 1024 * 1024];
            frame(0, big.len() as u32, &big)
        }),
        (
            "JSON content type",
            "application/json",
            b"{\"text\": \"walk\"}".to_vec(),
        ),
        ("no body", "application/grpc", Vec::new()),
    ];
    for (name, ct, body) in cases {
        let got = raw_call(addr, ct, body).await;
        println!("{name}: {got:?}");
        if name == "not protobuf" || name == "wire type 7" {
            // a message that frames but does not decode is the client's error
            assert!(
                matches!(&got, Outcome::Answered { grpc: Some(code), .. } if code == "3"),
                "{name}: INVALID_ARGUMENT expected, got {got:?}"
            );
        }
        match &got {
            Outcome::Answered { grpc, http } => {
                let code = grpc.as_deref().unwrap_or("none");
                assert!(
                    code != "0" && (grpc.is_some() || *http >= 400),
                    "{name}: answered OK or without a status: {got:?}"
                );
            }
            Outcome::Refused(_) => {}
        }
    }
    // two messages on a unary call: tonic takes the first as the request
    let mut two = frame(0, valid.len() as u32, &valid);
    two.extend(frame(0, valid.len() as u32, &valid));
    let got = raw_call(addr, "application/grpc", two).await;
    println!("two messages on a unary call: {got:?}");
    assert!(
        matches!(got, Outcome::Answered { http: 200, .. }),
        "{got:?}"
    );
    still_serving(&r).await;

    // bytes that are not HTTP/2 after the connection preface
    let mut tcp = TcpStream::connect(addr).await.unwrap();
    tcp.write_all(b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n")
        .await
        .unwrap();
    tcp.write_all(&[0xff; 512]).await.unwrap();
    let mut buf = vec![0u8; 4096];
    let read = tokio::time::timeout(Duration::from_secs(10), async {
        let mut total = 0;
        loop {
            match tcp.read(&mut buf).await {
                Ok(0) | Err(_) => return total,
                Ok(n) => total += n,
            }
        }
    })
    .await
    .expect("the server closes a connection that does not speak HTTP/2");
    println!("garbage after the preface: {read} bytes back, then closed");
    still_serving(&r).await;
    r.server.stop(Duration::from_secs(10)).await.unwrap();
}

#[tokio::test(flavor = "multi_thread")]
async fn a_thousand_hanging_streams_do_not_stop_the_service() {
    let r = common::start_ready(ApiConfig::default(), EngineConfig::default()).await;
    let addr = r.addrs.grpc;
    // 50 connections x 20 streams whose request bodies never end
    let mut held = Vec::new();
    for _ in 0..50 {
        let mut client = connect(addr).await;
        for _ in 0..20 {
            client = client.ready().await.expect("the server takes the stream");
            let request = http::Request::post(format!("http://{addr}{PATH}"))
                .header("content-type", "application/grpc")
                .header("te", "trailers")
                .body(())
                .unwrap();
            let (response, mut send) = client.send_request(request, false).expect("send");
            send.send_data(Bytes::from(frame(0, 100, &[0x0a])), false)
                .expect("data");
            held.push((response, send));
        }
    }
    // meanwhile: served, on its own connection
    still_serving(&r).await;
    drop(held);
    still_serving(&r).await;
    r.server.stop(Duration::from_secs(10)).await.unwrap();
}
