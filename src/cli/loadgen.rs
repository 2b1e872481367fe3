//! `drama loadgen`: drives a running server over real gRPC or HTTP with a fixed concurrency (closed loop) or
//! a fixed request rate (open loop) for a bounded time, and reports throughput, latency percentiles, the batch
//! sizes the server formed and the errors by code.

use std::{
    collections::BTreeMap,
    sync::{Arc, Mutex},
    time::{Duration, Instant},
};

use serde::Serialize;

use crate::api::pb::{self, planner_service_client::PlannerServiceClient};

/// Which surface to drive.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Protocol {
    /// drama.v1.PlannerService/Plan.
    Grpc,
    /// POST /v1/plan.
    Http,
}

/// A load run.
#[derive(Debug, Clone, clap::Args)]
pub struct LoadConfig {
    /// Server address, `host:port` (the gRPC port for grpc, the HTTP port for http). Loopback in tests.
    #[arg(long, default_value = "127.0.0.1:50051")]
    pub target: String,
    /// Surface to drive.
    #[arg(long, value_enum, default_value_t = Protocol::Grpc)]
    pub protocol: Protocol,
    /// Requests in flight at once (closed loop).
    #[arg(long, default_value_t = 1)]
    pub concurrency: usize,
    /// Requests per second (open loop); 0 means closed loop at `--concurrency`.
    #[arg(long, default_value_t = 0.0)]
    pub rate: f64,
    /// How long to send, s.
    #[arg(long, default_value_t = 10.0)]
    pub duration_s: f64,
    /// At most this many requests in total (0 = no cap).
    #[arg(long, default_value_t = 0)]
    pub max_requests: usize,
    /// Per-request deadline, ms.
    #[arg(long, default_value_t = 30_000)]
    pub timeout_ms: u64,
}

/// What a load run measured.
#[derive(Debug, Clone, Serialize)]
pub struct LoadReport {
    /// Surface driven.
    pub protocol: Protocol,
    /// Closed-loop concurrency (or the open-loop cap).
    pub concurrency: usize,
    /// Wall time of the run, s.
    pub elapsed_s: f64,
    /// Requests sent.
    pub requests: usize,
    /// Successful requests.
    pub ok: usize,
    /// Successful requests per second.
    pub throughput_rps: f64,
    /// Latency percentiles of successful requests, ms.
    pub latency_ms: Percentiles,
    /// How many successful requests ran in a batch of each size.
    pub batch_sizes: BTreeMap<u32, usize>,
    /// Mean batch size over successful requests.
    pub mean_batch_size: f64,
    /// Failed requests by gRPC code name (HTTP status mapped from the error body's code).
    pub errors: BTreeMap<String, usize>,
    /// How fast each kind of failure was answered, ms (a refusal should come in milliseconds).
    pub error_latency_ms: BTreeMap<String, Percentiles>,
}

/// Latency percentiles, ms.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Percentiles {
    /// Median.
    pub p50: f64,
    /// 90th percentile.
    pub p90: f64,
    /// 99th percentile.
    pub p99: f64,
    /// Slowest.
    pub max: f64,
    /// Mean.
    pub mean: f64,
}

impl Percentiles {
    fn of(mut v: Vec<f64>) -> Self {
        if v.is_empty() {
            return Self::default();
        }
        v.sort_by(f64::total_cmp);
        let at = |q: f64| v[((v.len() as f64 - 1.0) * q).round() as usize];
        Self {
            p50: at(0.5),
            p90: at(0.9),
            p99: at(0.99),
            max: v[v.len() - 1],
            mean: v.iter().sum::<f64>() / v.len() as f64,
        }
    }
}

#[derive(Default)]
struct Tally {
    latencies: Vec<f64>,
    batch_sizes: BTreeMap<u32, usize>,
    errors: BTreeMap<String, Vec<f64>>,
    sent: usize,
}

enum Client {
    Grpc(PlannerServiceClient<tonic::transport::Channel>),
    Http(reqwest::Client, String),
}

impl Client {
    async fn new(cfg: &LoadConfig) -> anyhow::Result<Self> {
        Ok(match cfg.protocol {
            Protocol::Grpc => {
                let channel =
                    tonic::transport::Channel::from_shared(format!("http://{}", cfg.target))?.connect().await?;
                Client::Grpc(
                    PlannerServiceClient::new(channel)
                        .max_decoding_message_size(256 << 20)
                        .max_encoding_message_size(256 << 20),
                )
            }
            Protocol::Http => Client::Http(
                reqwest::Client::builder().pool_max_idle_per_host(cfg.concurrency.max(1)).build()?,
                format!("http://{}/v1/plan", cfg.target),
            ),
        })
    }

    /// One request: the batch size it ran in, or the error code name.
    async fn call(&mut self, req: &pb::PlanRequest, json: &Arc<Vec<u8>>, timeout: Duration) -> Result<u32, String> {
        match self {
            Client::Grpc(c) => {
                let mut r = tonic::Request::new(req.clone());
                r.set_timeout(timeout);
                c.plan(r)
                    .await
                    .map(|resp| resp.into_inner().batch_size)
                    .map_err(|s| crate::serve::errors::code_name(s.code()).to_string())
            }
            Client::Http(c, url) => {
                let resp = c
                    .post(url.as_str())
                    .header("content-type", "application/json")
                    .header(crate::serve::http::TIMEOUT_HEADER, timeout.as_millis().to_string())
                    .timeout(timeout + Duration::from_secs(1))
                    .body(json.as_ref().clone())
                    .send()
                    .await
                    .map_err(
                        |e| if e.is_timeout() { "CLIENT_TIMEOUT".to_string() } else { "CONNECTION".to_string() },
                    )?;
                let ok = resp.status().is_success();
                let status = resp.status().as_u16();
                let body: serde_json::Value = resp.json().await.map_err(|_| format!("HTTP_{status}"))?;
                if ok {
                    Ok(body["batchSize"].as_u64().unwrap_or(0) as u32)
                } else {
                    Err(body["error"]["code"].as_str().map_or(format!("HTTP_{status}"), str::to_string))
                }
            }
        }
    }
}

/// Runs the load and reports. The request is sent as is (its proto3 JSON over HTTP).
pub async fn run(cfg: &LoadConfig, request: pb::PlanRequest) -> anyhow::Result<LoadReport> {
    let json = Arc::new(serde_json::to_vec(&request)?);
    let request = Arc::new(request);
    let tally = Arc::new(Mutex::new(Tally::default()));
    let start = Instant::now();
    let end = start + Duration::from_secs_f64(cfg.duration_s.max(0.0));
    let timeout = Duration::from_millis(cfg.timeout_ms);
    let budget = Arc::new(std::sync::atomic::AtomicUsize::new(if cfg.max_requests == 0 {
        usize::MAX
    } else {
        cfg.max_requests
    }));
    let take = {
        let budget = budget.clone();
        move || {
            budget
                .fetch_update(std::sync::atomic::Ordering::SeqCst, std::sync::atomic::Ordering::SeqCst, |b| {
                    b.checked_sub(1)
                })
                .is_ok()
        }
    };
    let record = |tally: &Mutex<Tally>, started: Instant, result: Result<u32, String>| {
        let mut t = tally.lock().unwrap_or_else(|p| p.into_inner());
        t.sent += 1;
        match result {
            Ok(b) => {
                t.latencies.push(started.elapsed().as_secs_f64() * 1e3);
                *t.batch_sizes.entry(b).or_default() += 1;
            }
            Err(code) => t.errors.entry(code).or_default().push(started.elapsed().as_secs_f64() * 1e3),
        }
    };
    let concurrency = cfg.concurrency.max(1);
    let mut tasks = Vec::new();
    if cfg.rate > 0.0 {
        // Open loop: one request every 1/rate s regardless of answers, at most `concurrency` clients reused.
        let interval = Duration::from_secs_f64(1.0 / cfg.rate);
        let clients = Arc::new(tokio::sync::Mutex::new(Vec::new()));
        for _ in 0..concurrency {
            clients.lock().await.push(Client::new(cfg).await?);
        }
        let mut next = Instant::now();
        while Instant::now() < end && take() {
            tokio::time::sleep_until(next.into()).await;
            next += interval;
            let (tally, request, json, clients) = (tally.clone(), request.clone(), json.clone(), clients.clone());
            let cfg2 = cfg.clone();
            tasks.push(tokio::spawn(async move {
                let client = clients.lock().await.pop();
                let mut client = match client {
                    Some(c) => c,
                    None => match Client::new(&cfg2).await {
                        Ok(c) => c,
                        Err(_) => return record(&tally, Instant::now(), Err("CONNECTION".into())),
                    },
                };
                let started = Instant::now();
                let r = client.call(&request, &json, timeout).await;
                record(&tally, started, r);
                clients.lock().await.push(client);
            }));
        }
    } else {
        for _ in 0..concurrency {
            let mut client = Client::new(cfg).await?;
            let (tally, request, json, take) = (tally.clone(), request.clone(), json.clone(), take.clone());
            tasks.push(tokio::spawn(async move {
                while Instant::now() < end && take() {
                    let started = Instant::now();
                    let r = client.call(&request, &json, timeout).await;
                    record(&tally, started, r);
                }
            }));
        }
    }
    for t in tasks {
        let _ = t.await;
    }
    let elapsed = start.elapsed().as_secs_f64();
    let t = std::mem::take(&mut *tally.lock().unwrap_or_else(|p| p.into_inner()));
    let ok = t.latencies.len();
    let weighted: usize = t.batch_sizes.iter().map(|(b, n)| *b as usize * n).sum();
    Ok(LoadReport {
        protocol: cfg.protocol,
        concurrency,
        elapsed_s: elapsed,
        requests: t.sent,
        ok,
        throughput_rps: ok as f64 / elapsed.max(1e-9),
        latency_ms: Percentiles::of(t.latencies),
        mean_batch_size: if ok == 0 { 0.0 } else { weighted as f64 / ok as f64 },
        batch_sizes: t.batch_sizes,
        errors: t.errors.iter().map(|(k, v)| (k.clone(), v.len())).collect(),
        error_latency_ms: t.errors.into_iter().map(|(k, v)| (k, Percentiles::of(v))).collect(),
    })
}
