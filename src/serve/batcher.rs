//! One planner's pool: a bounded queue owned by one batcher task, which forms a batch whenever a worker is
//! free (up to `max_batch_size`, waiting at most `max_batch_delay` after the oldest request for more), and N
//! worker OS threads that run the planner, each in its own compute thread pool.
//!
//! Cancelled requests (the caller dropped its answer channel) and expired ones are skipped before inference;
//! a panic inside a batch fails only that batch and the worker carries on.

use std::{
    panic::AssertUnwindSafe,
    sync::{
        Arc,
        atomic::{AtomicBool, Ordering},
    },
    time::{Duration, Instant},
};

use tokio::sync::{OwnedSemaphorePermit, Semaphore, mpsc, oneshot, watch};

use super::{
    clock::{BatchClock, Forecast},
    errors::ServiceError,
    metrics::Metrics,
};
use crate::{
    features::{FeatureBuilder, Features},
    planner::{PlanError, PlanInput, Planner},
    scene::{FieldViolation, context::Trajectory, sensors::SensorScene},
};

/// Sizing of one planner pool.
#[derive(Debug, Clone)]
pub struct PoolConfig {
    /// Worker OS threads.
    pub workers: usize,
    /// Compute threads inside each worker.
    pub threads_per_worker: usize,
    /// Largest batch.
    pub max_batch_size: usize,
    /// Longest wait for a fuller batch, measured from the oldest queued request.
    pub max_batch_delay: Duration,
    /// Most queued requests.
    pub max_queue_size: usize,
}

/// One queued request.
pub struct Job {
    /// What to plan.
    pub input: PlanInput,
    /// When the answer is no longer wanted.
    pub deadline: Instant,
    /// When it was queued.
    pub enqueued: Instant,
    /// Where the answer goes.
    pub reply: oneshot::Sender<Result<JobOutput, ServiceError>>,
    /// The request's tracing span: the worker runs the job's `inference` span inside it.
    pub span: tracing::Span,
    /// The `queue` span, open from submission to the start of the job's batch.
    pub queued: tracing::Span,
    /// Features the worker builds into `input` before the batch runs (`--features-on worker`).
    pub features: Option<FeatureWork>,
}

/// A scene whose network inputs the worker builds itself, on its compute threads, right before the batch.
pub struct FeatureWork {
    /// The builder, configured for this request and planner.
    pub builder: FeatureBuilder,
    /// The sensors to build from.
    pub sensors: SensorScene,
}

impl Job {
    /// A job queued now, inside the caller's current span.
    pub fn new(input: PlanInput, deadline: Instant, reply: oneshot::Sender<Result<JobOutput, ServiceError>>) -> Self {
        Self {
            input,
            deadline,
            enqueued: Instant::now(),
            reply,
            span: tracing::Span::current(),
            queued: tracing::info_span!("queue"),
            features: None,
        }
    }

    /// The same job, with its features left for the worker to build.
    pub fn with_features(mut self, work: FeatureWork) -> Self {
        self.features = Some(work);
        self
    }
}

/// A planned request with its timings.
#[derive(Debug, Clone)]
pub struct JobOutput {
    /// The plan.
    pub trajectory: Trajectory,
    /// Time from queueing to the start of its batch.
    pub queue_wait: Duration,
    /// Duration of the batch it ran in.
    pub inference: Duration,
    /// Size of that batch.
    pub batch_size: usize,
    /// The features the worker built for it ([`Job::with_features`]), for the response's warnings and picture.
    pub features: Option<Arc<Features>>,
    /// How long the worker's feature phase took before the batch (zero without one).
    pub features_time: Duration,
}

struct WorkItem {
    jobs: Vec<Job>,
    _permit: OwnedSemaphorePermit,
}

/// A running pool for one planner.
pub struct PlannerPool {
    name: String,
    tx: mpsc::Sender<Job>,
    closing: watch::Sender<bool>,
    aborted: Arc<AtomicBool>,
    metrics: Metrics,
    clock: Arc<BatchClock>,
    /// Requests admitted by [`PlannerPool::reserve`] and not yet queued (their features are being built).
    pending: Arc<std::sync::atomic::AtomicUsize>,
}

/// A place in line held while a request's features are built (see [`PlannerPool::reserve`]).
pub struct Reservation {
    pending: Arc<std::sync::atomic::AtomicUsize>,
}

impl Drop for Reservation {
    fn drop(&mut self) {
        self.pending.fetch_sub(1, Ordering::SeqCst);
    }
}

impl PlannerPool {
    /// Starts the batcher task (on the current tokio runtime) and the worker threads.
    pub fn start(planner: Arc<dyn Planner>, cfg: PoolConfig, metrics: Metrics) -> anyhow::Result<Self> {
        let name = planner.info().name;
        let workers = cfg.workers.max(1);
        let (tx, rx) = mpsc::channel(cfg.max_queue_size.max(1));
        let (closing, closing_rx) = watch::channel(false);
        let idle = Arc::new(Semaphore::new(workers));
        let aborted = Arc::new(AtomicBool::new(false));
        let (work_tx, work_rx) = crossbeam_channel::unbounded::<WorkItem>();
        let clock = Arc::new(BatchClock::new(workers, cfg.max_batch_size.max(1)));
        for w in 0..workers {
            let compute = rayon::ThreadPoolBuilder::new()
                .num_threads(cfg.threads_per_worker.max(1))
                .thread_name(move |i| format!("{w}-compute-{i}"))
                .build()?;
            let ctx = WorkerCtx {
                index: w,
                clock: clock.clone(),
                name: name.clone(),
                planner: planner.clone(),
                rx: work_rx.clone(),
                metrics: metrics.clone(),
                aborted: aborted.clone(),
                compute,
                batches_run: std::sync::atomic::AtomicUsize::new(0),
            };
            std::thread::Builder::new().name(format!("{name}-worker-{w}")).spawn(move || ctx.run())?;
        }
        let batcher = Batcher {
            name: name.clone(),
            rx,
            closing: closing_rx,
            idle: idle.clone(),
            work_tx,
            metrics: metrics.clone(),
            max_batch_size: cfg.max_batch_size.max(1),
            max_batch_delay: cfg.max_batch_delay,
            aborted: aborted.clone(),
            clock: clock.clone(),
        };
        tokio::spawn(batcher.run());
        Ok(Self { name, tx, closing, aborted, metrics, clock, pending: Default::default() })
    }

    /// Requests waiting in the queue, and those admitted that will join it once their features are built.
    fn queued(&self) -> usize {
        self.tx.max_capacity() - self.tx.capacity() + self.pending.load(Ordering::SeqCst)
    }

    /// Admits a request before its features are built: refused as [`PlannerPool::check_deadline`] refuses, or
    /// counted as queued until the returned reservation is dropped (drop it just before [`PlannerPool::submit`]).
    /// A burst is then refused at once instead of paying for every member's features first.
    pub fn reserve(&self, deadline: Instant, enqueued: Instant) -> Result<Reservation, ServiceError> {
        self.check_deadline(deadline, enqueued)?;
        self.pending.fetch_add(1, Ordering::SeqCst);
        Ok(Reservation { pending: self.pending.clone() })
    }

    /// Refuses at once a request that cannot be answered before `deadline`: `DEADLINE_EXCEEDED` when even an
    /// idle worker is too slow for it, `RESOURCE_EXHAUSTED` (with the time after which a request with the
    /// same budget fits again) when the queue ahead makes it late. Nothing is refused before the pool has
    /// measured a batch.
    pub fn check_deadline(&self, deadline: Instant, enqueued: Instant) -> Result<(), ServiceError> {
        match self.clock.forecast(self.queued(), deadline) {
            Forecast::InTime => Ok(()),
            Forecast::Impossible => {
                self.metrics.reject("deadline");
                Err(ServiceError::DeadlineExceeded(enqueued.elapsed()))
            }
            Forecast::Late(after) => {
                self.metrics.reject("deadline_unmeetable");
                Err(ServiceError::Overloaded {
                    reason: "the queue ahead would not finish before this request's deadline",
                    retry_after: after.max(Duration::from_millis(1)),
                })
            }
        }
    }

    /// Queues a request, or refuses it at once when the queue is full or closed, or when it could not be
    /// answered before its deadline ([`PlannerPool::check_deadline`]).
    pub fn submit(&self, job: Job) -> Result<(), ServiceError> {
        if !self.aborted.load(Ordering::SeqCst) {
            self.check_deadline(job.deadline, job.enqueued)?;
        }
        match self.tx.try_send(job) {
            Ok(()) => {
                self.metrics.queue_depth.with_label_values(&[&self.name]).inc();
                Ok(())
            }
            Err(mpsc::error::TrySendError::Full(_)) => {
                self.metrics.reject("queue_full");
                let retry_after = self.clock.drain_time(self.queued()).unwrap_or(Duration::from_millis(100));
                Err(ServiceError::Overloaded {
                    reason: "queue full",
                    retry_after: retry_after.max(Duration::from_millis(1)),
                })
            }
            Err(mpsc::error::TrySendError::Closed(_)) => {
                self.metrics.reject("unavailable");
                Err(ServiceError::Unavailable { reason: "shutting down".into() })
            }
        }
    }

    /// Stops accepting; queued requests still run.
    pub fn close(&self) {
        let _ = self.closing.send(true);
    }

    /// Answers everything still queued or not yet started with UNAVAILABLE.
    pub fn abort(&self) {
        self.aborted.store(true, Ordering::SeqCst);
        self.close();
    }
}

struct Batcher {
    name: String,
    rx: mpsc::Receiver<Job>,
    closing: watch::Receiver<bool>,
    idle: Arc<Semaphore>,
    work_tx: crossbeam_channel::Sender<WorkItem>,
    metrics: Metrics,
    max_batch_size: usize,
    max_batch_delay: Duration,
    aborted: Arc<AtomicBool>,
    clock: Arc<BatchClock>,
}

impl Batcher {
    async fn recv(&mut self) -> Option<Job> {
        loop {
            if *self.closing.borrow() {
                self.rx.close();
            }
            tokio::select! {
                job = self.rx.recv() => {
                    if job.is_some() {
                        self.metrics.queue_depth.with_label_values(&[&self.name]).dec();
                    }
                    return job;
                }
                changed = self.closing.changed() => {
                    if changed.is_err() {
                        // The pool handle is gone: stop accepting, drain what is queued.
                        self.rx.close();
                    }
                }
            }
        }
    }

    /// Keeps a job if it is still wanted; answers or drops it otherwise.
    fn admit(&self, job: Job, batch: &mut Vec<Job>) {
        if job.reply.is_closed() {
            // The caller went away (the service counts the cancellation): drop it.
            return;
        }
        if self.aborted.load(Ordering::SeqCst) {
            self.metrics.reject("unavailable");
            let _ = job.reply.send(Err(ServiceError::Unavailable { reason: "shutting down".into() }));
        } else if Instant::now() >= job.deadline {
            self.metrics.reject("deadline");
            let waited = job.enqueued.elapsed();
            let _ = job.reply.send(Err(ServiceError::DeadlineExceeded(waited)));
        } else {
            batch.push(job);
        }
    }

    /// Resolves once the pool is aborted.
    async fn aborted(&mut self) {
        while !self.aborted.load(Ordering::SeqCst) {
            if self.closing.changed().await.is_err() {
                // the pool handle is gone and can no longer abort
                std::future::pending::<()>().await;
            }
        }
    }

    /// Answers everything queued `UNAVAILABLE` and stops accepting (abort while every worker is busy).
    fn drain_unavailable(&mut self) {
        self.rx.close();
        while let Ok(job) = self.rx.try_recv() {
            self.metrics.queue_depth.with_label_values(&[&self.name]).dec();
            if !job.reply.is_closed() {
                self.metrics.reject("unavailable");
                let _ = job.reply.send(Err(ServiceError::Unavailable { reason: "shutting down".into() }));
            }
        }
    }

    async fn run(mut self) {
        loop {
            // A batch is formed only once a worker is free, so requests accumulate in the queue meanwhile;
            // an abort meanwhile answers them at once instead of when a worker frees up.
            let idle = self.idle.clone();
            let permit = tokio::select! {
                p = idle.acquire_owned() => match p {
                    Ok(p) => p,
                    Err(_) => return,
                },
                () = self.aborted() => {
                    self.drain_unavailable();
                    return;
                }
            };
            let mut batch = Vec::with_capacity(self.max_batch_size);
            let Some(first) = self.recv().await else { return };
            let window_end = first.enqueued + self.max_batch_delay;
            self.admit(first, &mut batch);
            while batch.len() < self.max_batch_size {
                // Take what is already queued without waiting, then wait out the window for more.
                match self.rx.try_recv() {
                    Ok(job) => {
                        self.metrics.queue_depth.with_label_values(&[&self.name]).dec();
                        self.admit(job, &mut batch);
                        continue;
                    }
                    Err(mpsc::error::TryRecvError::Disconnected) => break,
                    Err(mpsc::error::TryRecvError::Empty) => {}
                }
                if batch.is_empty() || Instant::now() >= window_end {
                    break;
                }
                match tokio::time::timeout_at(window_end.into(), self.recv()).await {
                    Ok(Some(job)) => self.admit(job, &mut batch),
                    Ok(None) | Err(_) => break,
                }
            }
            // Never start a batch that cannot finish before a member's deadline: that member is answered now,
            // and the rest run (a smaller batch, so the check is repeated).
            while let Some(took) = self.clock.estimate(batch.len()) {
                let end = Instant::now() + took;
                let (late, fine): (Vec<Job>, Vec<Job>) = batch.into_iter().partition(|j| j.deadline < end);
                batch = fine;
                if late.is_empty() {
                    break;
                }
                for job in late {
                    self.metrics.reject("deadline");
                    let _ = job.reply.send(Err(ServiceError::DeadlineExceeded(job.enqueued.elapsed())));
                }
            }
            if batch.is_empty() {
                continue;
            }
            if self.work_tx.send(WorkItem { jobs: batch, _permit: permit }).is_err() {
                return;
            }
        }
    }
}

struct WorkerCtx {
    index: usize,
    clock: Arc<BatchClock>,
    name: String,
    planner: Arc<dyn Planner>,
    rx: crossbeam_channel::Receiver<WorkItem>,
    metrics: Metrics,
    aborted: Arc<AtomicBool>,
    compute: rayon::ThreadPool,
    batches_run: std::sync::atomic::AtomicUsize,
}

impl WorkerCtx {
    fn run(self) {
        while let Ok(item) = self.rx.recv() {
            self.run_batch(item);
        }
    }

    /// Builds the features of the jobs that left them to the worker ([`Job::with_features`]), in parallel on
    /// this worker's compute threads (one job: its cameras in parallel). Returns how long it took and, per job,
    /// whether its features were built here, or why they could not be.
    fn build_features(&self, jobs: &mut [Job]) -> (Duration, Vec<Result<bool, ServiceError>>) {
        let work: Vec<(usize, FeatureWork)> =
            jobs.iter_mut().enumerate().filter_map(|(i, j)| j.features.take().map(|w| (i, w))).collect();
        let mut outcomes: Vec<Result<bool, ServiceError>> = (0..jobs.len()).map(|_| Ok(false)).collect();
        if work.is_empty() {
            return (Duration::ZERO, outcomes);
        }
        let started = Instant::now();
        let build = |w: &FeatureWork, parallel: bool| -> Result<Features, ServiceError> {
            let built = std::panic::catch_unwind(AssertUnwindSafe(|| {
                if parallel { w.builder.build_in(&w.sensors, &self.compute) } else { w.builder.build(&w.sensors) }
            }));
            match built {
                Ok(Ok(f)) => Ok(f),
                Ok(Err(v)) => Err(ServiceError::InvalidArgument(
                    v.into_iter().map(|f: FieldViolation| f.prefixed("scene")).collect(),
                )),
                Err(_) => Err(ServiceError::Internal("feature building panicked".into())),
            }
        };
        let built: Vec<Result<Features, ServiceError>> = if let [(i, w)] = &work[..] {
            let _span = tracing::info_span!(parent: &jobs[*i].span, "features").entered();
            vec![build(w, true)]
        } else {
            use rayon::prelude::*;
            let spans: Vec<tracing::Span> =
                work.iter().map(|(i, _)| tracing::info_span!(parent: &jobs[*i].span, "features")).collect();
            self.compute.install(|| {
                work.par_iter().zip(spans).map(|((_, w), span)| span.in_scope(|| build(w, false))).collect()
            })
        };
        let took = started.elapsed();
        for ((i, _), result) in work.iter().zip(built) {
            self.metrics.observe_stage("features", took.as_secs_f64());
            outcomes[*i] = result.map(|f| {
                jobs[*i].input.features = Some(Arc::new(f));
                true
            });
        }
        (took, outcomes)
    }

    fn run_batch(&self, item: WorkItem) {
        let mut jobs = Vec::with_capacity(item.jobs.len());
        for job in item.jobs {
            if job.reply.is_closed() {
                // Cancelled while waiting for this worker (counted by the service).
                continue;
            }
            if self.aborted.load(Ordering::SeqCst) {
                self.metrics.reject("unavailable");
                let _ = job.reply.send(Err(ServiceError::Unavailable { reason: "shutting down".into() }));
            } else {
                jobs.push(job);
            }
        }
        if jobs.is_empty() {
            return;
        }
        let started = Instant::now();
        self.clock.started(self.index, jobs.len());
        // each member's queue wait ends here
        for j in &mut jobs {
            j.queued = tracing::Span::none();
        }
        let (features_time, outcomes) = self.build_features(&mut jobs);
        let now = Instant::now();
        let (mut kept, mut built_here) = (Vec::with_capacity(jobs.len()), Vec::with_capacity(jobs.len()));
        for (job, outcome) in jobs.into_iter().zip(outcomes) {
            match outcome {
                Ok(here) if features_time.is_zero() || now < job.deadline => {
                    kept.push(job);
                    built_here.push(here);
                }
                // the deadline passed while the features were built: not worth the network's time
                Ok(_) => {
                    self.metrics.reject("deadline");
                    let _ = job.reply.send(Err(ServiceError::DeadlineExceeded(job.enqueued.elapsed())));
                }
                Err(e) => {
                    if matches!(e, ServiceError::InvalidArgument(_)) {
                        self.metrics.reject("invalid");
                    }
                    let _ = job.reply.send(Err(e));
                }
            }
        }
        let jobs = kept;
        if jobs.is_empty() {
            self.clock.finished(self.index);
            return;
        }
        let n = jobs.len();
        // each member's inference begins here, in the member's own span
        let spans: Vec<tracing::Span> =
            jobs.iter().map(|j| tracing::info_span!(parent: &j.span, "inference", batch_size = n)).collect();
        let inputs: Vec<PlanInput> = jobs.iter().map(|j| j.input.clone()).collect();
        let last_deadline = jobs.iter().map(|j| j.deadline).max().unwrap_or_else(Instant::now);
        let planner = &self.planner;
        let network_started = Instant::now();
        let result = std::panic::catch_unwind(AssertUnwindSafe(|| {
            // searches that could outlast the batch stop at its members' last deadline
            self.compute.install(|| crate::pdm::closed::budget::within(last_deadline, || planner.plan_batch(&inputs)))
        }));
        let inference = network_started.elapsed();
        // the clock forecasts how long the worker is busy, so its batches include the feature phase
        let busy = started.elapsed();
        self.clock.finished(self.index);
        // The first batch of a worker carries its one-time costs (weight packing, page faults): an upper
        // bound until a real batch of that size is measured.
        if self.batches_run.fetch_add(1, Ordering::Relaxed) > 0 {
            self.clock.record(n, busy);
        } else {
            self.clock.record_first(n, busy);
        }
        self.metrics.batch_size.with_label_values(&[&self.name]).observe(n as f64);
        self.metrics.observe_stage("inference", inference.as_secs_f64());
        let outcome = match result {
            Ok(outputs) if outputs.len() == n => {
                self.metrics.batches.with_label_values(&[&self.name, "ok"]).inc();
                let answers = jobs.into_iter().zip(outputs).zip(spans).zip(inputs.into_iter().zip(built_here));
                for (((job, out), span), (input, here)) in answers {
                    let _entered = span.enter();
                    let queue_wait = started.saturating_duration_since(job.enqueued);
                    let (features, features_time) =
                        if here { (input.features, features_time) } else { (None, Duration::ZERO) };
                    let answer = match out {
                        // No response may carry a non-finite number: such a plan fails its request.
                        Ok(trajectory) if trajectory.poses.iter().flatten().any(|x| !x.is_finite()) => {
                            self.metrics.reject("non_finite");
                            tracing::error!(planner = %self.name, "planner produced a non-finite pose");
                            Err(ServiceError::Internal(format!("planner {} produced a non-finite pose", self.name)))
                        }
                        Ok(trajectory) if Instant::now() < job.deadline => {
                            Ok(JobOutput { trajectory, queue_wait, inference, batch_size: n, features, features_time })
                        }
                        Ok(_) => Err(ServiceError::DeadlineExceeded(job.enqueued.elapsed())),
                        Err(PlanError::Unplannable(why)) => Err(ServiceError::FailedPrecondition(why)),
                        Err(PlanError::Internal(why)) => Err(ServiceError::Internal(why)),
                    };
                    let _ = job.reply.send(answer);
                }
                return;
            }
            Ok(outputs) => {
                self.metrics.batches.with_label_values(&[&self.name, "error"]).inc();
                format!("planner returned {} answers for a batch of {n}", outputs.len())
            }
            Err(panic) => {
                self.metrics.batches.with_label_values(&[&self.name, "panic"]).inc();
                // The worker's state is only the immutable planner, so carrying on is a clean restart.
                self.metrics.worker_restarts.with_label_values(&[&self.name]).inc();
                let msg = panic
                    .downcast_ref::<String>()
                    .map(String::as_str)
                    .or_else(|| panic.downcast_ref::<&str>().copied())
                    .unwrap_or("panic");
                tracing::error!(planner = %self.name, "worker panicked in a batch of {n}: {msg}; restarting");
                format!("planner panicked: {msg}")
            }
        };
        for job in jobs {
            let _ = job.reply.send(Err(ServiceError::Internal(outcome.clone())));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{
        planner::{PlannerInfo, PlannerNeeds, constant_velocity::ConstantVelocity},
        scene::sensors::{DrivingCommand, EgoStatus},
    };

    /// Constant velocity, except that a scene at exactly 13 m/s makes it panic: a stand-in for a bug in a
    /// planner, to check what the pool does about it.
    struct PanicsAt13;

    impl Planner for PanicsAt13 {
        fn info(&self) -> PlannerInfo {
            PlannerInfo {
                name: "panics-at-13".into(),
                description: String::new(),
                needs: PlannerNeeds::default(),
                model: None,
                batches: true,
            }
        }

        fn plan(&self, input: &PlanInput) -> Result<Trajectory, PlanError> {
            assert!(input.status.velocity[0] != 13.0, "poisoned scene");
            ConstantVelocity.plan(input)
        }
    }

    /// Constant velocity, except that a scene at exactly 7 m/s yields NaN poses: a stand-in for a planner
    /// whose arithmetic overflowed.
    struct NanAt7;

    impl Planner for NanAt7 {
        fn info(&self) -> PlannerInfo {
            PlannerInfo { name: "nan-at-7".into(), ..PanicsAt13.info() }
        }

        fn plan(&self, input: &PlanInput) -> Result<Trajectory, PlanError> {
            let mut t = ConstantVelocity.plan(input)?;
            if input.status.velocity[0] == 7.0 {
                t.poses[3][1] = f64::NAN;
            }
            Ok(t)
        }
    }

    #[tokio::test]
    async fn a_non_finite_plan_fails_its_request_counted() {
        let metrics = Metrics::new(&["nan-at-7".to_string()]);
        let cfg = one_worker(4, Duration::from_millis(100));
        let pool = PlannerPool::start(Arc::new(NanAt7), cfg, metrics.clone()).unwrap();
        let (bad, good) = (submit(&pool, 7.0), submit(&pool, 5.0));
        match bad.await.unwrap() {
            Err(ServiceError::Internal(msg)) => assert!(msg.contains("non-finite"), "{msg}"),
            other => panic!("expected INTERNAL, got {other:?}"),
        }
        let out = good.await.unwrap().expect("the batch mate is answered");
        assert!(out.trajectory.poses.iter().flatten().all(|x| x.is_finite()));
        assert_eq!(metrics.rejections.with_label_values(&["non_finite"]).get(), 1);
    }

    /// One worker with one compute thread and a queue of 16.
    fn one_worker(max_batch_size: usize, max_batch_delay: Duration) -> PoolConfig {
        PoolConfig { workers: 1, threads_per_worker: 1, max_batch_size, max_batch_delay, max_queue_size: 16 }
    }

    fn input(v: f32) -> PlanInput {
        PlanInput {
            status: EgoStatus { command: DrivingCommand::Straight, velocity: [v, 0.0], acceleration: [0.0, 0.0] },
            features: None,
            scoring: None,
        }
    }

    fn submit(pool: &PlannerPool, v: f32) -> oneshot::Receiver<Result<JobOutput, ServiceError>> {
        let (tx, rx) = oneshot::channel();
        let now = Instant::now();
        pool.submit(Job::new(input(v), now + Duration::from_secs(10), tx)).unwrap();
        rx
    }

    #[tokio::test]
    async fn a_panic_fails_only_its_batch_and_the_worker_carries_on() {
        let metrics = Metrics::new(&["panics-at-13".to_string()]);
        let cfg = one_worker(4, Duration::from_millis(100));
        let pool = PlannerPool::start(Arc::new(PanicsAt13), cfg, metrics.clone()).unwrap();
        // One batch holding the poisoned scene and a good one: both fail with INTERNAL.
        let (a, b) = (submit(&pool, 13.0), submit(&pool, 5.0));
        for rx in [a, b] {
            match rx.await.unwrap() {
                Err(ServiceError::Internal(msg)) => assert!(msg.contains("panicked"), "{msg}"),
                other => panic!("expected INTERNAL, got {other:?}"),
            }
        }
        assert_eq!(metrics.worker_restarts.with_label_values(&["panics-at-13"]).get(), 1);
        // The next batch runs normally on the same pool.
        let out = submit(&pool, 4.0).await.unwrap().expect("the worker carried on");
        assert!((out.trajectory.poses[7][0] - 16.0).abs() < 1e-6);
        assert_eq!(metrics.batches.with_label_values(&["panics-at-13", "panic"]).get(), 1);
        assert_eq!(metrics.batches.with_label_values(&["panics-at-13", "ok"]).get(), 1);
    }

    #[tokio::test]
    async fn abort_answers_queued_work_unavailable() {
        let metrics = Metrics::new(&["panics-at-13".to_string()]);
        let cfg = one_worker(1, Duration::ZERO);
        let pool = PlannerPool::start(Arc::new(PanicsAt13), cfg, metrics).unwrap();
        pool.abort();
        let rx = submit_or_refused(&pool);
        if let Some(rx) = rx {
            assert!(matches!(rx.await.unwrap(), Err(ServiceError::Unavailable { .. })));
        }
    }

    /// A planner that says when it starts and then blocks until told to go on: a worker the test keeps busy.
    struct Gate {
        started: std::sync::Mutex<std::sync::mpsc::Sender<()>>,
        go: std::sync::Mutex<std::sync::mpsc::Receiver<()>>,
    }

    impl Planner for Gate {
        fn info(&self) -> PlannerInfo {
            PlannerInfo { name: "gate".into(), ..PanicsAt13.info() }
        }

        fn plan(&self, input: &PlanInput) -> Result<Trajectory, PlanError> {
            let _ = self.started.lock().unwrap_or_else(|p| p.into_inner()).send(());
            let _ = self.go.lock().unwrap_or_else(|p| p.into_inner()).recv_timeout(Duration::from_secs(30));
            ConstantVelocity.plan(input)
        }
    }

    #[tokio::test]
    async fn abort_with_every_worker_busy_answers_the_queue_unavailable_at_once() {
        let (go, gate) = std::sync::mpsc::channel();
        let (started_tx, started) = std::sync::mpsc::channel();
        let metrics = Metrics::new(&["gate".to_string()]);
        let cfg = one_worker(1, Duration::ZERO);
        let planner = Gate { started: std::sync::Mutex::new(started_tx), go: std::sync::Mutex::new(gate) };
        let pool = PlannerPool::start(Arc::new(planner), cfg, metrics.clone()).unwrap();
        let running = submit(&pool, 1.0);
        // wait until the worker runs the first request
        tokio::task::spawn_blocking(move || started.recv_timeout(Duration::from_secs(30)))
            .await
            .unwrap()
            .expect("the worker starts the first request");
        let queued: Vec<_> = (0..3).map(|i| submit(&pool, 2.0 + f32::from(i as u8))).collect();
        pool.abort();
        for rx in queued {
            // answered while the worker is still blocked
            let answer = tokio::time::timeout(Duration::from_secs(10), rx).await.expect("answered at once");
            assert!(matches!(answer.unwrap(), Err(ServiceError::Unavailable { .. })));
        }
        let _ = go.send(());
        let first = running.await.unwrap();
        assert!(
            matches!(first, Ok(_) | Err(ServiceError::Unavailable { .. })),
            "the running request finishes or is answered UNAVAILABLE: {first:?}"
        );
    }

    /// After `abort` a submit is either refused at once or answered UNAVAILABLE; never lost.
    fn submit_or_refused(pool: &PlannerPool) -> Option<oneshot::Receiver<Result<JobOutput, ServiceError>>> {
        let (tx, rx) = oneshot::channel();
        let now = Instant::now();
        match pool.submit(Job::new(input(1.0), now + Duration::from_secs(10), tx)) {
            Ok(()) => Some(rx),
            Err(ServiceError::Unavailable { .. }) => None,
            Err(e) => panic!("unexpected {e:?}"),
        }
    }
}
