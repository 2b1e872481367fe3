//! TLS and mutual TLS on both ports, against the real server on loopback, with certificates from a CA the
//! test makes (rcgen): real TLS clients (reqwest on rustls, tonic's TLS channel) plan over HTTPS and gRPC-TLS,
//! a plain-text client or one without a client certificate is refused, and a certificate replaced on disk is
//! picked up by new connections while an open one carries on.

mod common;

use std::{path::Path, time::Duration};

use common::*;
use drama::api::pb;
use rcgen::{BasicConstraints, Certificate, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, KeyPair};
use tonic::transport::{Certificate as TonicCert, Channel, ClientTlsConfig, Identity};

/// A CA, and certificates it signs.
struct Ca {
    cert: Certificate,
    key: KeyPair,
}

impl Ca {
    fn new(name: &str) -> Self {
        let mut params = CertificateParams::new(Vec::<String>::new()).unwrap();
        params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
        params.distinguished_name.push(DnType::CommonName, name);
        let key = KeyPair::generate().unwrap();
        let cert = params.self_signed(&key).unwrap();
        Self { cert, key }
    }

    /// A leaf certificate and its key, as PEM.
    fn issue(&self, names: &[&str], purpose: ExtendedKeyUsagePurpose) -> (String, String) {
        let mut params = CertificateParams::new(names.iter().map(|s| s.to_string()).collect::<Vec<_>>()).unwrap();
        params.distinguished_name.push(DnType::CommonName, names.first().copied().unwrap_or("client"));
        params.extended_key_usages = vec![purpose];
        let key = KeyPair::generate().unwrap();
        let cert = params.signed_by(&key, &self.cert, &self.key).unwrap();
        (cert.pem(), key.serialize_pem())
    }

    fn pem(&self) -> String {
        self.cert.pem()
    }
}

/// Writes a server certificate for localhost / 127.0.0.1 signed by `ca` into `dir`.
fn write_server_cert(ca: &Ca, dir: &Path) {
    let (cert, key) = ca.issue(&["localhost", "127.0.0.1"], ExtendedKeyUsagePurpose::ServerAuth);
    std::fs::write(dir.join("server.pem"), cert).unwrap();
    std::fs::write(dir.join("server.key"), key).unwrap();
}

fn tls_config(dir: &Path, client_ca: Option<&Ca>) -> drama::config::ServeConfig {
    let mut cfg = test_config();
    cfg.tls_cert = Some(dir.join("server.pem"));
    cfg.tls_key = Some(dir.join("server.key"));
    if let Some(ca) = client_ca {
        std::fs::write(dir.join("clients.pem"), ca.pem()).unwrap();
        cfg.tls_client_ca = Some(dir.join("clients.pem"));
    }
    cfg
}

fn https(ca: &Ca, identity: Option<(&str, &str)>) -> reqwest::Client {
    let mut b = reqwest::Client::builder()
        .use_rustls_tls()
        .tls_built_in_root_certs(false)
        .add_root_certificate(reqwest::Certificate::from_pem(ca.pem().as_bytes()).unwrap())
        .timeout(Duration::from_secs(30));
    if let Some((cert, key)) = identity {
        b = b.identity(reqwest::Identity::from_pem(format!("{cert}{key}").as_bytes()).unwrap());
    }
    b.build().unwrap()
}

async fn grpc_tls(
    running: &drama::serve::Running,
    ca: &Ca,
    identity: Option<(&str, &str)>,
) -> Result<Channel, tonic::transport::Error> {
    let mut tls = ClientTlsConfig::new().ca_certificate(TonicCert::from_pem(ca.pem())).domain_name("localhost");
    if let Some((cert, key)) = identity {
        tls = tls.identity(Identity::from_pem(cert, key));
    }
    Channel::from_shared(format!("https://{}", running.grpc_addr)).unwrap().tls_config(tls)?.connect().await
}

async fn plan_over_https(client: &reqwest::Client, running: &drama::serve::Running) -> reqwest::Result<u16> {
    let resp = client
        .post(format!("https://{}/v1/plan", running.http_addr))
        .header("content-type", "application/json")
        .body(to_json(&plan_request(3.0, 0.0)))
        .send()
        .await?;
    Ok(resp.status().as_u16())
}

#[tokio::test]
async fn both_ports_speak_tls_and_refuse_plain_text() {
    let dir = tempfile::tempdir().unwrap();
    let ca = Ca::new("drama test CA");
    write_server_cert(&ca, dir.path());
    let running = start(tls_config(dir.path(), None)).await;
    assert_eq!(plan_over_https(&https(&ca, None), &running).await.unwrap(), 200);
    let ch = grpc_tls(&running, &ca, None).await.unwrap();
    let resp = pb::planner_service_client::PlannerServiceClient::new(ch).plan(plan_request(3.0, 0.0)).await.unwrap();
    assert_eq!(resp.into_inner().trajectory.unwrap().poses.len(), 8);
    // plain text gets no answer
    let plain = http().get(format!("http://{}/healthz", running.http_addr)).send().await;
    assert!(plain.is_err() || !plain.unwrap().status().is_success());
    let plain = Channel::from_shared(format!("http://{}", running.grpc_addr)).unwrap().connect().await;
    if let Ok(ch) = plain {
        let r = pb::planner_service_client::PlannerServiceClient::new(ch).plan(plan_request(3.0, 0.0)).await;
        assert!(r.is_err(), "a plain-text gRPC call is not planned");
    }
    // a client that does not trust the server's CA is refused by itself
    let other = Ca::new("someone else");
    assert!(plan_over_https(&https(&other, None), &running).await.is_err());
    running.shutdown();
    running.wait().await.unwrap();
}

#[tokio::test]
async fn mutual_tls_needs_a_client_certificate_from_the_ca() {
    let dir = tempfile::tempdir().unwrap();
    let ca = Ca::new("drama test CA");
    write_server_cert(&ca, dir.path());
    let clients = Ca::new("fleet clients");
    let running = start(tls_config(dir.path(), Some(&clients))).await;
    let (cert, key) = clients.issue(&["vehicle-17"], ExtendedKeyUsagePurpose::ClientAuth);
    let stranger = Ca::new("not the fleet");
    let (bad_cert, bad_key) = stranger.issue(&["intruder"], ExtendedKeyUsagePurpose::ClientAuth);

    assert_eq!(plan_over_https(&https(&ca, Some((&cert, &key))), &running).await.unwrap(), 200);
    assert!(plan_over_https(&https(&ca, None), &running).await.is_err(), "no client certificate");
    assert!(plan_over_https(&https(&ca, Some((&bad_cert, &bad_key))), &running).await.is_err(), "wrong CA");

    let ch = grpc_tls(&running, &ca, Some((&cert, &key))).await.unwrap();
    pb::planner_service_client::PlannerServiceClient::new(ch).plan(plan_request(3.0, 0.0)).await.unwrap();
    for identity in [None, Some((bad_cert.as_str(), bad_key.as_str()))] {
        // the refusal surfaces at connect or at the first call, depending on when the client notices
        if let Ok(ch) = grpc_tls(&running, &ca, identity).await {
            let r = pb::planner_service_client::PlannerServiceClient::new(ch).plan(plan_request(3.0, 0.0)).await;
            assert!(r.is_err(), "refused without a certificate from the fleet CA");
        }
    }
    running.shutdown();
    running.wait().await.unwrap();
}

#[tokio::test]
async fn a_replaced_certificate_is_picked_up_without_dropping_connections() {
    let dir = tempfile::tempdir().unwrap();
    let first = Ca::new("first CA");
    write_server_cert(&first, dir.path());
    let running = start(tls_config(dir.path(), None)).await;
    let open = grpc_tls(&running, &first, None).await.unwrap();
    let mut open_client = pb::planner_service_client::PlannerServiceClient::new(open);
    open_client.plan(plan_request(3.0, 0.0)).await.unwrap();

    // the operator renews the certificate (here: from another CA, so the test can tell them apart)
    let second = Ca::new("second CA");
    write_server_cert(&second, dir.path());
    let mut renewed = false;
    for _ in 0..200 {
        if plan_over_https(&https(&second, None), &running).await.is_ok() {
            renewed = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert!(renewed, "new connections get the new certificate");
    assert!(plan_over_https(&https(&first, None), &running).await.is_err(), "and not the old one");
    // the connection opened before the renewal still works
    open_client.plan(plan_request(4.0, 0.0)).await.unwrap();
    running.shutdown();
    running.wait().await.unwrap();
}

#[test]
fn a_bad_certificate_file_stops_start_up_with_its_name() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("server.pem"), "garbage").unwrap();
    std::fs::write(dir.path().join("server.key"), "garbage").unwrap();
    let cfg = tls_config(dir.path(), None);
    let rt = tokio::runtime::Runtime::new().unwrap();
    let planners = drama::planner::Planners::from_config(&cfg).unwrap();
    let err = rt.block_on(drama::serve::start(cfg, planners)).err().expect("start-up fails");
    let text = format!("{err:#}");
    assert!(text.contains("server.pem"), "{text}");
}

/// The Python grpcio example client (`examples/python_client.py`) over mutual TLS with a bearer token.
/// `.ci/run` installs grpcio into a virtual environment and sets DRAMA_PYTHON and DRAMA_REQUIRE_PYTHON_GRPC=1;
/// elsewhere the test says it was skipped when grpcio is missing.
#[tokio::test]
async fn the_python_grpcio_client_plans_over_mutual_tls_with_a_token() {
    let python = python();
    let needs =
        [(python_imports(&python, "grpc, grpc_tools"), "grpcio and grpcio-tools (pip install grpcio grpcio-tools)")];
    if !tools_present("DRAMA_REQUIRE_PYTHON_GRPC", &needs) {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let ca = Ca::new("drama test CA");
    write_server_cert(&ca, dir.path());
    let clients = Ca::new("fleet clients");
    let mut cfg = tls_config(dir.path(), Some(&clients));
    cfg.auth_tokens = drama::config::Secret("py-token".into());
    let running = start(cfg).await;
    let (cert, key) = clients.issue(&["python-client"], ExtendedKeyUsagePurpose::ClientAuth);
    for (name, text) in [("ca.pem", ca.pem()), ("client.pem", cert), ("client.key", key)] {
        std::fs::write(dir.path().join(name), text).unwrap();
    }
    let request = dir.path().join("request.json");
    std::fs::write(&request, to_json(&plan_request(5.0, 0.0))).unwrap();
    let run = |extra: Vec<String>| {
        let mut cmd = std::process::Command::new(&python);
        cmd.arg(concat!(env!("CARGO_MANIFEST_DIR"), "/examples/python_client.py"))
            .arg("--target")
            .arg(format!("localhost:{}", running.grpc_addr.port()))
            .arg("--request")
            .arg(&request)
            .args(["--planner", "constant-velocity", "--request-id", "py-1", "--timeout", "60", "--tls-ca"])
            .arg(dir.path().join("ca.pem"))
            .args(extra);
        tokio::task::spawn_blocking(move || cmd.output().unwrap())
    };
    let with_cert = |token: &str| {
        vec![
            "--tls-cert".to_string(),
            dir.path().join("client.pem").display().to_string(),
            "--tls-key".to_string(),
            dir.path().join("client.key").display().to_string(),
            "--token".to_string(),
            token.to_string(),
        ]
    };
    let picture = dir.path().join("plan.png");
    let mut args = with_cert("py-token");
    args.extend(["--render-out".to_string(), picture.display().to_string()]);
    let out = run(args).await.unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    // the picture, asked for through options.render and written by the client
    let pm = tiny_skia::Pixmap::load_png(&picture).unwrap();
    assert_eq!((pm.width(), pm.height()), (1024, 768), "no cameras in this request: the view and the panel");
    let resp: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(resp["requestId"], "py-1");
    assert_eq!(resp["trajectory"]["poses"].as_array().unwrap().len(), 8);
    assert!(String::from_utf8_lossy(&out.stderr).contains("x-request-id: py-1"));
    // the wrong token, and no client certificate, are refused
    let out = run(with_cert("wrong")).await.unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("UNAUTHENTICATED"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let out = run(vec!["--token".into(), "py-token".into(), "--timeout".into(), "10".into()]).await.unwrap();
    assert!(!out.status.success(), "no client certificate: {}", String::from_utf8_lossy(&out.stdout));
    running.shutdown();
    running.wait().await.unwrap();
}

/// `drama healthcheck` (the container's HEALTHCHECK) over https: pinned to the service's own certificate,
/// and with a client certificate under mutual TLS.
#[tokio::test]
async fn the_health_probe_speaks_tls_pinned_to_the_services_certificate() {
    let dir = tempfile::tempdir().unwrap();
    let ca = Ca::new("drama test CA");
    write_server_cert(&ca, dir.path());
    let clients = Ca::new("fleet clients");
    let running = start(tls_config(dir.path(), Some(&clients))).await;
    let (cert, key) = clients.issue(&["health-probe"], ExtendedKeyUsagePurpose::ClientAuth);
    std::fs::write(dir.path().join("probe.pem"), cert).unwrap();
    std::fs::write(dir.path().join("probe.key"), key).unwrap();
    // another certificate for the same names: a probe pinned to it must refuse this server
    let other = tempfile::tempdir().unwrap();
    write_server_cert(&Ca::new("impostor"), other.path());
    let url = format!("https://127.0.0.1:{}/readyz", running.http_addr.port());
    let probe = |pinned: &Path, identity: bool| {
        let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_drama"));
        cmd.args(["healthcheck", "--url", &url, "--timeout-ms", "10000"]).env("DRAMA_TLS_CERT", pinned);
        if identity {
            cmd.env("DRAMA_HEALTHCHECK_CERT", dir.path().join("probe.pem"))
                .env("DRAMA_HEALTHCHECK_KEY", dir.path().join("probe.key"));
        } else {
            cmd.env_remove("DRAMA_HEALTHCHECK_CERT").env_remove("DRAMA_HEALTHCHECK_KEY");
        }
        tokio::task::spawn_blocking(move || cmd.output().unwrap())
    };
    let ok = probe(&dir.path().join("server.pem"), true).await.unwrap();
    assert!(ok.status.success(), "{}", String::from_utf8_lossy(&ok.stderr));
    assert!(String::from_utf8_lossy(&ok.stderr).contains("200"), "{}", String::from_utf8_lossy(&ok.stderr));
    let unpinned = probe(&other.path().join("server.pem"), true).await.unwrap();
    assert!(!unpinned.status.success(), "a certificate other than the pinned one is refused");
    let no_identity = probe(&dir.path().join("server.pem"), false).await.unwrap();
    assert!(!no_identity.status.success(), "mutual TLS wants the probe's certificate too");
    running.shutdown();
    running.wait().await.unwrap();
}
