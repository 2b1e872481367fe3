//! Prometheus metrics, every series registered (and every known label set created) at start-up so that
//! `/metrics` is complete before the first request. Names follow Prometheus conventions: `drama_` prefix,
//! base units, `_total` counters.

use prometheus::{
    Encoder, GaugeVec, HistogramOpts, HistogramVec, IntCounterVec, IntGauge, IntGaugeVec, Opts, Registry, TextEncoder,
};

/// Latency buckets, seconds: 0.5 ms to 10 s.
const LATENCY_BUCKETS: &[f64] = &[0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0];

/// The protocols requests arrive on.
pub const PROTOCOLS: &[&str] = &["grpc", "http"];
/// The methods, as metric label values.
pub const METHODS: &[&str] = &["plan", "plan_stream", "render", "score", "score_batch", "model_info", "list_planners"];
/// The status codes pre-created on `drama_requests_total`.
pub const CODES: &[&str] = &[
    "OK",
    "INVALID_ARGUMENT",
    "RESOURCE_EXHAUSTED",
    "UNAVAILABLE",
    "DEADLINE_EXCEEDED",
    "FAILED_PRECONDITION",
    "INTERNAL",
    "CANCELLED",
    "OUT_OF_RANGE",
    "UNAUTHENTICATED",
];
/// The request stages timed by `drama_stage_duration_seconds`.
pub const STAGES: &[&str] = &["decode", "features", "queue", "inference", "scoring", "render"];
/// Why requests are refused or dropped (`drama_rejections_total`).
pub const REJECTIONS: &[&str] = &[
    "queue_full",
    "inflight_limit",
    "deadline",
    "cancelled",
    "invalid",
    "too_large",
    "unavailable",
    "non_finite",
    "deadline_unmeetable",
    "unauthenticated",
];

/// All metrics of the service.
#[derive(Clone)]
pub struct Metrics {
    registry: Registry,
    /// Requests by protocol, method and final status code.
    pub requests: IntCounterVec,
    /// End-to-end request duration by protocol and method.
    pub request_duration: HistogramVec,
    /// Per-stage duration (decode, features, queue, inference, scoring).
    pub stage_duration: HistogramVec,
    /// Requests per executed batch, by planner.
    pub batch_size: HistogramVec,
    /// Executed batches by planner and outcome (ok, error, panic).
    pub batches: IntCounterVec,
    /// Requests waiting in each planner's queue.
    pub queue_depth: IntGaugeVec,
    /// Requests admitted and not yet answered.
    pub inflight: IntGauge,
    /// Refused or dropped requests by reason.
    pub rejections: IntCounterVec,
    /// Worker restarts after a panic, by planner.
    pub worker_restarts: IntCounterVec,
    /// 1 when the planner's model (or rule set) is loaded.
    pub model_loaded: IntGaugeVec,
    /// 1 when the server is ready (loaded, warmed up, not draining).
    pub ready: IntGauge,
    /// Warm-up duration per planner, seconds.
    pub warmup_duration: GaugeVec,
    /// Score of scored plans, by metric (`pdms`, `epdms`).
    pub pdm_score: HistogramVec,
    /// Build information: one series (always 1) with the version and the served model and weights.
    pub build_info: GaugeVec,
}

impl Metrics {
    /// Registers every metric, with the label sets for `planners` created.
    pub fn new(planners: &[String]) -> Self {
        let registry = Registry::new();
        let reg = |c: Box<dyn prometheus::core::Collector>| {
            registry.register(c).expect("metric names are unique and valid");
        };
        let requests = IntCounterVec::new(
            Opts::new("drama_requests_total", "Requests by protocol, method and final gRPC status code."),
            &["protocol", "method", "code"],
        )
        .expect("valid metric");
        let request_duration = HistogramVec::new(
            HistogramOpts::new("drama_request_duration_seconds", "End-to-end request duration.")
                .buckets(LATENCY_BUCKETS.to_vec()),
            &["protocol", "method"],
        )
        .expect("valid metric");
        let stage_duration = HistogramVec::new(
            HistogramOpts::new(
                "drama_stage_duration_seconds",
                "Duration of each request stage: decode, features, queue, inference, scoring, render.",
            )
            .buckets(LATENCY_BUCKETS.to_vec()),
            &["stage"],
        )
        .expect("valid metric");
        let batch_size = HistogramVec::new(
            HistogramOpts::new("drama_batch_size", "Requests per executed batch.")
                .buckets(vec![1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0]),
            &["planner"],
        )
        .expect("valid metric");
        let batches = IntCounterVec::new(
            Opts::new("drama_batches_total", "Executed batches by planner and outcome (ok, error, panic)."),
            &["planner", "outcome"],
        )
        .expect("valid metric");
        let queue_depth = IntGaugeVec::new(
            Opts::new("drama_queue_depth", "Requests waiting in the planner's batch queue."),
            &["planner"],
        )
        .expect("valid metric");
        let inflight =
            IntGauge::new("drama_inflight_requests", "Requests admitted and not yet answered.").expect("valid");
        let rejections = IntCounterVec::new(
            Opts::new(
                "drama_rejections_total",
                "Requests refused or dropped, by reason: queue_full, inflight_limit, deadline, cancelled, \
                 invalid, too_large, unavailable, non_finite, deadline_unmeetable, unauthenticated.",
            ),
            &["reason"],
        )
        .expect("valid metric");
        let worker_restarts = IntCounterVec::new(
            Opts::new("drama_worker_restarts_total", "Inference workers restarted after a panic."),
            &["planner"],
        )
        .expect("valid metric");
        let model_loaded = IntGaugeVec::new(
            Opts::new("drama_model_loaded", "1 when the planner (and its weights) is loaded."),
            &["planner"],
        )
        .expect("valid metric");
        let ready = IntGauge::new("drama_ready", "1 when the server is ready: loaded, warmed up, not draining.")
            .expect("valid metric");
        let warmup_duration = GaugeVec::new(
            Opts::new("drama_warmup_duration_seconds", "Duration of the warm-up batch per planner."),
            &["planner"],
        )
        .expect("valid metric");
        let pdm_score = HistogramVec::new(
            HistogramOpts::new("drama_pdm_score", "NAVSIM score of scored plans: PDMS (v1) or EPDMS (v2), by metric.")
                .buckets((1..=10).map(|i| f64::from(i) / 10.0).collect()),
            &["metric"],
        )
        .expect("valid metric");
        for m in ["pdms", "epdms"] {
            pdm_score.with_label_values(&[m]);
        }
        let build_info = GaugeVec::new(
            Opts::new("drama_build_info", "Build information and the served model; always 1."),
            &[
                "version",
                "model_variant",
                "weights_sha256",
                "precision",
                "conv_backend",
                "kernel",
                "conv3x3",
                "jpeg_simd",
            ],
        )
        .expect("valid metric");

        reg(Box::new(requests.clone()));
        reg(Box::new(request_duration.clone()));
        reg(Box::new(stage_duration.clone()));
        reg(Box::new(batch_size.clone()));
        reg(Box::new(batches.clone()));
        reg(Box::new(queue_depth.clone()));
        reg(Box::new(inflight.clone()));
        reg(Box::new(rejections.clone()));
        reg(Box::new(worker_restarts.clone()));
        reg(Box::new(model_loaded.clone()));
        reg(Box::new(ready.clone()));
        reg(Box::new(warmup_duration.clone()));
        reg(Box::new(pdm_score.clone()));
        reg(Box::new(build_info.clone()));

        for p in PROTOCOLS {
            for m in METHODS {
                request_duration.with_label_values(&[p, m]);
                for c in CODES {
                    requests.with_label_values(&[p, m, c]);
                }
            }
        }
        for s in STAGES {
            stage_duration.with_label_values(&[s]);
        }
        for r in REJECTIONS {
            rejections.with_label_values(&[r]);
        }
        for p in planners {
            batch_size.with_label_values(&[p]);
            queue_depth.with_label_values(&[p]);
            worker_restarts.with_label_values(&[p]);
            model_loaded.with_label_values(&[p]);
            warmup_duration.with_label_values(&[p]);
            for o in ["ok", "error", "panic"] {
                batches.with_label_values(&[p, o]);
            }
        }
        Self {
            registry,
            requests,
            request_duration,
            stage_duration,
            batch_size,
            batches,
            queue_depth,
            inflight,
            rejections,
            worker_restarts,
            model_loaded,
            ready,
            warmup_duration,
            pdm_score,
            build_info,
        }
    }

    /// Sets the build-information series for the served model (`""` when there is none).
    pub fn set_build_info(&self, model: Option<&crate::planner::ModelDescription>) {
        let field = |f: fn(&crate::planner::ModelDescription) -> &str| model.map_or("", f);
        self.build_info
            .with_label_values(&[
                env!("CARGO_PKG_VERSION"),
                field(|m| &m.variant),
                field(|m| &m.weights_sha256),
                field(|m| &m.precision),
                field(|m| &m.conv_backend),
                field(|m| &m.kernel),
                field(|m| &m.conv3x3),
                if crate::features::jpeg_simd::available() { "true" } else { "false" },
            ])
            .set(1.0);
    }

    /// Records one finished request.
    pub fn observe_request(&self, protocol: &str, method: &str, code: &str, seconds: f64) {
        self.requests.with_label_values(&[protocol, method, code]).inc();
        self.request_duration.with_label_values(&[protocol, method]).observe(seconds);
    }

    /// Records the duration of a stage.
    pub fn observe_stage(&self, stage: &str, seconds: f64) {
        self.stage_duration.with_label_values(&[stage]).observe(seconds);
    }

    /// Counts a refused or dropped request.
    pub fn reject(&self, reason: &str) {
        self.rejections.with_label_values(&[reason]).inc();
    }

    /// The Prometheus text exposition of every metric.
    pub fn render(&self) -> String {
        let mut buf = Vec::new();
        let _ = TextEncoder::new().encode(&self.registry.gather(), &mut buf);
        String::from_utf8(buf).unwrap_or_default()
    }
}
