//! Malformed gRPC on the wire, against the real server on loopback: messages that do not decode, corrupt
//! compression, a compressed flag without `grpc-encoding`, empty and cut-off request streams. Each is the
//! client's mistake (`INVALID_ARGUMENT`, counted like every other rejection), and a bad frame inside PlanStream
//! gets its error in place while the frames after it are still answered. A call is admitted before its message
//! is read.

mod common;

use std::time::Duration;

use bytes::{Buf, BufMut};
use common::*;
use drama::api::pb;
use prost::Message;
use tonic::{
    Code, Request, Status,
    codec::{BufferSettings, Codec, DecodeBuf, Decoder, EncodeBuf, Encoder},
    transport::Channel,
};

/// A client codec that sends raw bytes as the message and decodes the answer as `U`.
struct RawCodec<U>(std::marker::PhantomData<U>);

impl<U> Default for RawCodec<U> {
    fn default() -> Self {
        Self(std::marker::PhantomData)
    }
}

struct RawEncoder;
struct ProstDec<U>(std::marker::PhantomData<U>);

impl Encoder for RawEncoder {
    type Item = Vec<u8>;
    type Error = Status;
    fn encode(&mut self, item: Vec<u8>, buf: &mut EncodeBuf<'_>) -> Result<(), Status> {
        buf.put_slice(&item);
        Ok(())
    }
    fn buffer_settings(&self) -> BufferSettings {
        BufferSettings::default()
    }
}

impl<U: Message + Default> Decoder for ProstDec<U> {
    type Item = U;
    type Error = Status;
    fn decode(&mut self, buf: &mut DecodeBuf<'_>) -> Result<Option<U>, Status> {
        let b = buf.copy_to_bytes(buf.remaining());
        U::decode(b).map(Some).map_err(|e| Status::internal(e.to_string()))
    }
    fn buffer_settings(&self) -> BufferSettings {
        BufferSettings::default()
    }
}

impl<U: Message + Default + Send + 'static> Codec for RawCodec<U> {
    type Encode = Vec<u8>;
    type Decode = U;
    type Encoder = RawEncoder;
    type Decoder = ProstDec<U>;
    fn encoder(&mut self) -> RawEncoder {
        RawEncoder
    }
    fn decoder(&mut self) -> ProstDec<U> {
        ProstDec(std::marker::PhantomData)
    }
}

async fn raw_client(running: &drama::serve::Running) -> tonic::client::Grpc<Channel> {
    let channel = Channel::from_shared(format!("http://{}", running.grpc_addr))
        .unwrap()
        .timeout(Duration::from_secs(30))
        .connect()
        .await
        .unwrap();
    tonic::client::Grpc::new(channel)
}

async fn raw_plan(client: &mut tonic::client::Grpc<Channel>, bytes: Vec<u8>) -> Result<pb::PlanResponse, Status> {
    client.ready().await.unwrap();
    let path = http::uri::PathAndQuery::from_static("/drama.v1.PlannerService/Plan");
    client.unary(Request::new(bytes), path, RawCodec::<pb::PlanResponse>::default()).await.map(|r| r.into_inner())
}

fn counter(metrics: &str, line_start: &str) -> f64 {
    metrics
        .lines()
        .find(|l| l.starts_with(line_start))
        .and_then(|l| l.rsplit(' ').next())
        .and_then(|v| v.parse().ok())
        .unwrap_or(0.0)
}

async fn metrics_text(running: &drama::serve::Running) -> String {
    http().get(url(running, "/metrics")).send().await.unwrap().text().await.unwrap()
}

const PLAN_INVALID: &str = r#"drama_requests_total{code="INVALID_ARGUMENT",method="plan",protocol="grpc"}"#;
const REJECTED_INVALID: &str = r#"drama_rejections_total{reason="invalid"}"#;

/// Messages that do not decode, each a different prost failure.
fn undecodable() -> Vec<(&'static str, Vec<u8>)> {
    let valid = plan_request(5.0, 0.0).encode_to_vec();
    let mut truncated = valid.clone();
    truncated.truncate(valid.len() / 2);
    // field 1 (request_id, a string) sent as a varint
    let wrong_wire_type = vec![0x08, 0x01];
    // field 1 as a length-delimited string holding invalid UTF-8
    let bad_utf8 = vec![0x0a, 0x02, 0xff, 0xfe];
    // field 2 (scene) nested in itself past prost's recursion limit
    let mut deep = Vec::new();
    for _ in 0..200 {
        let mut outer = vec![0x12];
        prost::encoding::encode_varint(deep.len() as u64, &mut outer);
        outer.extend_from_slice(&deep);
        deep = outer;
    }
    vec![
        ("random bytes", (0..64u8).map(|i| i.wrapping_mul(37).wrapping_add(0x8f)).collect()),
        ("truncated message", truncated),
        ("wrong wire type", wrong_wire_type),
        ("invalid UTF-8", bad_utf8),
        ("recursion limit", deep),
    ]
}

#[tokio::test]
async fn messages_that_do_not_decode_are_invalid_argument_and_counted() {
    let running = start(test_config()).await;
    let mut client = raw_client(&running).await;
    let before = metrics_text(&running).await;
    let cases = undecodable();
    for (name, bytes) in &cases {
        let status = raw_plan(&mut client, bytes.clone()).await.expect_err(name);
        assert_eq!(status.code(), Code::InvalidArgument, "{name}: {status:?}");
        assert!(status.message().contains("does not decode"), "{name}: {}", status.message());
    }
    let after = metrics_text(&running).await;
    let n = cases.len() as f64;
    assert_eq!(counter(&after, PLAN_INVALID) - counter(&before, PLAN_INVALID), n, "{after}");
    assert!(counter(&after, REJECTED_INVALID) - counter(&before, REJECTED_INVALID) >= n);
    // the server is fine
    let ok = raw_plan(&mut client, plan_request(5.0, 0.0).encode_to_vec()).await.unwrap();
    assert_eq!(ok.trajectory.unwrap().poses.len(), 8);
    running.shutdown();
    running.wait().await.unwrap();
}

/// One gRPC frame: the compressed flag, the length, the bytes.
fn frame(compressed: bool, payload: &[u8]) -> Vec<u8> {
    let mut out = vec![u8::from(compressed)];
    out.extend_from_slice(&(payload.len() as u32).to_be_bytes());
    out.extend_from_slice(payload);
    out
}

/// POSTs raw HTTP/2 gRPC bytes (prior knowledge, h2c) and returns the grpc-status it answered with (in the
/// headers of a trailers-only answer).
async fn h2_post(running: &drama::serve::Running, body: Vec<u8>, encoding: Option<&str>) -> (String, String) {
    let client = reqwest::Client::builder().http2_prior_knowledge().timeout(Duration::from_secs(30)).build().unwrap();
    let mut req = client
        .post(format!("http://{}/drama.v1.PlannerService/Plan", running.grpc_addr))
        .header("content-type", "application/grpc")
        .header("te", "trailers")
        .body(body);
    if let Some(e) = encoding {
        req = req.header("grpc-encoding", e);
    }
    let resp = req.send().await.unwrap();
    let h = resp.headers();
    let get = |k: &str| h.get(k).and_then(|v| v.to_str().ok()).unwrap_or("").to_string();
    (get("grpc-status"), get("grpc-message"))
}

#[tokio::test]
async fn unreadable_streams_are_invalid_argument_and_counted() {
    let running = start(test_config()).await;
    let before = metrics_text(&running).await;
    let valid = plan_request(5.0, 0.0).encode_to_vec();
    let mut cut_off = frame(false, &valid);
    cut_off.truncate(cut_off.len() - 3);
    let cases: Vec<(&str, Vec<u8>, Option<&str>)> = vec![
        ("corrupt gzip", frame(true, b"this is not gzip at all"), Some("gzip")),
        ("compressed flag without grpc-encoding", frame(true, &valid), None),
        ("empty request stream", Vec::new(), None),
        ("cut-off frame", cut_off, None),
    ];
    for (name, body, enc) in &cases {
        let (status, message) = h2_post(&running, body.clone(), *enc).await;
        assert_eq!(status, "3", "{name}: grpc-status {status} ({message})");
    }
    let after = metrics_text(&running).await;
    let n = cases.len() as f64;
    assert_eq!(counter(&after, PLAN_INVALID) - counter(&before, PLAN_INVALID), n, "{after}");
    // a well-formed frame over the same path plans
    let (status, _) = h2_post(&running, frame(false, &valid), None).await;
    assert_eq!(status, "", "a successful answer carries its status in the trailers");
    running.shutdown();
    running.wait().await.unwrap();
}

#[tokio::test]
async fn a_bad_frame_in_plan_stream_gets_its_error_in_place_and_the_stream_goes_on() {
    let running = start(test_config()).await;
    let mut client = raw_client(&running).await;
    let good = |id: &str| pb::PlanRequest { request_id: id.into(), ..plan_request(5.0, 0.0) }.encode_to_vec();
    let frames =
        vec![good("first"), vec![0xff, 0xff, 0xff], good("third"), vec![0x0a, 0x02, 0xff, 0xfe], good("fifth")];
    client.ready().await.unwrap();
    let path = http::uri::PathAndQuery::from_static("/drama.v1.PlannerService/PlanStream");
    let resp = client
        .streaming(Request::new(tokio_stream::iter(frames)), path, RawCodec::<pb::PlanStreamResponse>::default())
        .await
        .unwrap();
    let mut stream = resp.into_inner();
    let mut answers = Vec::new();
    while let Some(a) = stream.message().await.unwrap() {
        answers.push(a);
    }
    assert_eq!(answers.len(), 5, "one answer per frame: {answers:?}");
    for (i, id) in [(0, "first"), (2, "third"), (4, "fifth")] {
        assert_eq!(answers[i].request_id, id);
        assert!(matches!(answers[i].result, Some(pb::plan_stream_response::Result::Plan(_))), "{i}");
    }
    for i in [1, 3] {
        let Some(pb::plan_stream_response::Result::Error(e)) = &answers[i].result else { panic!("{i}: {answers:?}") };
        assert_eq!(e.code, "INVALID_ARGUMENT");
    }
    let m = metrics_text(&running).await;
    let stream_invalid = r#"drama_requests_total{code="INVALID_ARGUMENT",method="plan_stream",protocol="grpc"}"#;
    assert_eq!(counter(&m, stream_invalid), 2.0, "{m}");
    running.shutdown();
    running.wait().await.unwrap();
}

#[tokio::test]
async fn grpc_admits_before_reading_the_body() {
    let mut cfg = test_config();
    cfg.max_inflight = 1;
    let running = start(cfg).await;
    // a Plan whose message never arrives holds the only in-flight slot while tonic waits for it
    let (tx, rx) = tokio::sync::mpsc::channel::<Vec<u8>>(1);
    let mut client = raw_client(&running).await;
    client.ready().await.unwrap();
    let held = tokio::spawn(async move {
        let path = http::uri::PathAndQuery::from_static("/drama.v1.PlannerService/Plan");
        let body = tokio_stream::wrappers::ReceiverStream::new(rx);
        client.client_streaming(Request::new(body), path, RawCodec::<pb::PlanResponse>::default()).await
    });
    let inflight = r#"drama_inflight_requests "#;
    let mut admitted = false;
    for _ in 0..1000 {
        if counter(&metrics_text(&running).await, inflight) == 1.0 {
            admitted = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    assert!(admitted, "the gRPC call was admitted before its message arrived");
    // a second one is refused at once on both surfaces
    let status = grpc(&running).await.plan(plan_request(5.0, 0.0)).await.unwrap_err();
    assert_eq!(status.code(), Code::ResourceExhausted, "{status:?}");
    let (code, _) = post_raw(&running, "/v1/plan", to_json(&plan_request(5.0, 0.0))).await;
    assert_eq!(code.as_u16(), 429);
    // the held one gets its message and is planned; the slot is free again afterwards
    tx.send(plan_request(5.0, 0.0).encode_to_vec()).await.unwrap();
    drop(tx);
    let planned = tokio::time::timeout(Duration::from_secs(60), held).await.expect("an answer").unwrap();
    assert_eq!(planned.expect("planned").into_inner().trajectory.unwrap().poses.len(), 8);
    let mut again = false;
    for _ in 0..1000 {
        if grpc(&running).await.plan(plan_request(5.0, 0.0)).await.is_ok() {
            again = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    assert!(again, "the slot is free again");
    running.shutdown();
    running.wait().await.unwrap();
}
