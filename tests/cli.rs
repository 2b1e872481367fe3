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

/// A server process that is killed if the test ends without having waited for it.
struct Server(Child);

impl Drop for Server {
    fn drop(&mut self) {
        if matches!(self.0.try_wait(), Ok(None)) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
}

/// Starts `drama serve` on ephemeral loopback ports with JSON logs; returns the process and its log lines.
fn spawn_logging(args: &[&str]) -> (Server, mpsc::Receiver<String>) {
    spawn_logging_with_env(args, &[])
}

/// [`spawn_logging`] with extra environment variables.
fn spawn_logging_with_env(args: &[&str], env: &[(&str, &str)]) -> (Server, mpsc::Receiver<String>) {
    let mut child = Server(
        Command::new(BIN)
            .args(["serve", "--http-addr", "127.0.0.1:0", "--grpc-addr", "127.0.0.1:0", "--log-json"])
            .args(args)
            .envs(env.iter().copied())
            .env_remove("RUST_LOG")
            .stderr(Stdio::piped())
            .stdout(Stdio::null())
            .spawn()
            .expect("drama serve starts"),
    );
    let stderr = child.0.stderr.take().unwrap();
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    (child, rx)
}

/// The `message` of a JSON log line (empty for anything else).
fn log_message(line: &str) -> String {
    serde_json::from_str::<serde_json::Value>(line)
        .ok()
        .and_then(|v| v["fields"]["message"].as_str().map(str::to_string))
        .unwrap_or_default()
}

/// Starts `drama serve` on ephemeral loopback ports; returns the process and its HTTP and gRPC addresses once
/// it logs that it is ready.
fn spawn_server(extra: &[&str]) -> (Server, SocketAddr, SocketAddr) {
    let model = if extra.contains(&"--model-variant") { &[][..] } else { &["--model-variant", "none"][..] };
    let args: Vec<&str> = model.iter().chain(extra).copied().collect();
    let (child, rx) = spawn_logging(&args);
    let (http, grpc) = ready_addrs(&rx);
    // Keep draining stderr so the child never blocks on a full pipe.
    std::thread::spawn(move || while rx.recv().is_ok() {});
    (child, http, grpc)
}

/// Reads log lines until the server says it is ready; returns its HTTP and gRPC addresses.
fn ready_addrs(rx: &mpsc::Receiver<String>) -> (SocketAddr, SocketAddr) {
    loop {
        let line = rx.recv_timeout(Duration::from_secs(60)).expect("server logs readiness within 60 s");
        let Ok(v) = serde_json::from_str::<serde_json::Value>(&line) else { continue };
        let fields = &v["fields"];
        if fields["message"].as_str().is_some_and(|m| m.starts_with("ready")) {
            let http = fields["http_addr"].as_str().unwrap().parse().unwrap();
            let grpc = fields["grpc_addr"].as_str().unwrap().parse().unwrap();
            return (http, grpc);
        }
    }
}

fn sigterm(child: &Server) {
    signal(child, libc::SIGTERM);
}

fn signal(child: &Server, sig: libc::c_int) {
    // SAFETY: kill(2) with a pid we own and a valid signal number.
    let rc = unsafe { libc::kill(child.0.id() as i32, sig) };
    assert_eq!(rc, 0);
}

fn wait_with_timeout(child: &mut Server, secs: u64) -> std::process::ExitStatus {
    let child = &mut child.0;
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
    let channel =
        tonic::transport::Channel::from_shared(format!("http://{grpc_addr}")).unwrap().connect().await.unwrap();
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
fn a_second_signal_exits_at_once() {
    let (mut child, _, _) = spawn_server(&["--drain-grace-ms", "30000"]);
    sigterm(&child);
    std::thread::sleep(Duration::from_millis(300));
    sigterm(&child);
    let status = wait_with_timeout(&mut child, 5);
    assert_eq!(status.code(), Some(130), "{status:?}");
}

/// A signal while the model loads stops the start-up there (exit 0, never ready), instead of waiting for the
/// load and the warm-up first.
#[test]
fn a_signal_during_start_up_stops_it() {
    // the full-size default model: its load and warm-up take a while on any machine
    let (mut child, rx) = spawn_logging(&[]);
    // the handlers are installed before this line is logged
    loop {
        let line = rx.recv_timeout(Duration::from_secs(60)).expect("the server logs that it starts");
        if log_message(&line).starts_with("starting") {
            break;
        }
    }
    sigterm(&child);
    let status = wait_with_timeout(&mut child, 60);
    assert_eq!(status.code(), Some(0), "{status:?}");
    // the reader thread ends at the closed pipe: every remaining line is in
    let rest: Vec<String> = rx.iter().map(|l| log_message(&l)).collect();
    assert!(rest.iter().any(|m| m.contains("during start-up")), "{rest:?}");
    assert!(!rest.iter().any(|m| m.starts_with("ready")), "it stopped before serving: {rest:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_under_load_loses_no_accepted_request() {
    use std::time::Instant;
    let dir = tempfile::tempdir().unwrap();
    let model_cfg = dir.path().join("small.json");
    let cfg = drama::planner::drama::small_serving_config("drama").unwrap();
    std::fs::write(&model_cfg, serde_json::to_vec(&cfg).unwrap()).unwrap();
    let grace = Duration::from_millis(1000);
    let (mut child, _http, grpc_addr) = spawn_server(&[
        "--model-variant",
        "drama",
        "--model-config",
        model_cfg.to_str().unwrap(),
        "--drain-grace-ms",
        "1000",
        "--shutdown-timeout-ms",
        "20000",
        "--max-batch-size",
        "4",
    ]);
    let request = drama::cli::synth::plan_request(&drama::cli::synth::SynthOptions::compact(), None, "drama").unwrap();
    let channel =
        tonic::transport::Channel::from_shared(format!("http://{grpc_addr}")).unwrap().connect().await.unwrap();
    let client = pb::planner_service_client::PlannerServiceClient::new(channel);
    let start = Instant::now();
    let stop_at = start + Duration::from_secs(20);
    let mut clients = Vec::new();
    for _ in 0..6 {
        let mut c = client.clone();
        let r = request.clone();
        clients.push(tokio::spawn(async move {
            let mut log = Vec::new();
            while Instant::now() < stop_at {
                let sent = Instant::now();
                let result = c.plan(r.clone()).await;
                let failed = result.is_err();
                log.push((sent, result.map(|_| ()).map_err(|s| (s.code(), s.message().to_string()))));
                if failed {
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    if log.iter().rev().take(3).filter(|(_, r)| r.is_err()).count() == 3 {
                        break;
                    }
                }
            }
            log
        }));
    }
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let sigterm_at = Instant::now();
    sigterm(&child);
    let status = tokio::task::spawn_blocking(move || wait_with_timeout(&mut child, 60)).await.unwrap();
    assert_eq!(status.code(), Some(0), "{status:?}");
    let (mut ok, mut refused) = (0, 0);
    for c in clients {
        for (sent, result) in c.await.unwrap() {
            match result {
                Ok(()) => ok += 1,
                // Sent while the server still accepted work: must have been answered with a plan.
                Err(e) if sent < sigterm_at + grace - Duration::from_millis(200) => {
                    panic!(
                        "a request sent {:?} after SIGTERM failed: {e:?}",
                        sent.saturating_duration_since(sigterm_at)
                    )
                }
                // After the grace period: refused by the server (UNAVAILABLE) or never delivered because the
                // connection was closing (the client's "operation was canceled").
                Err((code, m)) => {
                    assert!(
                        code == tonic::Code::Unavailable || (code == tonic::Code::Cancelled && m.contains("canceled")),
                        "unexpected failure after the grace period: {code:?} {m}"
                    );
                    refused += 1;
                }
            }
        }
    }
    assert!(ok > 6, "too little load: {ok} plans");
    assert!(refused >= 1, "no request saw the shutdown");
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
fn render_command_draws_a_request_and_a_case_and_benches() {
    let dir = tempfile::tempdir().unwrap();
    let png = dir.path().join("plan.png");
    let example = concat!(env!("CARGO_MANIFEST_DIR"), "/examples/plan_request.json");
    let out = Command::new(BIN)
        .args(["render", "--model-variant", "none", "--planner", "constant-velocity", "--score", "--request", example])
        .arg("--out")
        .arg(&png)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let resp: pb::PlanResponse = serde_json::from_slice(&out.stdout).unwrap();
    assert!(resp.score.is_some() && resp.render_png.is_empty(), "the picture goes to the file, not stdout");
    let pm = tiny_skia::Pixmap::load_png(&png).unwrap();
    assert_eq!((pm.width(), pm.height()), (1024, 1024));

    let case = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/pdms/cases/easy_curve_left_r50.json");
    let out = Command::new(BIN).args(["render", "--navsim-case", case, "--out"]).arg(&png).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let scores: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(scores["PDMS"].as_f64().is_some(), "{scores}");
    assert_eq!(tiny_skia::Pixmap::load_png(&png).unwrap().height(), 768);

    let out = Command::new(BIN).args(["bench", "render", "--iterations", "1"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(report["total_ms"]["median"].as_f64().unwrap() > 0.0);
    assert_eq!(report["scene"]["lidar_points"], 100_000);
}

/// `drama bench model` on the mini Table 1's T+MF configuration file (batch 1, fp32, NHWC), with `env` set.
fn bench_mini(env: &[(&str, &str)]) -> serde_json::Value {
    let mini = concat!(env!("CARGO_MANIFEST_DIR"), "/models/table1/t-mf-mini.json");
    let out = Command::new(BIN)
        .envs(env.iter().copied())
        .args(["bench", "model", "--model-config", mini, "--batch-sizes", "1", "--iterations", "1"])
        .args(["--conv-backends", "nhwc", "--precisions", "fp32"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

/// `DRAMA_FP32_KERNEL=avx2` runs the AVX2 kernels even where the CPU has AVX-512 (plain Rust without AVX2),
/// and the report says which kernel ran.
#[test]
fn the_fp32_kernel_can_be_forced_to_avx2() {
    let report = bench_mini(&[("DRAMA_FP32_KERNEL", "avx2")]);
    let want = if drama::kernels::caps().avx2 { "avx2" } else { "portable" };
    assert_eq!(report["results"][0]["isa"], want, "{report}");
}

/// `DRAMA_CONV3X3` picks the form of the fp32 3×3 convolutions (by default Winograd's on the FMA
/// kernels, the direct one on the split AMX kernel), and the report says which ran.
#[test]
fn the_3x3_convolution_form_can_be_chosen() {
    let direct = bench_mini(&[("DRAMA_CONV3X3", "direct")]);
    assert_eq!(direct["results"][0]["conv3x3"], "direct", "{direct}");
    let winograd = bench_mini(&[("DRAMA_CONV3X3", "winograd")]);
    assert_eq!(winograd["results"][0]["conv3x3"], "winograd", "{winograd}");
    let auto = bench_mini(&[("DRAMA_CONV3X3", "auto")]);
    let want = if drama::kernels::caps().amx_bf16 { "direct" } else { "winograd" };
    assert_eq!(auto["results"][0]["conv3x3"], want, "{auto}");
}

/// `bench model --model-config` times a configuration file (the mini Table 1's inference column) under
/// the file's name, beside a named variant's absence; a file that is not a configuration is refused by name.
#[test]
fn bench_model_takes_configuration_files() {
    let report = bench_mini(&[]);
    let results = report["results"].as_array().unwrap();
    assert_eq!(results.len(), 1, "{report}");
    assert_eq!(results[0]["variant"], "t-mf-mini");
    assert!(results[0]["ms_per_sample"].as_f64().unwrap() > 0.0);
    let example = concat!(env!("CARGO_MANIFEST_DIR"), "/examples/plan_request.json");
    let out = Command::new(BIN).args(["bench", "model", "--model-config", example]).output().unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("plan_request.json"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn a_closed_output_pipe_ends_a_command_quietly() {
    // as `drama score --debug ... | head -1` does: the reader is gone before the command writes
    let case = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/pdms/cases/easy_curve_left_r50.json");
    let mut child = Command::new(BIN)
        .args(["score", "--debug", "--navsim-case", case])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert_eq!(out.status.code(), Some(0), "{stderr}");
}

#[test]
fn serve_help_documents_every_knob() {
    let out = Command::new(BIN).args(["serve", "--help"]).output().unwrap();
    let help = String::from_utf8(out.stdout).unwrap();
    for flag in
        ["--http-addr", "--grpc-addr", "--max-request-bytes", "--max-batch-size", "--workers", "DRAMA_HTTP_ADDR"]
    {
        assert!(help.contains(flag), "{flag} missing from serve --help");
    }
}

#[test]
fn features_command_writes_the_network_inputs_and_pngs() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("features.safetensors");
    let png = dir.path().join("png");
    let example = concat!(env!("CARGO_MANIFEST_DIR"), "/examples/plan_request.json");
    let run = Command::new(BIN)
        .args(["features", "--request", example, "--output"])
        .arg(&out)
        .arg("--png")
        .arg(&png)
        .output()
        .unwrap();
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let bytes = std::fs::read(&out).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    for (name, shape) in [
        ("camera_feature", vec![1, 3, 256, 1024]),
        ("lidar_feature", vec![1, 1, 256, 256]),
        ("status_feature", vec![1, 8]),
    ] {
        let t = st.tensor(name).unwrap_or_else(|_| panic!("{name} missing"));
        assert_eq!(t.shape(), shape.as_slice(), "{name}");
        assert_eq!(t.dtype(), safetensors::Dtype::F32);
    }
    let status: Vec<f32> = st
        .tensor("status_feature")
        .unwrap()
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect();
    // STRAIGHT, then the example's ego velocity and acceleration (from its NAVSIM case).
    assert_eq!(&status[..4], &[0.0, 1.0, 0.0, 0.0]);
    let req: serde_json::Value = serde_json::from_slice(&std::fs::read(example).unwrap()).unwrap();
    let ego = &req["scene"]["ego"];
    let want: Vec<f32> =
        [&ego["velocity"]["x"], &ego["velocity"]["y"], &ego["acceleration"]["x"], &ego["acceleration"]["y"]]
            .iter()
            .map(|v| v.as_f64().unwrap() as f32)
            .collect();
    assert_eq!(&status[4..], want.as_slice());
    assert!(want[0] > 0.0, "the example drives");
    for name in ["camera.png", "lidar.png"] {
        assert!(png.join(name).exists(), "{name} not written");
    }
}

#[test]
fn model_commands_report_exact_sizes_and_round_trip_weights() {
    let expected = [
        ("transfuser", 55_970_149u64),
        ("t-fsd", 55_970_149),
        ("t-mf", 49_903_029),
        ("t-mt", 56_494_597),
        ("drama", 50_427_477),
    ];
    for (variant, params) in expected {
        let out = Command::new(BIN).args(["model", "info", "--variant", variant]).output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let info: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(info["variant"], variant);
        assert_eq!(info["parameters"].as_u64(), Some(params), "{variant}");
    }
    let out = Command::new(BIN).args(["model", "info", "--variant", "nope"]).output().unwrap();
    assert!(!out.status.success());

    // init → file → run with it equals run with the same seeded initialisation in memory.
    let dir = tempfile::tempdir().unwrap();
    let weights = dir.path().join("drama.safetensors");
    let out = Command::new(BIN).args(["model", "init", "--variant", "drama", "--out"]).arg(&weights).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let features = dir.path().join("features.safetensors");
    let example = concat!(env!("CARGO_MANIFEST_DIR"), "/examples/plan_request.json");
    let out = Command::new(BIN).args(["features", "--request", example, "--output"]).arg(&features).output().unwrap();
    assert!(out.status.success());
    let mut outputs = Vec::new();
    for with_file in [true, false] {
        let path = dir.path().join(format!("out-{with_file}.safetensors"));
        let mut cmd = Command::new(BIN);
        cmd.args(["model", "run", "--variant", "drama", "--input"]).arg(&features).arg("--output").arg(&path);
        if with_file {
            cmd.arg("--weights").arg(&weights);
        }
        let out = cmd.output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        outputs.push(std::fs::read(&path).unwrap());
    }
    let (a, b) = (
        safetensors::SafeTensors::deserialize(&outputs[0]).unwrap(),
        safetensors::SafeTensors::deserialize(&outputs[1]).unwrap(),
    );
    for (name, shape) in [
        ("trajectory", vec![1, 8, 3]),
        ("agent_states", vec![1, 30, 5]),
        ("agent_labels", vec![1, 30]),
        ("bev_semantic_map", vec![1, 7, 128, 256]),
    ] {
        let (ta, tb) = (a.tensor(name).unwrap(), b.tensor(name).unwrap());
        assert_eq!(ta.shape(), shape.as_slice(), "{name}");
        assert_eq!(ta.data(), tb.data(), "{name}: weights from the file differ from the seeded initialisation");
    }
}

#[test]
fn loadgen_drives_both_surfaces_and_reports_what_it_saw() {
    let (_server, http, grpc) = spawn_server(&[]);
    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("good.json");
    let mut req = plan_request(4.0, 0.0);
    req.options = Some(pb::PlanOptions { planner: "constant-velocity".into(), ..Default::default() });
    std::fs::write(&good, to_json(&req)).unwrap();
    let bad = dir.path().join("bad.json");
    req.scene.as_mut().unwrap().ego.as_mut().unwrap().velocity = Some(pb::Vector2 { x: 1e39, y: 0.0 });
    std::fs::write(&bad, to_json(&req)).unwrap();
    let run = |protocol: &str, target: String, request: &std::path::Path, extra: &[&str]| -> serde_json::Value {
        let out = Command::new(BIN)
            .args(["loadgen", "--protocol", protocol, "--target", &target, "--request"])
            .arg(request)
            .args(["--duration-s", "30", "--timeout-ms", "10000"])
            .args(extra)
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        serde_json::from_slice(&out.stdout).unwrap()
    };
    // closed loop, bounded by a request count, on both surfaces
    for (protocol, target) in [("grpc", grpc.to_string()), ("http", http.to_string())] {
        let r = run(protocol, target, &good, &["--concurrency", "2", "--max-requests", "20"]);
        assert_eq!(r["requests"], 20, "{protocol}: {r}");
        assert_eq!(r["ok"], 20, "{protocol}: {r}");
        assert!(r["errors"].as_object().unwrap().is_empty(), "{protocol}: {r}");
        assert!(r["throughput_rps"].as_f64().unwrap() > 0.0);
        let l = &r["latency_ms"];
        assert!(l["p50"].as_f64().unwrap() <= l["p99"].as_f64().unwrap(), "{r}");
        assert_eq!(r["batch_sizes"]["1"], 20, "{r}");
    }
    // failures are counted by code, with how fast they came
    let r = run("grpc", grpc.to_string(), &bad, &["--max-requests", "5"]);
    assert_eq!((r["ok"].as_u64(), r["errors"]["INVALID_ARGUMENT"].as_u64()), (Some(0), Some(5)), "{r}");
    assert!(r["error_latency_ms"]["INVALID_ARGUMENT"]["max"].as_f64().is_some(), "{r}");
    // open loop at a fixed rate
    let r = run("http", http.to_string(), &good, &["--rate", "50", "--concurrency", "4", "--max-requests", "10"]);
    assert_eq!(r["ok"], 10, "{r}");
}

#[tokio::test]
async fn every_log_line_of_a_request_carries_its_id() {
    let (_server, rx) = spawn_logging(&["--model-variant", "none"]);
    let (http, grpc) = ready_addrs(&rx);
    let client = reqwest::Client::new();
    let resp = client
        .post(format!("http://{http}/v1/plan"))
        .header("content-type", "application/json")
        .header("x-request-id", "rest-trace-1")
        .body(to_json(&plan_request(3.0, 0.0)))
        .send()
        .await
        .unwrap();
    assert_eq!(resp.headers()["x-request-id"], "rest-trace-1");
    let channel = tonic::transport::Channel::from_shared(format!("http://{grpc}")).unwrap().connect().await.unwrap();
    let mut req = tonic::Request::new(plan_request(0.0, 0.0));
    req.metadata_mut().insert("x-request-id", "grpc-trace-2".parse().unwrap());
    req.get_mut().scene.as_mut().unwrap().ego.as_mut().unwrap().velocity = None; // invalid
    let status = pb::planner_service_client::PlannerServiceClient::new(channel).plan(req).await.unwrap_err();
    assert_eq!(status.metadata().get("x-request-id").unwrap(), "grpc-trace-2");
    // both calls' log lines are in their request span, with its id
    let mut seen = std::collections::HashMap::new();
    while seen.len() < 2 {
        let line = rx.recv_timeout(Duration::from_secs(30)).expect("the answers are logged");
        let Ok(v) = serde_json::from_str::<serde_json::Value>(&line) else { continue };
        if v["fields"]["message"] == "answered" {
            let id = v["span"]["request_id"].as_str().unwrap_or_default().to_string();
            assert_eq!(v["span"]["name"], "request", "{line}");
            seen.insert(id, v["fields"]["code"].as_str().unwrap_or_default().to_string());
        }
    }
    assert_eq!(seen["rest-trace-1"], "OK", "{seen:?}");
    assert_eq!(seen["grpc-trace-2"], "INVALID_ARGUMENT", "{seen:?}");
}

#[tokio::test]
async fn tokens_rotate_on_sighup_without_a_restart() {
    let dir = tempfile::tempdir().unwrap();
    let tokens = dir.path().join("tokens");
    std::fs::write(&tokens, "# the fleet's token\nfirst\n").unwrap();
    let (server, http, _grpc) = spawn_server(&["--auth-tokens-file", tokens.to_str().unwrap()]);
    let client = reqwest::Client::new();
    let status = |token: &'static str| {
        let c = client.clone();
        async move {
            c.get(format!("http://{http}/v1/models"))
                .header("authorization", format!("Bearer {token}"))
                .send()
                .await
                .unwrap()
                .status()
                .as_u16()
        }
    };
    assert_eq!(status("first").await, 200);
    assert_eq!(status("second").await, 401);
    // rotation: the new token is added, the old one removed, and the server told
    std::fs::write(&tokens, "second\n").unwrap();
    signal(&server, libc::SIGHUP);
    let mut rotated = false;
    for _ in 0..200 {
        if status("second").await == 200 {
            rotated = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(25)).await;
    }
    assert!(rotated, "the new token works after SIGHUP");
    assert_eq!(status("first").await, 401, "the old one no longer does");
    // an emptied file keeps the tokens in force
    std::fs::write(&tokens, "\n").unwrap();
    signal(&server, libc::SIGHUP);
    tokio::time::sleep(Duration::from_millis(200)).await;
    assert_eq!(status("second").await, 200);
}

#[test]
fn a_missing_tokens_file_stops_start_up_with_its_name() {
    let out = Command::new(BIN)
        .args(["serve", "--model-variant", "none", "--http-addr", "127.0.0.1:0", "--grpc-addr", "127.0.0.1:0"])
        .args(["--auth-tokens-file", "/nonexistent/drama-tokens"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("/nonexistent/drama-tokens"), "{stderr}");
}

/// An OTLP trace collector on loopback that keeps what it is sent.
#[derive(Default, Clone)]
struct Collector(
    std::sync::Arc<std::sync::Mutex<Vec<opentelemetry_proto::tonic::collector::trace::v1::ExportTraceServiceRequest>>>,
);

#[tonic::async_trait]
impl opentelemetry_proto::tonic::collector::trace::v1::trace_service_server::TraceService for Collector {
    async fn export(
        &self,
        request: tonic::Request<opentelemetry_proto::tonic::collector::trace::v1::ExportTraceServiceRequest>,
    ) -> Result<
        tonic::Response<opentelemetry_proto::tonic::collector::trace::v1::ExportTraceServiceResponse>,
        tonic::Status,
    > {
        self.0.lock().unwrap().push(request.into_inner());
        Ok(tonic::Response::new(Default::default()))
    }
}

#[tokio::test]
async fn request_spans_are_exported_over_otlp_with_their_stages() {
    use opentelemetry_proto::tonic::{
        collector::trace::v1::trace_service_server::TraceServiceServer, common::v1::any_value,
    };
    let collector = Collector::default();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let served = collector.clone();
    tokio::spawn(async move {
        tonic::transport::Server::builder()
            .add_service(TraceServiceServer::new(served))
            .serve_with_incoming(tokio_stream::wrappers::TcpListenerStream::new(listener))
            .await
    });
    let endpoint = format!("http://{addr}");
    let (_server, rx) = spawn_logging_with_env(
        &["--model-variant", "none", "--otlp-endpoint", &endpoint],
        &[("OTEL_BSP_SCHEDULE_DELAY", "100")],
    );
    let (http, _grpc) = ready_addrs(&rx);
    std::thread::spawn(move || while rx.recv().is_ok() {});
    let resp = reqwest::Client::new()
        .post(format!("http://{http}/v1/plan"))
        .header("content-type", "application/json")
        .header("x-request-id", "otel-1")
        .body(to_json(&plan_request(3.0, 0.0)))
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 200);
    // the request's span and its stages arrive, linked, with the id and the service's name
    let attr = |attrs: &[opentelemetry_proto::tonic::common::v1::KeyValue], key: &str| -> Option<String> {
        attrs.iter().find(|kv| kv.key == key).and_then(|kv| match kv.value.as_ref()?.value.as_ref()? {
            any_value::Value::StringValue(s) => Some(s.clone()),
            _ => None,
        })
    };
    let mut found = None;
    for _ in 0..300 {
        let batches = collector.0.lock().unwrap().clone();
        let mut spans = Vec::new();
        for b in &batches {
            for rs in &b.resource_spans {
                let service = rs.resource.as_ref().and_then(|r| attr(&r.attributes, "service.name"));
                for ss in &rs.scope_spans {
                    spans.extend(ss.spans.iter().map(|s| (service.clone(), s.clone())));
                }
            }
        }
        let request = spans
            .iter()
            .find(|(_, s)| s.name == "request" && attr(&s.attributes, "request_id").as_deref() == Some("otel-1"));
        if let Some((service, request)) = request {
            let children: Vec<&str> = spans
                .iter()
                .filter(|(_, s)| s.parent_span_id == request.span_id && s.trace_id == request.trace_id)
                .map(|(_, s)| s.name.as_str())
                .collect();
            if ["decode", "queue", "inference"].iter().all(|n| children.contains(n)) {
                found = Some((service.clone(), children.iter().map(|s| s.to_string()).collect::<Vec<_>>()));
                break;
            }
        }
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
    let (service, children) = found.expect("the request span and its stages were exported");
    assert_eq!(service.as_deref(), Some("drama-planner"));
    assert!(
        children.iter().all(|c| ["decode", "features", "queue", "inference", "scoring"].contains(&c.as_str())),
        "{children:?}"
    );
}
