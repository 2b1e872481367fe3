//! The service configuration: one typed struct, parsed by clap from flags or `DRAMA_*` environment variables
//! and passed down as is.

use std::{net::SocketAddr, time::Duration};

use clap::Args;

/// Everything `drama serve` can be told. Every flag has a `DRAMA_*` environment twin.
#[derive(Debug, Clone, Args)]
pub struct ServeConfig {
    /// Address of the REST/JSON server (also serves /metrics, /healthz, /readyz).
    #[arg(long, env = "DRAMA_HTTP_ADDR", default_value = "0.0.0.0:8080")]
    pub http_addr: SocketAddr,

    /// Address of the gRPC server (drama.v1.PlannerService, grpc.health.v1, server reflection).
    #[arg(long, env = "DRAMA_GRPC_ADDR", default_value = "0.0.0.0:50051")]
    pub grpc_addr: SocketAddr,

    /// Planner used when a request names none; empty means the model, or constant-velocity without one.
    #[arg(long, env = "DRAMA_DEFAULT_PLANNER", default_value = "")]
    pub default_planner: String,

    /// Model variant to serve: `drama-mini` (shipped: a small DRAMA trained on synthetic scenes, compiled into
    /// the binary), or a full-size transfuser, t-msc, t-mf, t-fsd, t-mt, drama, drama-msc; or `none`.
    #[arg(long, env = "DRAMA_MODEL_VARIANT", default_value = "drama-mini")]
    pub model_variant: String,

    /// A model config as JSON (see `drama model info`), instead of the variant's full-size config.
    #[arg(long, env = "DRAMA_MODEL_CONFIG")]
    pub model_config: Option<std::path::PathBuf>,

    /// Weights: safetensors, or an official PyTorch / Lightning checkpoint. Without it a shipped variant runs its
    /// trained weights and any other starts from the seeded initialisation (deterministic, untrained).
    #[arg(long, env = "DRAMA_WEIGHTS")]
    pub weights: Option<std::path::PathBuf>,

    /// Seed of the initialisation used when no weights are given.
    #[arg(long, env = "DRAMA_SEED", default_value_t = 0)]
    pub seed: u64,

    /// Precision of the network's trunks: `fp32` (equal to the plain path to rounding) or `bf16` (AMX tiles;
    /// falls back to fp32, with a warning, where the CPU or kernel has none).
    #[arg(long, env = "DRAMA_PRECISION", default_value = "fp32")]
    pub precision: crate::model::Precision,

    /// Kernel of the fp32 path: `auto` (the split AMX kernel where the CPU has AMX, else AVX-512 FMAs),
    /// `avx512` (FMAs, full f32 products: AVX-512, else AVX2), `avx2` (AVX2 FMAs even with AVX-512) or `amx-bf16x3`.
    /// One choice per process.
    #[arg(long, env = "DRAMA_FP32_KERNEL", default_value = "auto")]
    pub fp32_kernel: crate::kernels::Fp32Kernel,

    /// How the fp32 trunks run their 3×3 stride-1 convolutions: `auto` (Winograd's F(2×2, 3×3) on the FMA
    /// kernels, the direct form on the split AMX kernel), `direct` (shifted GEMMs) or `winograd`. One choice
    /// per process.
    #[arg(long, env = "DRAMA_CONV3X3", default_value = "auto")]
    pub conv3x3: crate::model::Conv3x3,

    /// Implementation of the trunk convolutions: `nhwc` (the fast path) or `candle` (the plain path, kept to
    /// bisect regressions).
    #[arg(long, env = "DRAMA_CONV_BACKEND", default_value = "nhwc")]
    pub conv_backend: crate::model::ConvBackend,

    /// Largest request accepted, in bytes: the REST body limit and the gRPC message limit.
    #[arg(long, env = "DRAMA_MAX_REQUEST_BYTES", default_value_t = 64 * 1024 * 1024)]
    pub max_request_bytes: usize,

    /// Most LiDAR points accepted in one sweep.
    #[arg(long, env = "DRAMA_MAX_LIDAR_POINTS", default_value_t = crate::features::DEFAULT_MAX_LIDAR_POINTS)]
    pub max_lidar_points: usize,

    /// Most pixels accepted in one decoded camera image (guards against decompression bombs).
    #[arg(long, env = "DRAMA_MAX_IMAGE_PIXELS", default_value_t = crate::features::DEFAULT_MAX_IMAGE_PIXELS)]
    pub max_image_pixels: usize,

    /// Most camera images in one scene.
    #[arg(long, env = "DRAMA_MAX_CAMERAS", default_value_t = 8)]
    pub max_cameras: usize,

    /// Most agents in one scoring context.
    #[arg(long, env = "DRAMA_MAX_AGENTS", default_value_t = 2_000)]
    pub max_agents: usize,

    /// Most map polygons in one scoring context.
    #[arg(long, env = "DRAMA_MAX_POLYGONS", default_value_t = 20_000)]
    pub max_polygons: usize,

    /// Most vertices of one polygon in a scoring context (map polygons, lane-graph polygons).
    #[arg(long, env = "DRAMA_MAX_POLYGON_VERTICES", default_value_t = 10_000)]
    pub max_polygon_vertices: usize,

    /// Most lanes, roadblocks and areas of a lane graph, together.
    #[arg(long, env = "DRAMA_MAX_LANE_GRAPH_ITEMS", default_value_t = 20_000)]
    pub max_lane_graph_items: usize,

    /// Most poses of a route centerline or of one lane's baseline path.
    #[arg(long, env = "DRAMA_MAX_PATH_POINTS", default_value_t = 100_000)]
    pub max_path_points: usize,

    /// Most items in one ScoreBatch request.
    #[arg(long, env = "DRAMA_MAX_BATCH_ITEMS", default_value_t = 256)]
    pub max_batch_items: usize,

    /// Largest batch a model worker runs.
    #[arg(long, env = "DRAMA_MAX_BATCH_SIZE", default_value_t = 8)]
    pub max_batch_size: usize,

    /// How long the batcher waits for more requests once the first of a batch arrived, ms (0 = greedy).
    #[arg(long, env = "DRAMA_MAX_BATCH_DELAY_MS", default_value_t = 2)]
    pub max_batch_delay_ms: u64,

    /// Most requests waiting in one planner's queue; more are refused with RESOURCE_EXHAUSTED / 429.
    #[arg(long, env = "DRAMA_MAX_QUEUE_SIZE", default_value_t = 64)]
    pub max_queue_size: usize,

    /// Most requests admitted at once (queued, running or being scored), over all planners.
    #[arg(long, env = "DRAMA_MAX_INFLIGHT", default_value_t = 256)]
    pub max_inflight: usize,

    /// Model workers: each is an OS thread with its own replica of the model (weights shared).
    #[arg(long, env = "DRAMA_WORKERS", default_value_t = 1)]
    pub workers: usize,

    /// Compute threads per model worker (0 = the cores divided by the workers).
    #[arg(long, env = "DRAMA_THREADS_PER_WORKER", default_value_t = 0)]
    pub threads_per_worker: usize,

    /// Worker threads of the CPU pool for rule-based planners, feature building and PDM scoring (0 = cores).
    #[arg(long, env = "DRAMA_CPU_THREADS", default_value_t = 0)]
    pub cpu_threads: usize,

    /// Where a model planner's features (JPEG decoding, stitching, the LiDAR raster) are built: `worker` (by
    /// the model worker on its compute threads, right before the batch runs, so they never compete with the
    /// network for the cores) or `pool` (on the CPU pool before queueing, overlapping the running batch).
    #[arg(long, env = "DRAMA_FEATURES_ON", value_enum, default_value_t = FeaturePlacement::Worker)]
    pub features_on: FeaturePlacement,

    /// Deadline of a request that sets none, ms.
    #[arg(long, env = "DRAMA_DEFAULT_TIMEOUT_MS", default_value_t = 10_000)]
    pub default_timeout_ms: u64,

    /// After SIGTERM: how long to keep serving while reporting not-ready, so load balancers stop routing, ms.
    #[arg(long, env = "DRAMA_DRAIN_GRACE_MS", default_value_t = 5_000)]
    pub drain_grace_ms: u64,

    /// After the grace period: how long queued and running work may take before it is answered UNAVAILABLE, ms.
    #[arg(long, env = "DRAMA_SHUTDOWN_TIMEOUT_MS", default_value_t = 20_000)]
    pub shutdown_timeout_ms: u64,

    /// Log as JSON lines instead of human-readable text.
    #[arg(long, env = "DRAMA_LOG_JSON", default_value_t = false)]
    pub log_json: bool,

    /// Export the request spans to this OpenTelemetry collector (OTLP over gRPC, e.g. http://collector:4317).
    /// Off by default.
    #[arg(long, env = "DRAMA_OTLP_ENDPOINT")]
    pub otlp_endpoint: Option<String>,

    /// The `service.name` the exported spans carry.
    #[arg(long, env = "DRAMA_OTLP_SERVICE_NAME", default_value = "drama-planner")]
    pub otlp_service_name: String,

    /// Bearer tokens, one per line (blank lines and `#` comments skipped), read again on SIGHUP. With any
    /// token configured (here or in DRAMA_AUTH_TOKENS) every call needs `authorization: Bearer <token>`.
    #[arg(long, env = "DRAMA_AUTH_TOKENS_FILE")]
    pub auth_tokens_file: Option<std::path::PathBuf>,

    /// Bearer tokens, comma-separated. Prefer the environment variable (or the file): arguments show in `ps`.
    #[arg(long, env = "DRAMA_AUTH_TOKENS", default_value = "", hide_env_values = true, hide_default_value = true)]
    pub auth_tokens: Secret,

    /// TLS on both ports: the server's certificate chain (PEM, leaf first). Read again on SIGHUP and when it
    /// changes.
    #[arg(long, env = "DRAMA_TLS_CERT", requires = "tls_key")]
    pub tls_cert: Option<std::path::PathBuf>,

    /// The private key of --tls-cert (PEM: PKCS#8, PKCS#1 or SEC1).
    #[arg(long, env = "DRAMA_TLS_KEY", requires = "tls_cert")]
    pub tls_key: Option<std::path::PathBuf>,

    /// Require client certificates signed by one of these CAs (PEM bundle): mutual TLS on both ports.
    #[arg(long, env = "DRAMA_TLS_CLIENT_CA", requires = "tls_cert")]
    pub tls_client_ca: Option<std::path::PathBuf>,

    /// What may be called without a token when authentication is on: `health` (/healthz, /readyz, gRPC
    /// health), `metrics` (/metrics), `web` (the page at / and its example request), or `none`.
    #[arg(long, env = "DRAMA_AUTH_EXEMPT", value_delimiter = ',', default_value = "health,metrics,web")]
    pub auth_exempt: Vec<crate::serve::auth::Exempt>,
}

/// Where the service builds a model planner's features (`--features-on`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum FeaturePlacement {
    /// In the model worker, between batches, on the worker's compute threads.
    Worker,
    /// On the CPU pool, before the request is queued.
    Pool,
}

/// A value that must not show in logs or `Debug` output (tokens).
#[derive(Clone, Default, PartialEq, Eq)]
pub struct Secret(pub String);

impl std::fmt::Debug for Secret {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(if self.0.is_empty() { "\"\"" } else { "<redacted>" })
    }
}

impl std::str::FromStr for Secret {
    type Err = std::convert::Infallible;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Ok(Self(s.to_string()))
    }
}

impl ServeConfig {
    /// The OTLP export, when an endpoint is configured.
    pub fn otlp(&self) -> Option<crate::telemetry::Otlp> {
        self.otlp_endpoint.as_ref().map(|endpoint| crate::telemetry::Otlp {
            endpoint: endpoint.clone(),
            service_name: self.otlp_service_name.clone(),
        })
    }

    /// The TLS files, when TLS is configured.
    pub fn tls_files(&self) -> Option<crate::serve::tls::TlsFiles> {
        match (&self.tls_cert, &self.tls_key) {
            (Some(cert), Some(key)) => Some(crate::serve::tls::TlsFiles {
                cert: cert.clone(),
                key: key.clone(),
                client_ca: self.tls_client_ca.clone(),
            }),
            _ => None,
        }
    }

    /// The configuration `drama serve` runs with when given no flags.
    pub fn defaults() -> Self {
        #[derive(clap::Parser)]
        struct Wrapper {
            #[command(flatten)]
            cfg: ServeConfig,
        }
        <Wrapper as clap::Parser>::parse_from(["drama"]).cfg
    }

    /// The batch delay as a duration.
    pub fn max_batch_delay(&self) -> Duration {
        Duration::from_millis(self.max_batch_delay_ms)
    }

    /// The default request deadline as a duration.
    pub fn default_timeout(&self) -> Duration {
        Duration::from_millis(self.default_timeout_ms)
    }

    /// Compute threads per model worker after resolving 0 to cores / workers (at least 1).
    pub fn resolved_threads_per_worker(&self) -> usize {
        if self.threads_per_worker > 0 {
            return self.threads_per_worker;
        }
        (available_cores() / self.workers.max(1)).max(1)
    }

    /// CPU pool threads after resolving 0 to the number of cores.
    pub fn resolved_cpu_threads(&self) -> usize {
        if self.cpu_threads > 0 { self.cpu_threads } else { available_cores() }
    }
}

/// Cores this process may use.
pub fn available_cores() -> usize {
    std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
}
