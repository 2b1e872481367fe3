//! Shared helpers of the black-box tests: a real server on ephemeral loopback ports, real gRPC and HTTP
//! clients, and request builders.
#![allow(dead_code)]

use std::time::Duration;

use drama::{
    api::pb::{self, planner_service_client::PlannerServiceClient},
    config::ServeConfig,
    planner::Planners,
    serve::{self, Running},
};
use tonic::transport::Channel;

/// The Python the tests drive (`DRAMA_PYTHON`, else `python3`).
pub fn python() -> String {
    std::env::var("DRAMA_PYTHON").unwrap_or_else(|_| "python3".into())
}

/// Whether `python` can import `modules` (comma-separated, as in an `import` line).
pub fn python_imports(python: &str, modules: &str) -> bool {
    std::process::Command::new(python)
        .args(["-c", &format!("import {modules}")])
        .output()
        .is_ok_and(|o| o.status.success())
}

/// For a test that needs tools from outside the crate: `needs` pairs each tool's presence with how to install
/// it. Returns whether the test can run; when something is missing the test is skipped with a message, unless
/// `required_env` is `1` (CI installs the tools and sets it), where that is a failure.
pub fn tools_present(required_env: &str, needs: &[(bool, &str)]) -> bool {
    let missing: Vec<&str> = needs.iter().filter(|(present, _)| !present).map(|&(_, what)| what).collect();
    if missing.is_empty() {
        return true;
    }
    let required = std::env::var(required_env).is_ok_and(|v| v == "1");
    assert!(!required, "{required_env}=1 but missing: {}", missing.join(", "));
    eprintln!("SKIPPED: missing {}", missing.join(", "));
    false
}

/// A test configuration: loopback, ephemeral ports, no drain grace.
pub fn test_config() -> ServeConfig {
    let mut cfg = ServeConfig::defaults();
    cfg.http_addr = "127.0.0.1:0".parse().unwrap();
    cfg.grpc_addr = "127.0.0.1:0".parse().unwrap();
    cfg.drain_grace_ms = 0;
    cfg.shutdown_timeout_ms = 5_000;
    cfg.cpu_threads = 2;
    // Rule-based planners only; the model tests serve a small configuration of the network explicitly.
    cfg.model_variant = "none".into();
    cfg
}

/// Starts the real server with the planners the configuration names.
pub async fn start(cfg: ServeConfig) -> Running {
    let planners = Planners::from_config(&cfg).unwrap();
    serve::start(cfg, planners).await.expect("server starts")
}

/// A tonic client of the running server.
pub async fn grpc(running: &Running) -> PlannerServiceClient<Channel> {
    let channel = Channel::from_shared(format!("http://{}", running.grpc_addr))
        .unwrap()
        .timeout(Duration::from_secs(30))
        .connect()
        .await
        .expect("gRPC connects");
    PlannerServiceClient::new(channel).max_decoding_message_size(256 << 20).max_encoding_message_size(256 << 20)
}

/// The base URL of the REST server.
pub fn url(running: &Running, path: &str) -> String {
    format!("http://{}{path}", running.http_addr)
}

/// An HTTP client with a bounded timeout.
pub fn http() -> reqwest::Client {
    reqwest::Client::builder().timeout(Duration::from_secs(30)).build().unwrap()
}

/// A valid ego status.
pub fn ego(vx: f64, vy: f64) -> pb::EgoStatus {
    pb::EgoStatus {
        velocity: Some(pb::Vector2 { x: vx, y: vy }),
        acceleration: Some(pb::Vector2 { x: 0.0, y: 0.0 }),
        driving_command: pb::DrivingCommand::Straight as i32,
    }
}

/// A minimal valid plan request for the constant-velocity planner.
pub fn plan_request(vx: f64, vy: f64) -> pb::PlanRequest {
    pb::PlanRequest {
        request_id: String::new(),
        scene: Some(pb::SceneBundle { scene_id: "test".into(), ego: Some(ego(vx, vy)), ..Default::default() }),
        options: None,
    }
}

/// serde_json writes non-finite floats as `null`; proto3 JSON spells them as strings. pbjson skips unset
/// fields, so in these messages every `null` is a non-finite float.
struct Proto3Floats;

impl serde_json::ser::Formatter for Proto3Floats {
    fn write_null<W: ?Sized + std::io::Write>(&mut self, writer: &mut W) -> std::io::Result<()> {
        writer.write_all(b"\"NaN\"")
    }
}

/// A message as proto3 JSON bytes (`None` for what pbjson cannot print, e.g. an unknown enum value).
pub fn try_to_json<T: serde::Serialize>(body: &T) -> Option<Vec<u8>> {
    let mut out = Vec::new();
    let mut ser = serde_json::Serializer::with_formatter(&mut out, Proto3Floats);
    body.serialize(&mut ser).ok()?;
    Some(out)
}

/// A message as proto3 JSON bytes.
pub fn to_json<T: serde::Serialize>(body: &T) -> Vec<u8> {
    try_to_json(body).expect("serialisable")
}

/// POSTs raw bytes; returns the status and the parsed body.
pub async fn post_raw(running: &Running, path: &str, body: Vec<u8>) -> (reqwest::StatusCode, serde_json::Value) {
    let resp = http()
        .post(url(running, path))
        .header("content-type", "application/json")
        .body(body)
        .send()
        .await
        .expect("HTTP request");
    let status = resp.status();
    (status, resp.json().await.expect("JSON body"))
}

/// POSTs a message as proto3 JSON; returns the status and the parsed body.
pub async fn post_json<T: serde::Serialize>(
    running: &Running,
    path: &str,
    body: &T,
) -> (reqwest::StatusCode, serde_json::Value) {
    let resp = http()
        .post(url(running, path))
        .header("content-type", "application/json")
        .body(to_json(body))
        .send()
        .await
        .expect("HTTP request");
    let status = resp.status();
    let value = resp.json().await.expect("JSON body");
    (status, value)
}

/// The field paths of a REST error body.
pub fn http_fields(body: &serde_json::Value) -> Vec<String> {
    body["error"]["details"]
        .as_array()
        .map(|a| a.iter().map(|d| d["field"].as_str().unwrap_or_default().to_string()).collect())
        .unwrap_or_default()
}

/// The field paths of a gRPC status's google.rpc.BadRequest.
pub fn grpc_fields(status: &tonic::Status) -> Vec<String> {
    use tonic_types::StatusExt;
    status
        .get_details_bad_request()
        .map(|b| b.field_violations.into_iter().map(|v| v.field).collect())
        .unwrap_or_default()
}

/// Runs the `drama` binary with `args`, asserts it succeeded and parses its standard output as JSON.
pub fn drama_json(args: &[&str]) -> serde_json::Value {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_drama")).args(args).output().unwrap();
    assert!(out.status.success(), "drama {args:?}: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&out.stdout)))
}
