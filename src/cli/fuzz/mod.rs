//! Fuzzing on a stable toolchain: `drama-fuzz` drives the [`targets`] (every decoder a client reaches) with
//! inputs made by structure-aware [`mutate`]ion of valid [`seeds`], deterministic from a seed. Each execution
//! runs under `catch_unwind` (a panic is a finding), a watchdog (an input running longer than `--hang-ms`
//! is a finding, and stops the run), and the counting allocator of [`alloc`] (an input that makes the code
//! hold more than `--alloc-limit-mib` at once is a finding). Inputs that get deeper than the one they were
//! made from (decoded, valid, used) join the corpus, so the run works its way past the decoders. Findings are
//! written to `--findings`, and `--replay FILE` runs one again. The same targets build as cargo-fuzz targets
//! (`fuzz/`) where a nightly toolchain exists.

pub mod alloc;
pub mod mutate;
pub mod seeds;
pub mod targets;

use std::{
    path::{Path, PathBuf},
    sync::{Arc, Mutex},
    time::{Duration, Instant},
};

use serde_json::json;

use self::{alloc::Counting, mutate::Rng, targets::Depth};

/// A fuzz target.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Target {
    /// `PlanRequest` protobuf → validation → camera decode, LiDAR raster, scoring.
    PlanProto,
    /// `PlanRequest` proto3 JSON → the same.
    PlanJson,
    /// `ScoreRequest` protobuf → validation → PDMS or EPDMS.
    ScoreProto,
    /// `ScoreBatchRequest` protobuf → validation → batch scoring.
    ScoreBatchProto,
    /// One camera image (JPEG, PNG, raw RGB8) → decode.
    Image,
    /// One LiDAR buffer → raster.
    Lidar,
    /// A NAVSIM case file → loader → scoring or PDM-Closed.
    NavsimCase,
}

impl Target {
    /// Every target.
    pub const ALL: [Target; 7] = [
        Target::PlanProto,
        Target::PlanJson,
        Target::ScoreProto,
        Target::ScoreBatchProto,
        Target::Image,
        Target::Lidar,
        Target::NavsimCase,
    ];

    /// The name on the command line and in the report.
    pub fn name(self) -> &'static str {
        match self {
            Target::PlanProto => "plan-proto",
            Target::PlanJson => "plan-json",
            Target::ScoreProto => "score-proto",
            Target::ScoreBatchProto => "score-batch-proto",
            Target::Image => "image",
            Target::Lidar => "lidar",
            Target::NavsimCase => "navsim-case",
        }
    }

    /// Runs the target on one input.
    pub fn run(self, data: &[u8]) -> Depth {
        match self {
            Target::PlanProto => targets::plan_proto(data),
            Target::PlanJson => targets::plan_json(data),
            Target::ScoreProto => targets::score_proto(data),
            Target::ScoreBatchProto => targets::score_batch_proto(data),
            Target::Image => targets::image(data),
            Target::Lidar => targets::lidar(data),
            Target::NavsimCase => targets::navsim_case(data),
        }
    }

    fn mutate(self, rng: &mut Rng, data: &mut Vec<u8>, other: &[u8], max_len: usize) {
        match self {
            // mostly by structure, sometimes byte-wise (which also reaches the decoders' own errors)
            Target::PlanProto | Target::ScoreProto | Target::ScoreBatchProto if !rng.one_in(5) => {
                mutate::protobuf(rng, data, other, max_len)
            }
            Target::PlanJson | Target::NavsimCase if !rng.one_in(5) => mutate::json(rng, data, other, max_len),
            _ => mutate::bytes(rng, data, other, max_len),
        }
    }
}

/// What a run does.
#[derive(Debug, Clone)]
pub struct FuzzConfig {
    /// The targets, each run `iterations` times.
    pub targets: Vec<Target>,
    /// Executions per target.
    pub iterations: usize,
    /// The seed of every random choice.
    pub seed: u64,
    /// Largest input made.
    pub max_len: usize,
    /// An execution longer than this is a hang.
    pub hang: Duration,
    /// Most bytes one execution may hold at once.
    pub alloc_limit: usize,
    /// Where findings are written.
    pub findings_dir: PathBuf,
    /// NAVSIM case files to seed from.
    pub seeds_dir: Option<PathBuf>,
}

/// The execution in progress, for the watchdog.
type Current = Arc<Mutex<Option<(Instant, Target, Vec<u8>)>>>;

fn save(dir: &Path, target: Target, kind: &str, n: usize, data: &[u8]) -> String {
    let _ = std::fs::create_dir_all(dir);
    let path = dir.join(format!("{}-{kind}-{n}.bin", target.name()));
    match std::fs::write(&path, data) {
        Ok(()) => path.display().to_string(),
        Err(e) => format!("(not written: {e})"),
    }
}

/// Stops the process when an execution runs past `hang`, after writing its input.
fn watchdog(current: Current, hang: Duration, dir: PathBuf) {
    std::thread::spawn(move || {
        loop {
            std::thread::sleep(Duration::from_millis(100).min(hang / 4));
            let guard = current.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
            if let Some((started, target, data)) = guard.as_ref()
                && started.elapsed() > hang
            {
                let file = save(&dir, *target, "hang", 0, data);
                eprintln!(
                    "{}",
                    json!({"finding": "hang", "target": target.name(), "after_ms": started.elapsed().as_millis() as u64, "input": file})
                );
                std::process::exit(3);
            }
        }
    });
}

fn panic_text(p: &(dyn std::any::Any + Send)) -> String {
    p.downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| p.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "a non-string panic".into())
}

/// Runs every target of `cfg` and reports what happened (and what it found) as JSON.
pub fn run(cfg: &FuzzConfig, alloc: Option<&Counting>) -> serde_json::Value {
    let current: Current = Arc::default();
    watchdog(current.clone(), cfg.hang, cfg.findings_dir.clone());
    let mut reports = Vec::new();
    let (mut total, mut findings_total) = (0usize, 0usize);
    for (k, &target) in cfg.targets.iter().enumerate() {
        let mut rng = Rng::new(cfg.seed.wrapping_add(k as u64 * 0x1000_0000));
        let mut corpus: Vec<(Vec<u8>, Depth)> = Vec::new();
        for s in seeds::seeds(target, cfg.seeds_dir.as_deref()) {
            let d = std::panic::catch_unwind(|| target.run(&s)).unwrap_or(Depth::Undecoded);
            corpus.push((s, d));
        }
        let seeds_used = corpus.iter().filter(|(_, d)| *d == Depth::Used).count();
        let mut depths = [0usize; 3];
        let (mut slowest, mut peak_alloc) = (Duration::ZERO, 0usize);
        let mut findings = Vec::new();
        let started = Instant::now();
        for i in 0..cfg.iterations {
            let parent = rng.below(corpus.len());
            let mut input = corpus[parent].0.clone();
            let other = corpus[rng.below(corpus.len())].0.clone();
            for _ in 0..1 + rng.below(4) {
                target.mutate(&mut rng, &mut input, &other, cfg.max_len);
            }
            *current.lock().unwrap_or_else(std::sync::PoisonError::into_inner) =
                Some((Instant::now(), target, input.clone()));
            let base = alloc.map_or(0, |a| {
                a.reset_peak();
                a.live()
            });
            let t0 = Instant::now();
            let result = std::panic::catch_unwind(|| target.run(&input));
            let took = t0.elapsed();
            let held = alloc.map_or(0, |a| a.peak().saturating_sub(base));
            *current.lock().unwrap_or_else(std::sync::PoisonError::into_inner) = None;
            slowest = slowest.max(took);
            peak_alloc = peak_alloc.max(held);
            match result {
                Ok(depth) => {
                    depths[depth as usize] += 1;
                    if depth > corpus[parent].1 || (depth == Depth::Used && rng.one_in(32)) {
                        if corpus.len() < 512 {
                            corpus.push((input.clone(), depth));
                        } else {
                            let j = rng.below(corpus.len());
                            corpus[j] = (input.clone(), depth);
                        }
                    }
                }
                Err(p) => {
                    let file = save(&cfg.findings_dir, target, "panic", i, &input);
                    findings
                        .push(json!({"finding": "panic", "iteration": i, "message": panic_text(&*p), "input": file}));
                }
            }
            if held > cfg.alloc_limit {
                let file = save(&cfg.findings_dir, target, "alloc", i, &input);
                findings.push(json!({"finding": "allocation", "iteration": i, "bytes": held, "input": file}));
            }
        }
        let secs = started.elapsed().as_secs_f64();
        total += cfg.iterations;
        findings_total += findings.len();
        reports.push(json!({
            "target": target.name(),
            "executions": cfg.iterations,
            "seconds": secs,
            "executions_per_s": cfg.iterations as f64 / secs.max(1e-9),
            "seeds": {"count": corpus.len().min(512), "used": seeds_used},
            "depth": {"undecoded": depths[0], "decoded": depths[1], "used": depths[2]},
            "corpus": corpus.len(),
            "slowest_ms": slowest.as_secs_f64() * 1e3,
            "peak_alloc_mib": alloc.map(|_| peak_alloc as f64 / (1 << 20) as f64),
            "findings": findings,
        }));
    }
    json!({"seed": cfg.seed, "executions": total, "findings": findings_total, "targets": reports})
}

/// Runs `target` on the input in `file` once (a finding, again).
pub fn replay(target: Target, file: &Path) -> anyhow::Result<Depth> {
    let data = std::fs::read(file).map_err(|e| anyhow::anyhow!("{}: {e}", file.display()))?;
    Ok(target.run(&data))
}
