//! The `/metrics` exposition checked by Prometheus's own parser and linter (`promtool check metrics`).
//! `.ci/run` installs promtool (Debian's prometheus package) and sets DRAMA_REQUIRE_PROMTOOL=1; elsewhere the
//! test says it was skipped when promtool is missing.

mod common;

use std::{
    io::Write,
    process::{Command, Stdio},
};

use common::*;

#[tokio::test]
async fn promtool_accepts_the_exposition() {
    let required = std::env::var("DRAMA_REQUIRE_PROMTOOL").is_ok_and(|v| v == "1");
    if Command::new("promtool").arg("--version").output().is_err() {
        assert!(!required, "DRAMA_REQUIRE_PROMTOOL=1 but promtool is not installed");
        eprintln!("SKIPPED: promtool not installed (apt-get install prometheus)");
        return;
    }
    let running = start(test_config()).await;
    let mut client = grpc(&running).await;
    client.plan(plan_request(1.0, 0.0)).await.unwrap();
    let _ = client.plan(drama::api::pb::PlanRequest::default()).await;
    let text = http().get(url(&running, "/metrics")).send().await.unwrap().text().await.unwrap();
    running.shutdown();
    running.wait().await.unwrap();

    let mut child = Command::new("promtool")
        .args(["check", "metrics"])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    child.stdin.take().unwrap().write_all(text.as_bytes()).unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "promtool rejected /metrics:\n{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}
