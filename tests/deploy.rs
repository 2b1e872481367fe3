//! The Kubernetes manifests (deploy/k8s), without a cluster:
//! - built with `kubectl kustomize` and validated against the Kubernetes schemas, with security and
//!   cross-object checks, by deploy/k8s/check.py (`.ci/run` installs what it needs and sets
//!   DRAMA_REQUIRE_K8S_TOOLS=1; elsewhere the test says it was skipped when a tool is missing);
//! - the values that must agree with the binary: the container's flags parsed by the binary's own parser, its
//!   ports, the grace period against drain + shutdown, the CPU request against workers x threads, the user of
//!   the image, and the probe paths, scrape paths and autoscaler metrics asked of a real server on loopback.

mod common;

use std::path::{Path, PathBuf};

use clap::Parser;
use common::*;
use drama::config::ServeConfig;
use serde_yaml::Value;

fn k8s(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy/k8s").join(p)
}

fn yaml(p: &str) -> Vec<Value> {
    let text = std::fs::read_to_string(k8s(p)).unwrap();
    serde_yaml::Deserializer::from_str(&text).map(|d| serde::Deserialize::deserialize(d).unwrap()).collect()
}

fn one(p: &str) -> Value {
    yaml(p).into_iter().next().unwrap()
}

#[derive(Parser)]
struct Serve {
    #[command(flatten)]
    cfg: ServeConfig,
}

/// The Deployment's (or a patch's) planner container and pod spec.
fn planner(deploy: &Value) -> (&Value, &Value) {
    let spec = &deploy["spec"]["template"]["spec"];
    let c = spec["containers"].as_sequence().unwrap().iter().find(|c| c["name"] == "planner").expect("planner");
    (spec, c)
}

/// Parses the container's args with the binary's parser (`serve` and its flags).
fn config(container: &Value) -> ServeConfig {
    let args: Vec<&str> = container["args"].as_sequence().unwrap().iter().map(|a| a.as_str().unwrap()).collect();
    assert_eq!(args[0], "serve", "the container runs `drama serve`");
    let parsed = Serve::try_parse_from(std::iter::once("drama").chain(args[1..].iter().copied()))
        .unwrap_or_else(|e| panic!("the binary refuses the manifest's flags: {e}"));
    parsed.cfg
}

fn cpu(v: &Value) -> usize {
    v.as_str().and_then(|s| s.parse().ok()).unwrap_or_else(|| panic!("whole cores as a string: {v:?}"))
}

/// Grace period, resources and flags of one Deployment shape: `spec` and `container` may come from a patch.
fn check_shape(name: &str, spec: &Value, container: &Value) {
    let cfg = config(container);
    let grace_ms = spec["terminationGracePeriodSeconds"].as_u64().expect("a grace period") * 1000;
    assert!(
        grace_ms > cfg.drain_grace_ms + cfg.shutdown_timeout_ms,
        "{name}: terminationGracePeriodSeconds ({grace_ms} ms) must exceed drain grace ({}) + shutdown timeout ({})",
        cfg.drain_grace_ms,
        cfg.shutdown_timeout_ms
    );
    assert!(cfg.threads_per_worker > 0 && cfg.cpu_threads > 0, "{name}: threads are set, not sized from the node");
    let model_cores = cfg.workers * cfg.threads_per_worker;
    let res = &container["resources"];
    assert_eq!(cpu(&res["requests"]["cpu"]), model_cores, "{name}: CPU request = workers x threads per worker");
    assert_eq!(cpu(&res["limits"]["cpu"]), model_cores, "{name}: CPU limit = request (no throttled bursts)");
    assert_eq!(cfg.cpu_threads, model_cores, "{name}: --cpu-threads shares the same cores");
}

#[test]
fn the_manifests_agree_with_the_binary() {
    let deploy = one("base/deployment.yaml");
    let (spec, c) = planner(&deploy);
    let cfg = config(c);
    check_shape("base", spec, c);
    let port = |name: &str| {
        c["ports"].as_sequence().unwrap().iter().find(|p| p["name"] == name).unwrap()["containerPort"].as_u64().unwrap()
    };
    assert_eq!(port("http"), cfg.http_addr.port() as u64);
    assert_eq!(port("grpc"), cfg.grpc_addr.port() as u64);
    assert!(cfg.http_addr.ip().is_unspecified() && cfg.grpc_addr.ip().is_unspecified(), "reachable from the pod IP");
    let annotations = &deploy["spec"]["template"]["metadata"]["annotations"];
    assert_eq!(annotations["prometheus.io/port"].as_str().unwrap(), cfg.http_addr.port().to_string());

    // the image's user (docker/Dockerfile) is the one the pod runs as
    let dockerfile = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("docker/Dockerfile")).unwrap();
    let uid = spec["securityContext"]["runAsUser"].as_u64().unwrap();
    assert!(dockerfile.contains(&format!("--uid {uid}")), "the Dockerfile creates user {uid}");

    // the overlay's own shape
    let patch = one("overlays/production/deployment-patch.yaml");
    let (pspec, pc) = planner(&patch);
    check_shape("overlays/production", pspec, pc);
    assert_eq!(config(pc).http_addr, cfg.http_addr, "the overlay keeps the ports the Services name");
    assert_eq!(config(pc).grpc_addr, cfg.grpc_addr);
}

#[tokio::test]
async fn probes_scrapes_and_autoscaler_metrics_exist_on_a_real_server() {
    let deploy = one("base/deployment.yaml");
    let (_, c) = planner(&deploy);
    let running = start(test_config()).await;
    for probe in ["startupProbe", "readinessProbe", "livenessProbe"] {
        let path = c[probe]["httpGet"]["path"].as_str().unwrap();
        let resp = http().get(url(&running, path)).send().await.unwrap();
        assert_eq!(resp.status(), 200, "{probe} {path} on a ready server");
    }
    let monitor = one("base/servicemonitor.yaml");
    let path = monitor["spec"]["endpoints"][0]["path"].as_str().unwrap();
    let annotated = deploy["spec"]["template"]["metadata"]["annotations"]["prometheus.io/path"].as_str().unwrap();
    assert_eq!(path, annotated);
    let metrics = http().get(url(&running, path)).send().await.unwrap().text().await.unwrap();
    let exposed =
        |name: &str| metrics.lines().any(|l| l.starts_with(&format!("{name} ")) || l.starts_with(&format!("{name}{{")));
    let hpa = one("base/hpa.yaml");
    for m in hpa["spec"]["metrics"].as_sequence().unwrap() {
        let name = m["pods"]["metric"]["name"].as_str().unwrap();
        assert!(exposed(name), "the autoscaler's {name} is on /metrics");
    }
    for rule in one("prometheus/adapter-rules.yaml")["rules"].as_sequence().unwrap() {
        let query = rule["seriesQuery"].as_str().unwrap();
        let series = query.split('{').next().unwrap();
        assert!(exposed(series), "prometheus-adapter's {series} is on /metrics");
    }
    running.shutdown();
    running.wait().await.unwrap();
}

#[test]
fn the_manifests_build_and_validate_against_the_kubernetes_schemas() {
    let python = python();
    let kubectl = std::env::var("KUBECTL").unwrap_or_else(|_| "kubectl".into());
    let has_kustomize =
        std::process::Command::new(&kubectl).args(["kustomize", "--help"]).output().is_ok_and(|o| o.status.success());
    let needs = [
        (
            python_imports(&python, "kubernetes_validate, yaml"),
            "kubernetes-validate and pyyaml (pip install kubernetes-validate pyyaml)",
        ),
        (has_kustomize, "kubectl with kustomize (apt-get install kubernetes-client)"),
    ];
    if !tools_present("DRAMA_REQUIRE_K8S_TOOLS", &needs) {
        return;
    }
    let out = std::process::Command::new(&python)
        .arg(k8s("check.py"))
        .args(["--kubectl", &kubectl])
        .output()
        .expect("python runs");
    assert!(out.status.success(), "{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    eprint!("{}", String::from_utf8_lossy(&out.stdout));
}
