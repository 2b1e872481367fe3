//! The `drama` binary itself: `serve` until SIGTERM (exit 0), and `plan --request` offline.

mod common;

use std::{
    io::{BufRead, BufReader},
    net::SocketAddr,
    process::{Child, Command, Stdio},
    sync::mpsc,
    time::Duration,
};

use common::*;
use drama::api::pb;

const BIN: &str = env!("CARGO_BIN_EXE_drama");

/// Starts `drama serve` on ephemeral loopback ports; returns the child and its HTTP and gRPC addresses once it
/// logs that it is ready.
fn spawn_server(extra: &[&str]) -> (Child, SocketAddr, SocketAddr) {
    let mut child = Command::new(BIN)
        .args(["serve", "--http-addr", "127.0.0.1:0", "--grpc-addr", "127.0.0.1:0", "--log-json", "--model-variant", "none"])
        .args(extra)
        .env_remove("RUST_LOG")
        .stderr(Stdio::piped())
        .stdout(Stdio::null())
        .spawn()
        .expect("drama serve starts");
    let stderr = child.stderr.take().unwrap();
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    loop {
        let line = rx.recv_timeout(Duration::from_secs(60)).expect("server logs readiness within 60 s");
        let Ok(v) = serde_json::from_str::<serde_json::Value>(&line) else { continue };
        let fields = &v["fields"];
        if fields["message"].as_str().is_some_and(|m| m.starts_with("ready")) {
            let http = fields["http_addr"].as_str().unwrap().parse().unwrap();
            let grpc = fields["grpc_addr"].as_str().unwrap().parse().unwrap();
            // Keep draining stderr so the child never blocks on a full pipe.
            std::thread::spawn(move || while rx.recv().is_ok() {});
            return (child, http, grpc);
        }
    }
}

fn sigterm(child: &Child) {
    // SAFETY: kill(2) with a pid we own and a valid signal number.
    let rc = unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    assert_eq!(rc, 0);
}

fn wait_with_timeout(child: &mut Child, secs: u64) -> std::process::ExitStatus {
    for _ in 0..secs * 20 {
        if let Some(status) = child.try_wait().unwrap() {
            return status;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let _ = child.kill();
    panic!("process did not exit within {secs} s");
}

#[tokio::test]
async fn serve_exits_zero_on_sigterm_after_draining() {
    let (mut child, http_addr, grpc_addr) = spawn_server(&["--drain-grace-ms", "300"]);
    let client = http();
    let ready = client.get(format!("http://{http_addr}/readyz")).send().await.unwrap();
    assert_eq!(ready.status(), 200);
    let channel = tonic::transport::Channel::from_shared(format!("http://{grpc_addr}")).unwrap().connect().await.unwrap();
    let mut grpc = pb::planner_service_client::PlannerServiceClient::new(channel);
    grpc.plan(plan_request(2.0, 0.0)).await.unwrap();

    sigterm(&child);
    // During the grace period the server still answers, but reports not ready.
    tokio::time::sleep(Duration::from_millis(100)).await;
    let ready = client.get(format!("http://{http_addr}/readyz")).send().await.unwrap();
    assert_eq!(ready.status(), 503);
    let status = tokio::task::spawn_blocking(move || wait_with_timeout(&mut child, 30)).await.unwrap();
    assert_eq!(status.code(), Some(0), "{status:?}");
}

#[test]
fn plan_command_runs_a_request_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("req.json");
    std::fs::write(&path, to_json(&plan_request(4.0, 3.0))).unwrap();
    let out = Command::new(BIN).args(["plan", "--model-variant", "none", "--request"]).arg(&path).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let resp: pb::PlanResponse = serde_json::from_slice(&out.stdout).unwrap();
    assert!((resp.trajectory.unwrap().poses[1].x - 5.0).abs() < 1e-6);

    std::fs::write(&path, br#"{"scene": {}}"#).unwrap();
    let out = Command::new(BIN).args(["plan", "--model-variant", "none", "--request"]).arg(&path).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(err["error"]["details"][0]["field"], "scene.ego");
}

#[test]
fn serve_help_documents_every_knob() {
    let out = Command::new(BIN).args(["serve", "--help"]).output().unwrap();
    let help = String::from_utf8(out.stdout).unwrap();
    for flag in ["--http-addr", "--grpc-addr", "--max-request-bytes", "--max-batch-size", "--workers", "DRAMA_HTTP_ADDR"] {
        assert!(help.contains(flag), "{flag} missing from serve --help");
    }
}
