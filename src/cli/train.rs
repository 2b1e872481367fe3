//! `drama train`: reads a data directory written by `drama synth --count` (sample files with cached
//! features and targets, and the request each was made from, whose scoring part gives the validation
//! PDMS), runs [`crate::train::Trainer`] with a progress line, and prints the run's summary.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, Result};
use serde_json::json;

use crate::api::{Limits, convert, json as pjson, pb};
use crate::model::ModelConfig;
use crate::planner::PlannerNeeds;
use crate::scene::context::ScoringScene;
use crate::train::data::{SAMPLE_SUFFIX, Sample, sample_files};
use crate::train::{StepReport, TrainConfig, Trainer};

/// Suffix of the request a sample was made from.
pub const REQUEST_SUFFIX: &str = ".request.json";

/// The request file beside a sample file (`x.sample.safetensors` → `x.request.json`).
pub fn request_of(sample: &Path) -> PathBuf {
    let name = sample.file_name().and_then(|n| n.to_str()).unwrap_or_default();
    sample.with_file_name(format!("{}{REQUEST_SUFFIX}", name.trim_end_matches(SAMPLE_SUFFIX)))
}

/// Reads a proto3-JSON `PlanRequest` and validates it as the service would.
pub fn read_request(path: &Path) -> Result<convert::ValidPlanRequest> {
    let body = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let req = pjson::parse::<pb::PlanRequest>(&body).map_err(|v| anyhow::anyhow!("{}: {v}", path.display()))?;
    let needs = PlannerNeeds { sensors: true, scoring: false, lidar_ground_plane: false };
    convert::plan_request(req, &Limits::default(), |n| Ok((n.to_string(), needs))).map_err(|v| {
        let list: Vec<String> = v.iter().map(ToString::to_string).collect();
        anyhow::anyhow!("{}: {}", path.display(), list.join("; "))
    })
}

/// The scoring part of a request file, if it has one.
pub fn scoring_of(path: &Path) -> Result<Option<ScoringScene>> {
    Ok(read_request(path)?.scoring)
}

/// The samples of `dir`, each with its scene when a request file lies beside it.
pub fn load_samples(dir: &Path) -> Result<Vec<Sample>> {
    sample_files(dir)?
        .into_iter()
        .map(|path| {
            let req = request_of(&path);
            let scoring = if req.is_file() { scoring_of(&req)?.map(Arc::new) } else { None };
            Ok(Sample { path, scoring })
        })
        .collect()
}

/// What `drama train` was asked.
#[derive(Debug, Clone)]
pub struct TrainArgs {
    /// The run directory.
    pub out: PathBuf,
    /// Continue the run in `out`.
    pub resume: bool,
    /// Training samples.
    pub data: PathBuf,
    /// Validation samples.
    pub val: Option<PathBuf>,
    /// A new run's configuration (ignored on resume, except `epochs`).
    pub config: TrainConfig,
    /// Initial weights of a new run.
    pub init: Option<PathBuf>,
    /// Print a progress line at all.
    pub progress: bool,
}

/// Runs `drama train` and returns its summary.
pub fn run(args: &TrainArgs) -> Result<serde_json::Value> {
    let train = load_samples(&args.data)?;
    let val = match &args.val {
        Some(d) => load_samples(d)?,
        None => Vec::new(),
    };
    let mut trainer = if args.resume {
        Trainer::resume(&args.out, Some(args.config.epochs))?
    } else {
        Trainer::create(args.config.clone(), &args.out, args.init.as_deref())?
    };
    if args.progress && trainer.config().freeze_trunks {
        eprintln!("frozen trunks: computing the fused features of {} training samples once", train.len());
    }
    let tty = std::io::stderr().is_terminal();
    let t0 = std::time::Instant::now();
    let show = |r: &StepReport| {
        if !args.progress {
            return;
        }
        let width = 30usize;
        let done = (r.step * width) / r.steps.max(1);
        let bar: String = "#".repeat(done) + &".".repeat(width - done);
        let line = format!(
            "epoch {}/{} [{bar}] {}/{} loss {:.4} {:.2} samples/s",
            r.epoch + 1,
            r.epochs,
            r.step,
            r.steps,
            r.loss,
            r.samples_per_s
        );
        if tty {
            eprint!("\r{line}");
            if r.step == r.steps {
                eprintln!();
            }
        } else if r.step == r.steps || r.step.is_multiple_of((r.steps / 10).max(1)) {
            eprintln!("{line}");
        }
    };
    trainer.run(&train, &val, show)?;
    let m = trainer.metrics();
    let last = m.last();
    Ok(json!({
        "run": args.out.display().to_string(),
        "variant": trainer.config().model.variant,
        "parameters": trainer.parameter_count(),
        "epochs": m.len(),
        "steps": last.map(|e| e.step),
        "train_samples": train.len(),
        "val_samples": val.len(),
        "last": last,
        "seconds": t0.elapsed().as_secs_f64(),
        "weights": args.out.join("model.safetensors").display().to_string(),
        "model_config": args.out.join("model-config.json").display().to_string(),
    }))
}

/// `cfg` with its feature state dropout rates replaced where `bev` / `status` are given (the recipe
/// knobs of `drama train --bev-dropout / --status-dropout`). Each rate lies in [0, 1); a configuration
/// without FSD (TransFuser, T+MF, T+MT) has no rates to set, which is an error rather than a silent
/// switch to another variant.
pub fn with_fsd_rates(mut cfg: ModelConfig, bev: Option<f32>, status: Option<f32>) -> Result<ModelConfig> {
    if bev.is_none() && status.is_none() {
        return Ok(cfg);
    }
    for (name, p) in [("--bev-dropout", bev), ("--status-dropout", status)] {
        if let Some(p) = p {
            anyhow::ensure!((0.0..1.0).contains(&p), "{name} must lie in [0, 1), got {p}");
        }
    }
    let Some(fsd) = cfg.fsd.as_mut() else {
        anyhow::bail!(
            "--bev-dropout / --status-dropout: the {} configuration has no feature state dropout (its `fsd` is null)",
            cfg.variant
        );
    };
    fsd.bev_dropout = bev.unwrap_or(fsd.bev_dropout);
    fsd.status_dropout = status.unwrap_or(fsd.status_dropout);
    Ok(cfg)
}

/// The model configuration of a variant, or of a JSON file (as `drama model info` prints under `config`,
/// or a run's `model-config.json`).
pub fn model_config(variant: &str, file: Option<&Path>) -> Result<ModelConfig> {
    match file {
        Some(p) => {
            let text = std::fs::read(p).with_context(|| format!("reading {}", p.display()))?;
            let v: serde_json::Value =
                serde_json::from_slice(&text).with_context(|| format!("parsing {}", p.display()))?;
            let v = v.get("config").cloned().unwrap_or(v);
            let cfg: ModelConfig =
                serde_json::from_value(v).with_context(|| format!("{} is not a model config", p.display()))?;
            cfg.validate()?;
            Ok(cfg)
        }
        None => Ok(ModelConfig::variant(variant)?),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fsd_rates_replace_the_configs_and_are_checked() {
        let drama = ModelConfig::variant("drama").unwrap();
        let same = with_fsd_rates(drama.clone(), None, None).unwrap();
        assert_eq!(same, drama);
        let cfg = with_fsd_rates(drama.clone(), None, Some(0.0)).unwrap();
        let fsd = cfg.fsd.unwrap();
        assert_eq!((fsd.bev_dropout, fsd.status_dropout), (drama.fsd.as_ref().unwrap().bev_dropout, 0.0));
        let cfg = with_fsd_rates(drama.clone(), Some(0.25), None).unwrap();
        assert_eq!(cfg.fsd.unwrap().bev_dropout, 0.25);
        let err = with_fsd_rates(drama, Some(1.0), None).unwrap_err().to_string();
        assert!(err.contains("--bev-dropout"), "{err}");
        let err = with_fsd_rates(ModelConfig::variant("transfuser").unwrap(), None, Some(0.0)).unwrap_err();
        assert!(err.to_string().contains("no feature state dropout"), "{err}");
    }
}
