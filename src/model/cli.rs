//! The functions behind `drama model info|init|run`.

use std::collections::HashMap;
use std::path::Path;

use anyhow::{Context, Result, bail};
use candle_core::{DType, Device, Tensor};
use serde_json::json;

use crate::model::weights;
use crate::model::{BatchNormMode, ConvBackend, ModelConfig, Precision};

/// Seed used by `run` when no weights file is given (documented, so outputs are reproducible).
pub const DEFAULT_SEED: u64 = 0;

/// `drama model info --variant NAME`: variant, exact parameter count, forward FLOPs per sample
/// and the full config.
pub fn info(variant: &str) -> Result<serde_json::Value> {
    let cfg = ModelConfig::variant(variant)?;
    let params = weights::parameter_count(&cfg)?;
    let specs = weights::tensor_specs(&cfg)?;
    Ok(json!({
        "variant": variant,
        "parameters": params,
        "tensors": specs.len(),
        "gflops_per_sample": crate::model::bench::flops_per_sample(&cfg) / 1e9,
        "msc_is_reconstruction": cfg.msc.is_some(),
        "config": serde_json::to_value(&cfg)?,
    }))
}

/// `drama model init --variant NAME --seed S --out FILE`: writes the seeded initialisation
/// (official key names, no prefix) to a safetensors file.
pub fn init(variant: &str, seed: u64, out_path: &Path) -> Result<serde_json::Value> {
    init_with_config(&ModelConfig::variant(variant)?, seed, out_path)
}

/// [`init`] for an explicit configuration.
pub fn init_with_config(cfg: &ModelConfig, seed: u64, out_path: &Path) -> Result<serde_json::Value> {
    let variant = cfg.variant.as_str();
    let t = weights::init(cfg, seed)?;
    weights::save(&t, out_path)?;
    Ok(json!({
        "variant": variant,
        "seed": seed,
        "parameters": weights::parameter_count(cfg)?,
        "tensors": t.len(),
        "path": out_path.display().to_string(),
        "sha256": weights::file_sha256(out_path)?,
    }))
}

/// `drama model run --variant NAME [--weights FILE] --input IN --output OUT [--precision P]
/// [--conv-backend B]`: reads `camera_feature` `[B,3,256,1024]`, `lidar_feature` `[B,1,256,256]`,
/// `status_feature` `[B,8]` from a safetensors file, runs the network (BN folded, trunks as
/// asked) and writes `trajectory`, `agent_states`, `agent_labels`, `bev_semantic_map`. Without
/// weights the seeded initialisation with [`DEFAULT_SEED`] is used.
pub fn run_with_config(
    cfg: &ModelConfig,
    weights_path: Option<&Path>,
    input: &Path,
    output: &Path,
    conv_backend: ConvBackend,
    precision: Precision,
) -> Result<serde_json::Value> {
    let variant = cfg.variant.as_str();
    let cfg = cfg.clone();
    let dev = Device::Cpu;
    let (model, source, sha) = match weights_path {
        Some(p) => {
            let l = weights::load(&cfg, p, &dev)?;
            (l.model, l.source, Some(l.sha256))
        }
        None => {
            let t = weights::init(&cfg, DEFAULT_SEED)?;
            (
                weights::model_from_tensors(&cfg, &t, BatchNormMode::Folded, &dev)?,
                format!("init(seed={DEFAULT_SEED})"),
                None,
            )
        }
    };
    let model = model.with_conv_backend(conv_backend, precision)?;
    let runtime = model.trunk_runtime();
    let inputs = candle_core::safetensors::load(input, &dev)
        .with_context(|| format!("reading input tensors from {}", input.display()))?;
    let get = |name: &str| -> Result<Tensor> {
        match inputs.get(name) {
            Some(t) => Ok(t.to_dtype(DType::F32)?),
            None => bail!("input file {} lacks tensor {name:?}", input.display()),
        }
    };
    let camera = get("camera_feature")?;
    let lidar = get("lidar_feature")?;
    let status = get("status_feature")?;
    let t0 = std::time::Instant::now();
    let out = model.forward(&camera, &lidar, &status)?;
    let ms = t0.elapsed().as_secs_f64() * 1e3;
    let mut m: HashMap<String, Tensor> = HashMap::new();
    m.insert("trajectory".into(), out.trajectory.clone());
    m.insert("agent_states".into(), out.agent_states.clone());
    m.insert("agent_labels".into(), out.agent_labels.clone());
    m.insert("bev_semantic_map".into(), out.bev_semantic_map.clone());
    weights::save(&m, output)?;
    Ok(json!({
        "variant": variant,
        "weights": source,
        "weights_sha256": sha,
        "batch": camera.dim(0)?,
        "forward_ms": ms,
        "trunks": runtime,
        "output": output.display().to_string(),
        "shapes": {
            "trajectory": out.trajectory.dims(),
            "agent_states": out.agent_states.dims(),
            "agent_labels": out.agent_labels.dims(),
            "bev_semantic_map": out.bev_semantic_map.dims(),
        }
    }))
}
