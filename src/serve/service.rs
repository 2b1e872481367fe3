//! The service functions both surfaces (and `drama plan`) call: admission, validation, features, the planner
//! pools, scoring and the response with its stage timings. gRPC and HTTP only translate in and out.

use std::{
    collections::HashMap,
    sync::{
        Arc,
        atomic::{AtomicBool, Ordering},
    },
    time::{Duration, Instant},
};

use tokio::sync::{OwnedSemaphorePermit, Semaphore, oneshot, watch};

use super::{
    batcher::{Job, PlannerPool, PoolConfig},
    errors::ServiceError,
    metrics::Metrics,
    scoring::Scored,
};
use crate::{
    api::{self, Limits, pb},
    config::ServeConfig,
    features::{FeatureBuilder, FeatureConfig},
    pdm::Metric,
    planner::{PlanInput, PlannerInfo, Planners, Registered},
    scene::scoring::{PreviousFrame, ScoringScene, Trajectory},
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
}

/// The planning service. Cheap to clone; all clones share one state.
#[derive(Clone)]
pub struct Service {
    inner: Arc<Inner>,
}

/// Counts a request as cancelled when its future is dropped before it finished (the client went away): the
/// gRPC or HTTP connection dropped the handler, wherever it was waiting (features, queue, scoring).
struct CancelGuard {
    metrics: Metrics,
    done: bool,
}

impl Drop for CancelGuard {
    fn drop(&mut self) {
        if !self.done {
            self.metrics.reject("cancelled");
        }
    }
}

/// A request's hold on an in-flight slot; released when the answer is sent.
pub struct Admission {
    _permit: OwnedSemaphorePermit,
    metrics: Metrics,
}

impl Drop for Admission {
    fn drop(&mut self) {
        self.metrics.inflight.dec();
    }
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
            self.pool(name)?.submit(Job { input, deadline, enqueued: Instant::now(), reply: tx })?;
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

    fn admit(&self) -> Result<Admission, ServiceError> {
        if !self.inner.accepting.load(Ordering::SeqCst) {
            self.inner.metrics.reject("unavailable");
            let reason = if self.inner.draining.load(Ordering::SeqCst) { "shutting down" } else { "not ready" };
            return Err(ServiceError::Unavailable { reason: reason.into() });
        }
        match self.inner.inflight.clone().try_acquire_owned() {
            Ok(permit) => {
                self.inner.metrics.inflight.inc();
                Ok(Admission { _permit: permit, metrics: self.inner.metrics.clone() })
            }
            Err(_) => {
                self.inner.metrics.reject("inflight_limit");
                Err(ServiceError::Overloaded {
                    reason: "too many requests in flight",
                    retry_after: Duration::from_millis(100),
                })
            }
        }
    }

    fn deadline(&self, ctx: &CallContext, own: Option<Duration>, start: Instant) -> Instant {
        let mut d = start + self.inner.cfg.default_timeout();
        if let Some(t) = own {
            d = d.min(start + t);
        }
        if let Some(t) = ctx.deadline {
            d = d.min(t);
        }
        d
    }

    fn invalid(&self, v: Vec<crate::scene::FieldViolation>) -> ServiceError {
        self.inner.metrics.reject("invalid");
        ServiceError::InvalidArgument(v)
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

    /// Takes an in-flight slot for a request whose body is still to be read (REST admits before reading, so
    /// an overloaded server refuses a request before paying for its body); pass it to the `*_admitted` calls.
    pub fn admit_request(&self) -> Result<Admission, ServiceError> {
        self.admit()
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

    /// Plans one scene (and scores it when asked).
    pub async fn plan(&self, req: pb::PlanRequest, ctx: CallContext) -> Result<pb::PlanResponse, ServiceError> {
        self.counting_cancellation(self.plan_inner(req, ctx, None)).await
    }

    /// [`Service::plan`] for a request admitted already ([`Service::admit_request`]); the caller counts a
    /// cancellation over the whole call ([`Service::counting_cancellation`]), body reading included.
    pub async fn plan_admitted(
        &self,
        req: pb::PlanRequest,
        ctx: CallContext,
        admission: Admission,
    ) -> Result<pb::PlanResponse, ServiceError> {
        self.plan_inner(req, ctx, Some(admission)).await
    }

    /// Runs a request's future, counting it as cancelled if it is dropped before it finishes.
    pub async fn counting_cancellation<T>(&self, fut: impl std::future::Future<Output = T>) -> T {
        let mut guard = CancelGuard { metrics: self.inner.metrics.clone(), done: false };
        let result = fut.await;
        guard.done = true;
        result
    }

    async fn plan_inner(
        &self,
        req: pb::PlanRequest,
        ctx: CallContext,
        admitted: Option<Admission>,
    ) -> Result<pb::PlanResponse, ServiceError> {
        let start = Instant::now();
        let _admission = match admitted {
            Some(a) => a,
            None => self.admit()?,
        };
        // Validation walks every field (a scene can hold 10^5 polygon vertices): on the CPU pool.
        let this = self.clone();
        let checked = self
            .offload(move || {
                let planners = &this.inner.planners;
                let valid = api::convert::plan_request(req, &this.inner.limits, |name| {
                    planners.resolve(name).map(|r| (r.info.name.clone(), r.info.needs))
                })?;
                match valid.scoring.as_ref().map(|scene| super::scoring::validate(scene, None)) {
                    Some(v) if !v.is_empty() => Err(v),
                    _ => Ok(valid),
                }
            })
            .await?;
        let valid = checked.map_err(|v| self.invalid(v))?;
        let planners = &self.inner.planners;
        let decode = start.elapsed();
        self.inner.metrics.observe_stage("decode", decode.as_secs_f64());
        let deadline = self.deadline(&ctx, valid.timeout, start);
        let info = &planners.resolve(&valid.planner).map_err(ServiceError::Internal)?.info;

        // Refuse now, before the features are paid for, a request the queue ahead makes late; while they are
        // built it counts as queued, so a burst is judged as a whole.
        let reservation = self.pool(&valid.planner)?.reserve(deadline, start)?;
        let status = valid.sensors.status;
        // Decode, stitch and rasterise before queueing, so the queue holds fixed-size tensors.
        let mut features_ms = 0.0;
        let mut warnings = Vec::new();
        let features = if info.needs.sensors {
            let started = Instant::now();
            let builder = FeatureBuilder::new(FeatureConfig {
                allow_missing_cameras: valid.allow_missing_cameras,
                lidar_ground_plane: info.needs.lidar_ground_plane,
                ..self.inner.features.clone()
            });
            let sensors = valid.sensors;
            // The deadline holds during feature building too (the CPU pool can be backed up under load).
            let built =
                match tokio::time::timeout_at(deadline.into(), self.offload(move || builder.build(&sensors))).await {
                    Ok(built) => built?,
                    Err(_) => {
                        self.inner.metrics.reject("deadline");
                        return Err(ServiceError::DeadlineExceeded(start.elapsed()));
                    }
                };
            let f = built.map_err(|v| self.invalid(v.into_iter().map(|f| f.prefixed("scene")).collect()))?;
            features_ms = ms(started.elapsed());
            self.inner.metrics.observe_stage("features", started.elapsed().as_secs_f64());
            warnings.extend(f.degraded.iter().cloned());
            Some(Arc::new(f))
        } else {
            None
        };
        let scoring = valid.scoring.map(Arc::new);
        let input = PlanInput { status, features, scoring: scoring.clone() };
        let (tx, rx) = oneshot::channel();
        drop(reservation);
        self.pool(&valid.planner)?.submit(Job { input, deadline, enqueued: Instant::now(), reply: tx })?;
        let out = match tokio::time::timeout_at(deadline.into(), rx).await {
            Ok(Ok(answer)) => answer?,
            Ok(Err(_)) => return Err(ServiceError::Internal("the worker dropped the request".into())),
            Err(_) => {
                self.inner.metrics.reject("deadline");
                return Err(ServiceError::DeadlineExceeded(start.elapsed()));
            }
        };
        self.inner.metrics.observe_stage("queue", out.queue_wait.as_secs_f64());

        let mut scoring_ms = 0.0;
        let (mut score, mut epdms) = (None, None);
        if let (true, Some(scene)) = (valid.score, scoring) {
            let started = Instant::now();
            let s = self
                .score_scene(scene, out.trajectory.clone(), valid.metric, valid.previous_frame, deadline)
                .await
                .map_err(|e| match e {
                    // the previous frame sits in the options of a plan request
                    ServiceError::InvalidArgument(v) => ServiceError::InvalidArgument(
                        v.into_iter()
                            .map(|f| if f.field.starts_with("previous_frame") { f.prefixed("options") } else { f })
                            .collect(),
                    ),
                    other => other,
                })?;
            scoring_ms = ms(started.elapsed());
            match s {
                Scored::Pdms(p) => score = Some(p),
                Scored::Epdms(e) => epdms = Some(e),
            }
        }
        let model = info.model.as_ref();
        Ok(pb::PlanResponse {
            request_id: valid.request_id,
            trajectory: Some(api::convert::trajectory_to_pb(&out.trajectory)),
            planner: info.name.clone(),
            model_variant: model.map(|m| m.variant.clone()).unwrap_or_default(),
            weights_sha256: model.map(|m| m.weights_sha256.clone()).unwrap_or_default(),
            score,
            timings: Some(pb::StageTimings {
                decode_ms: ms(decode),
                features_ms,
                queue_ms: ms(out.queue_wait),
                inference_ms: ms(out.inference),
                scoring_ms,
                total_ms: ms(start.elapsed()),
            }),
            warnings,
            batch_size: out.batch_size as u32,
            epdms,
        })
    }

    /// Scores a given trajectory on a scene.
    pub async fn score(&self, req: pb::ScoreRequest, ctx: CallContext) -> Result<pb::ScoreResponse, ServiceError> {
        self.counting_cancellation(self.score_inner(req, ctx, None)).await
    }

    /// [`Service::score`] for a request admitted already.
    pub async fn score_admitted(
        &self,
        req: pb::ScoreRequest,
        ctx: CallContext,
        admission: Admission,
    ) -> Result<pb::ScoreResponse, ServiceError> {
        self.score_inner(req, ctx, Some(admission)).await
    }

    async fn score_inner(
        &self,
        req: pb::ScoreRequest,
        ctx: CallContext,
        admitted: Option<Admission>,
    ) -> Result<pb::ScoreResponse, ServiceError> {
        let start = Instant::now();
        let _admission = match admitted {
            Some(a) => a,
            None => self.admit()?,
        };
        let limits = self.inner.limits.clone();
        let checked = self
            .offload(move || {
                let valid = api::convert::score_request(req, &limits)?;
                let v = super::scoring::validate(&valid.scoring, Some(&valid.trajectory));
                if v.is_empty() { Ok(valid) } else { Err(v) }
            })
            .await?;
        let valid = checked.map_err(|v| self.invalid(v))?;
        let decode = start.elapsed();
        self.inner.metrics.observe_stage("decode", decode.as_secs_f64());
        let deadline = self.deadline(&ctx, valid.timeout, start);
        let started = Instant::now();
        let scored = self
            .score_scene(Arc::new(valid.scoring), valid.trajectory, valid.metric, valid.previous_frame, deadline)
            .await?;
        let (score, epdms) = match scored {
            Scored::Pdms(p) => (Some(p), None),
            Scored::Epdms(e) => (None, Some(e)),
        };
        Ok(pb::ScoreResponse {
            request_id: valid.request_id,
            score,
            epdms,
            timings: Some(pb::StageTimings {
                decode_ms: ms(decode),
                scoring_ms: ms(started.elapsed()),
                total_ms: ms(start.elapsed()),
                ..Default::default()
            }),
        })
    }

    /// Scores many frames as one batch (EPDMS pairs adjacent frames of a log).
    pub async fn score_batch(
        &self,
        req: pb::ScoreBatchRequest,
        ctx: CallContext,
    ) -> Result<pb::ScoreBatchResponse, ServiceError> {
        self.counting_cancellation(self.score_batch_inner(req, ctx, None)).await
    }

    /// [`Service::score_batch`] for a request admitted already.
    pub async fn score_batch_admitted(
        &self,
        req: pb::ScoreBatchRequest,
        ctx: CallContext,
        admission: Admission,
    ) -> Result<pb::ScoreBatchResponse, ServiceError> {
        self.score_batch_inner(req, ctx, Some(admission)).await
    }

    async fn score_batch_inner(
        &self,
        req: pb::ScoreBatchRequest,
        ctx: CallContext,
        admitted: Option<Admission>,
    ) -> Result<pb::ScoreBatchResponse, ServiceError> {
        let start = Instant::now();
        let _admission = match admitted {
            Some(a) => a,
            None => self.admit()?,
        };
        let limits = self.inner.limits.clone();
        let valid = self
            .offload(move || api::convert::score_batch_request(req, &limits))
            .await?
            .map_err(|v| self.invalid(v))?;
        let decode = start.elapsed();
        self.inner.metrics.observe_stage("decode", decode.as_secs_f64());
        let deadline = self.deadline(&ctx, valid.timeout, start);
        let started = Instant::now();
        let metric = valid.metric;
        let items = valid.items;
        let work = self.offload(move || {
            let ok: Vec<(usize, &(ScoringScene, Trajectory))> =
                items.iter().enumerate().filter_map(|(i, r)| r.as_ref().ok().map(|x| (i, x))).collect();
            let pairs: Vec<(&ScoringScene, &Trajectory)> = ok.iter().map(|(_, (s, t))| (s, t)).collect();
            let scored = crate::pdm::closed::budget::within(deadline, || super::scoring::score_batch(&pairs, metric));
            let mut out: Vec<Result<Scored, ServiceError>> = items
                .iter()
                .map(|r| match r {
                    Ok(_) => Err(ServiceError::Internal("not scored".into())),
                    Err(v) => Err(ServiceError::InvalidArgument(v.clone())),
                })
                .collect();
            for ((i, _), r) in ok.iter().zip(scored) {
                // the scorer's paths are relative to the item
                out[*i] = r.map_err(|e| match e {
                    ServiceError::InvalidArgument(v) => ServiceError::InvalidArgument(
                        v.into_iter().map(|f| f.prefixed(&format!("items[{i}]"))).collect(),
                    ),
                    other => other,
                });
            }
            out
        });
        let results = match tokio::time::timeout_at(deadline.into(), work).await {
            Ok(r) => r?,
            Err(_) => {
                self.inner.metrics.reject("deadline");
                return Err(ServiceError::DeadlineExceeded(start.elapsed()));
            }
        };
        self.inner.metrics.observe_stage("scoring", started.elapsed().as_secs_f64());
        let results: Vec<Result<Scored, ServiceError>> = results
            .into_iter()
            .map(|r| match r {
                Ok(s) if !s.all_finite() => {
                    self.inner.metrics.reject("non_finite");
                    Err(ServiceError::Internal("the scorer produced a non-finite score".into()))
                }
                other => other,
            })
            .collect();
        for r in results.iter().flatten() {
            self.inner.metrics.pdm_score.with_label_values(&[r.metric_name()]).observe(r.value());
        }
        let (average_score, average_epdms) = super::scoring::batch_average(&results, metric);
        let scored = results.iter().filter(|r| r.is_ok()).count() as u32;
        Ok(pb::ScoreBatchResponse {
            request_id: valid.request_id,
            results: results
                .into_iter()
                .map(|r| pb::ScoreBatchResult {
                    result: Some(match r {
                        Ok(Scored::Pdms(p)) => pb::score_batch_result::Result::Score(p),
                        Ok(Scored::Epdms(e)) => pb::score_batch_result::Result::Epdms(e),
                        Err(e) => pb::score_batch_result::Result::Error(e.to_pb()),
                    }),
                })
                .collect(),
            average_score,
            average_epdms,
            scored,
            timings: Some(pb::StageTimings {
                decode_ms: ms(decode),
                scoring_ms: ms(started.elapsed()),
                total_ms: ms(start.elapsed()),
                ..Default::default()
            }),
        })
    }

    async fn score_scene(
        &self,
        scene: Arc<ScoringScene>,
        trajectory: Trajectory,
        metric: Metric,
        previous: Option<PreviousFrame>,
        deadline: Instant,
    ) -> Result<Scored, ServiceError> {
        let started = Instant::now();
        let work = self.offload(move || {
            // PDM-Closed's route search (a reference from the lane graph) stops at the deadline too
            crate::pdm::closed::budget::within(deadline, || {
                super::scoring::score_with(&scene, &trajectory, metric, previous.as_ref())
            })
        });
        let result = match tokio::time::timeout_at(deadline.into(), work).await {
            Ok(r) => r??,
            Err(_) => {
                self.inner.metrics.reject("deadline");
                return Err(ServiceError::DeadlineExceeded(started.elapsed()));
            }
        };
        self.inner.metrics.observe_stage("scoring", started.elapsed().as_secs_f64());
        if !result.all_finite() {
            self.inner.metrics.reject("non_finite");
            return Err(ServiceError::Internal("the scorer produced a non-finite score".into()));
        }
        self.inner.metrics.pdm_score.with_label_values(&[result.metric_name()]).observe(result.value());
        Ok(result)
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
