//! The service functions both surfaces (and `drama plan`) call; gRPC and HTTP only translate in and out.
//!
//! - this module: the service's state, its construction and warm-up, its lifecycle (ready, drain, close,
//!   abort), the CPU pool, request decoding off the reactor, and what it reports about itself;
//! - [`admission`]: in-flight slots, deadlines, cancellation counting;
//! - [`plan`]: the Plan call, from validation to the response;
//! - [`score`]: the Score and ScoreBatch calls and the PDM scorer as the service calls it.

mod admission;
mod plan;
pub mod score;

use std::{
    collections::HashMap,
    sync::{
        Arc,
        atomic::{AtomicBool, Ordering},
    },
    time::{Duration, Instant},
};

use tokio::sync::{Semaphore, oneshot, watch};

pub use admission::Admission;

use super::{
    auth::Auth,
    batcher::{Job, PlannerPool, PoolConfig},
    errors::ServiceError,
    metrics::Metrics,
};
use crate::{
    api::{self, Limits, pb},
    config::ServeConfig,
    features::FeatureConfig,
    planner::{PlannerInfo, Planners, Registered},
};

/// Where a call came from and what deadline its transport set.
#[derive(Debug, Clone, Copy)]
pub struct CallContext {
    /// `grpc` or `http` (metric label).
    pub protocol: &'static str,
    /// The transport's deadline (gRPC `grpc-timeout`, HTTP `x-request-timeout-ms`), if any.
    pub deadline: Option<Instant>,
}

struct Inner {
    cfg: ServeConfig,
    limits: Limits,
    planners: Planners,
    pools: HashMap<String, PlannerPool>,
    metrics: Metrics,
    inflight: Arc<Semaphore>,
    cpu: rayon::ThreadPool,
    features: FeatureConfig,
    ready: watch::Sender<bool>,
    /// True from the end of the warm-up until [`Service::close`]: new work is admitted. During the drain grace
    /// period the service is not ready (probes say so) but still accepting.
    accepting: AtomicBool,
    draining: AtomicBool,
    auth: Auth,
}

/// The planning service. Cheap to clone; all clones share one state.
#[derive(Clone)]
pub struct Service {
    inner: Arc<Inner>,
}

impl Service {
    /// Builds the pools for `planners` (on the current tokio runtime). The service is not ready until
    /// [`Service::warm_up`] has run.
    pub fn new(cfg: ServeConfig, planners: Planners) -> anyhow::Result<Self> {
        let names: Vec<String> = planners.iter().map(|r| r.info.name.clone()).collect();
        let metrics = Metrics::new(&names);
        let model = planners.iter().find_map(|r| r.info.model.as_ref());
        metrics.set_build_info(model);
        let cpu_threads = cfg.resolved_cpu_threads();
        let compute = cfg.workers.max(1) * cfg.resolved_threads_per_worker();
        if compute > crate::config::available_cores() {
            tracing::warn!(
                workers = cfg.workers,
                threads_per_worker = cfg.resolved_threads_per_worker(),
                cores = crate::config::available_cores(),
                "workers x threads per worker exceeds the cores: model batches will compete for them"
            );
        }
        let cpu =
            rayon::ThreadPoolBuilder::new().num_threads(cpu_threads).thread_name(|i| format!("cpu-{i}")).build()?;
        let mut pools = HashMap::new();
        for Registered { planner, info } in planners.iter() {
            let name = info.name.as_str();
            // Model planners get the configured workers and batching; rule-based ones a batch-1 pool sized to
            // the CPU pool, so a slow scene never holds up others.
            let pool_cfg = if info.batches {
                PoolConfig {
                    workers: cfg.workers,
                    threads_per_worker: cfg.resolved_threads_per_worker(),
                    max_batch_size: cfg.max_batch_size,
                    max_batch_delay: cfg.max_batch_delay(),
                    max_queue_size: cfg.max_queue_size,
                }
            } else {
                PoolConfig {
                    workers: cpu_threads,
                    threads_per_worker: 1,
                    max_batch_size: 1,
                    max_batch_delay: Duration::ZERO,
                    max_queue_size: cfg.max_queue_size,
                }
            };
            pools.insert(name.to_string(), PlannerPool::start(planner.clone(), pool_cfg, metrics.clone())?);
            metrics.model_loaded.with_label_values(&[name]).set(1);
        }
        let limits = Limits {
            max_lidar_points: cfg.max_lidar_points,
            max_cameras: cfg.max_cameras,
            max_image_pixels: cfg.max_image_pixels,
            max_agents: cfg.max_agents,
            max_polygons: cfg.max_polygons,
            max_batch_items: cfg.max_batch_items,
            max_polygon_vertices: cfg.max_polygon_vertices,
            max_lane_graph_items: cfg.max_lane_graph_items,
            max_path_points: cfg.max_path_points,
        };
        let features = FeatureConfig {
            max_lidar_points: cfg.max_lidar_points,
            max_image_pixels: cfg.max_image_pixels,
            ..FeatureConfig::default()
        };
        let auth = Auth::new(cfg.auth_tokens_file.as_deref(), &cfg.auth_tokens.0, &cfg.auth_exempt)?;
        if auth.enabled() {
            tracing::info!(exempt = ?cfg.auth_exempt, "bearer-token authentication on");
        }
        let (ready, _) = watch::channel(false);
        let svc = Self {
            inner: Arc::new(Inner {
                inflight: Arc::new(Semaphore::new(cfg.max_inflight.max(1))),
                cfg,
                limits,
                planners,
                pools,
                metrics,
                cpu,
                features,
                ready,
                accepting: AtomicBool::new(false),
                draining: AtomicBool::new(false),
                auth,
            }),
        };
        Ok(svc)
    }

    /// Builds the service and warms it up: ready when this returns.
    pub async fn start(cfg: ServeConfig, planners: Planners) -> anyhow::Result<Self> {
        let svc = Self::new(cfg, planners)?;
        svc.warm_up().await?;
        Ok(svc)
    }

    /// Runs a warm-up batch through every planner's pool, then reports ready.
    pub async fn warm_up(&self) -> anyhow::Result<()> {
        for Registered { planner, info } in self.inner.planners.iter() {
            let name = info.name.as_str();
            let Some(input) = planner.warmup_input() else { continue };
            let started = Instant::now();
            let (tx, rx) = oneshot::channel();
            let deadline = Instant::now() + Duration::from_secs(600);
            self.pool(name)?.submit(Job::new(input, deadline, tx))?;
            rx.await
                .map_err(|_| anyhow::anyhow!("warm-up of {name} got no answer"))?
                .map_err(|e| anyhow::anyhow!("warm-up of {name} failed: {e}"))?;
            let secs = started.elapsed().as_secs_f64();
            self.inner.metrics.warmup_duration.with_label_values(&[name]).set(secs);
            tracing::info!(planner = name, seconds = secs, "warm-up batch done");
        }
        self.inner.accepting.store(true, Ordering::SeqCst);
        self.set_ready(true);
        Ok(())
    }

    fn pool(&self, name: &str) -> Result<&PlannerPool, ServiceError> {
        self.inner.pools.get(name).ok_or_else(|| ServiceError::Internal(format!("no pool for planner {name}")))
    }

    /// The bearer-token check both surfaces apply.
    pub fn auth(&self) -> &Auth {
        &self.inner.auth
    }

    /// The metrics registry.
    pub fn metrics(&self) -> &Metrics {
        &self.inner.metrics
    }

    /// The configuration the service runs with.
    pub fn config(&self) -> &ServeConfig {
        &self.inner.cfg
    }

    /// Whether the service is ready (warmed up, not draining).
    pub fn is_ready(&self) -> bool {
        *self.inner.ready.borrow()
    }

    /// A receiver of readiness changes (for the gRPC health reporter).
    pub fn readiness(&self) -> watch::Receiver<bool> {
        self.inner.ready.subscribe()
    }

    fn set_ready(&self, ready: bool) {
        self.inner.ready.send_replace(ready);
        self.inner.metrics.ready.set(i64::from(ready));
    }

    /// First step of a shutdown: report not-ready but keep serving.
    pub fn begin_drain(&self) {
        self.inner.draining.store(true, Ordering::SeqCst);
        self.set_ready(false);
    }

    /// Stops accepting new planning work; queued and running batches finish.
    pub fn close(&self) {
        self.inner.accepting.store(false, Ordering::SeqCst);
        for pool in self.inner.pools.values() {
            pool.close();
        }
    }

    /// Answers everything still queued with UNAVAILABLE.
    pub fn abort(&self) {
        for pool in self.inner.pools.values() {
            pool.abort();
        }
    }

    /// Runs `f` on the CPU pool (features, scoring), off the tokio reactor.
    async fn offload<T: Send + 'static>(&self, f: impl FnOnce() -> T + Send + 'static) -> Result<T, ServiceError> {
        let (tx, rx) = oneshot::channel();
        self.inner.cpu.spawn(move || {
            let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(f));
            let _ = tx.send(r);
        });
        match rx.await {
            Ok(Ok(v)) => Ok(v),
            Ok(Err(_)) => Err(ServiceError::Internal("a CPU task panicked".into())),
            Err(_) => Err(ServiceError::Internal("a CPU task was dropped".into())),
        }
    }

    /// Parses a proto3-JSON body on the CPU pool, off the reactor.
    pub async fn decode_json<T: serde::de::DeserializeOwned + Send + 'static>(
        &self,
        body: bytes::Bytes,
    ) -> Result<T, ServiceError> {
        self.offload(move || api::json::parse::<T>(&body)).await?.map_err(|v| {
            self.inner.metrics.reject("invalid");
            ServiceError::InvalidArgument(vec![v])
        })
    }

    /// Decodes a protobuf request message on the CPU pool, off the reactor (a message can be as large as
    /// `max_request_bytes`); one that does not decode is the client's mistake.
    pub async fn decode_proto<T: prost::Message + Default + Send + 'static>(
        &self,
        body: bytes::Bytes,
    ) -> Result<T, ServiceError> {
        self.offload(move || T::decode(body)).await?.map_err(|e| {
            self.inner.metrics.reject("invalid");
            ServiceError::invalid("", format!("{}: {e}", super::codec::DECODE_ERROR_PREFIX))
        })
    }

    fn planner_info(&self, info: &PlannerInfo) -> pb::PlannerInfo {
        let model = info.model.clone().unwrap_or_default();
        pb::PlannerInfo {
            is_default: info.name == self.inner.planners.default_name(),
            name: info.name.clone(),
            description: info.description.clone(),
            uses_sensors: info.needs.sensors,
            needs_scoring_context: info.needs.scoring,
            model_variant: model.variant,
            parameters: model.parameters,
            weights_source: model.weights_source,
            weights_sha256: model.weights_sha256,
            config_json: model.config_json,
            precision: model.precision,
            conv_backend: model.conv_backend,
            kernel: model.kernel,
            training: model.training,
            conv3x3: model.conv3x3,
        }
    }

    /// The planners this server runs.
    pub fn list_planners(&self) -> pb::ListPlannersResponse {
        pb::ListPlannersResponse {
            planners: self.inner.planners.iter().map(|r| self.planner_info(&r.info)).collect(),
            default_planner: self.inner.planners.default_name().to_string(),
        }
    }

    /// Planners, model, weights, limits.
    pub fn model_info(&self) -> pb::ModelInfo {
        let cfg = &self.inner.cfg;
        let listed = self.list_planners();
        pb::ModelInfo {
            version: env!("CARGO_PKG_VERSION").to_string(),
            planners: listed.planners,
            default_planner: listed.default_planner,
            limits: Some(pb::Limits {
                max_request_bytes: cfg.max_request_bytes as u64,
                max_lidar_points: cfg.max_lidar_points as u32,
                max_cameras: cfg.max_cameras as u32,
                max_agents: cfg.max_agents as u32,
                max_polygons: cfg.max_polygons as u32,
                max_batch_size: cfg.max_batch_size as u32,
                max_queue_size: cfg.max_queue_size as u32,
                default_timeout_ms: cfg.default_timeout_ms as u32,
                max_image_pixels: cfg.max_image_pixels as u32,
                max_batch_items: cfg.max_batch_items as u32,
                max_polygon_vertices: cfg.max_polygon_vertices as u32,
                max_lane_graph_items: cfg.max_lane_graph_items as u32,
                max_path_points: cfg.max_path_points as u32,
            }),
            workers: cfg.workers as u32,
            threads_per_worker: cfg.resolved_threads_per_worker() as u32,
        }
    }
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}
