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
        "gflops_per_sample": crate::model::flops::flops_per_sample(&cfg) / 1e9,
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
    let (model, source, sha) = inference_model(cfg, weights_path, conv_backend, precision)?;
    let runtime = model.trunk_runtime();
    let (camera, lidar, status) = read_inputs(input)?;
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

/// The network in inference mode (BatchNorm folded from its running statistics, no dropout, no FSD)
/// with the given weights, or the seeded initialisation with [`DEFAULT_SEED`]; also returns where the
/// weights came from and their file's SHA-256.
fn inference_model(
    cfg: &ModelConfig,
    weights_path: Option<&Path>,
    conv_backend: ConvBackend,
    precision: Precision,
) -> Result<(crate::model::DramaModel, String, Option<String>)> {
    let dev = Device::Cpu;
    let (model, source, sha) = match weights_path {
        Some(p) => {
            let l = weights::load(cfg, p, &dev)?;
            (l.model, l.source, Some(l.sha256))
        }
        None => {
            let t = weights::init(cfg, DEFAULT_SEED)?;
            (
                weights::model_from_tensors(cfg, &t, BatchNormMode::Folded, &dev)?,
                format!("init(seed={DEFAULT_SEED})"),
                None,
            )
        }
    };
    Ok((model.with_conv_backend(conv_backend, precision)?, source, sha))
}

/// Reads the three NAVSIM-named input tensors (`camera_feature`, `lidar_feature`, `status_feature`).
fn read_inputs(input: &Path) -> Result<(Tensor, Tensor, Tensor)> {
    let inputs = crate::train::targets::read_safetensors(input)
        .with_context(|| format!("reading input tensors from {}", input.display()))?;
    let get = |name: &str| -> Result<Tensor> {
        match inputs.get(name) {
            Some(t) => Ok(t.to_dtype(DType::F32)?),
            None => bail!("input file {} lacks tensor {name:?}", input.display()),
        }
    };
    Ok((get("camera_feature")?, get("lidar_feature")?, get("status_feature")?))
}

/// `drama model loss --variant NAME [--weights FILE] --input IN --targets T`: the network in inference
/// mode on the inputs, then TransFuser's loss against the targets (`trajectory` `[B,8,3]`,
/// `agent_states` `[B,30,5]`, `agent_labels` `[B,30]` bool, `bev_semantic_map` `[B,128,256]` int64).
/// Prints each term unweighted and the weighted `total`.
pub fn loss_with_config(
    cfg: &ModelConfig,
    weights_path: Option<&Path>,
    input: &Path,
    targets: &Path,
    conv_backend: ConvBackend,
) -> Result<serde_json::Value> {
    let (model, source, sha) = inference_model(cfg, weights_path, conv_backend, Precision::Fp32)?;
    let (camera, lidar, status) = read_inputs(input)?;
    let t = crate::train::Targets::load(targets, &Device::Cpu)?;
    let out = model.forward(&camera, &lidar, &status)?;
    let w = crate::train::LossWeights::default();
    let terms =
        crate::train::transfuser_loss(&out, &t, &w).with_context(|| format!("targets {}", targets.display()))?;
    let [trajectory, agent_class, agent_box, bev_semantic, total] = terms.values()?;
    Ok(json!({
        "variant": cfg.variant,
        "weights": source,
        "weights_sha256": sha,
        "batch": camera.dim(0)?,
        "trajectory": trajectory,
        "agent_class": agent_class,
        "agent_box": agent_box,
        "bev_semantic": bev_semantic,
        "total": total,
        "weights_of_terms": w,
    }))
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

    use candle_core::Device;

    use super::*;

    #[test]
    fn cli_init_and_run_small() {
        let cfg = ModelConfig::small("drama").unwrap();
        let dir = std::env::temp_dir().join(format!("drama-model-cli-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let w = dir.join("w.safetensors");
        let j = init_with_config(&cfg, 7, &w).unwrap();
        assert_eq!(j["parameters"], weights::parameter_count(&cfg).unwrap());
        let (c, l, s) = crate::cli::bench::model::random_inputs(&cfg, 2, 3, &Device::Cpu).unwrap();
        let mut m = HashMap::new();
        m.insert("camera_feature".to_string(), c.clone());
        m.insert("lidar_feature".to_string(), l.clone());
        m.insert("status_feature".to_string(), s.clone());
        let inp = dir.join("in.safetensors");
        weights::save(&m, &inp).unwrap();
        let out = dir.join("out.safetensors");
        let r =
            run_with_config(&cfg, Some(&w), &inp, &out, crate::model::ConvBackend::Nhwc, crate::model::Precision::Fp32)
                .unwrap();
        assert_eq!(r["batch"], 2);
        let o = candle_core::safetensors::load(&out, &Device::Cpu).unwrap();
        assert_eq!(o["trajectory"].dims(), &[2, 8, 3]);
        assert_eq!(o["agent_states"].dims(), &[2, 30, 5]);
        assert_eq!(o["agent_labels"].dims(), &[2, 30]);
        assert_eq!(o["bev_semantic_map"].dims(), &[2, 7, 32, 64]);
        // Same as running the model on the seed-7 init directly, with the same trunks.
        let t = weights::init(&cfg, 7).unwrap();
        let d = weights::model_from_tensors(&cfg, &t, BatchNormMode::Folded, &Device::Cpu)
            .unwrap()
            .with_conv_backend(crate::model::ConvBackend::Nhwc, crate::model::Precision::Fp32)
            .unwrap()
            .forward(&c, &l, &s)
            .unwrap();
        assert_eq!(crate::model::layers::max_abs_diff(&d.trajectory, &o["trajectory"]).unwrap(), 0.0);
        // Missing input tensor: clear error.
        m.remove("status_feature");
        weights::save(&m, &inp).unwrap();
        let e =
            run_with_config(&cfg, None, &inp, &out, crate::model::ConvBackend::Candle, crate::model::Precision::Fp32)
                .unwrap_err()
                .to_string();
        assert!(e.contains("status_feature"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn cli_loss_small() {
        let cfg = ModelConfig::small("drama").unwrap();
        let dir = std::env::temp_dir().join(format!("drama-model-loss-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let (c, l, s) = crate::cli::bench::model::random_inputs(&cfg, 2, 4, &Device::Cpu).unwrap();
        let inp = dir.join("in.safetensors");
        let m: HashMap<String, Tensor> =
            [("camera_feature", c.clone()), ("lidar_feature", l.clone()), ("status_feature", s.clone())]
                .into_iter()
                .map(|(k, v)| (k.to_string(), v))
                .collect();
        weights::save(&m, &inp).unwrap();
        let (h, w) = cfg.bev_semantic_size();
        let dev = Device::Cpu;
        let classes: Vec<u32> = (0..2 * h * w).map(|i| (i % 7) as u32).collect();
        let mut labels = vec![0f32; 60];
        labels[..3].fill(1.0);
        let t = crate::train::Targets {
            trajectory: Tensor::ones((2, 8, 3), DType::F32, &dev).unwrap(),
            agent_states: Tensor::ones((2, 30, 5), DType::F32, &dev).unwrap(),
            agent_labels: Tensor::from_vec(labels, (2, 30), &dev).unwrap(),
            bev_semantic_map: Tensor::from_vec(classes, (2, h, w), &dev).unwrap(),
        };
        let tp = dir.join("t.safetensors");
        t.save(&tp).unwrap();
        let j = loss_with_config(&cfg, None, &inp, &tp, ConvBackend::Candle).unwrap();
        // The same as the loss of the eval-mode network built directly (unfolded BatchNorm).
        let raw = weights::init(&cfg, DEFAULT_SEED).unwrap();
        let net = weights::model_from_tensors(&cfg, &raw, BatchNormMode::Unfolded, &dev).unwrap();
        let out = net.forward_t(&c, &l, &s, false).unwrap();
        let v =
            crate::train::transfuser_loss(&out, &t, &crate::train::LossWeights::default()).unwrap().values().unwrap();
        for (k, want) in ["trajectory", "agent_class", "agent_box", "bev_semantic", "total"].iter().zip(v) {
            let got = j[*k].as_f64().unwrap();
            assert!((got - want).abs() <= 1e-4 * want.abs().max(1.0), "{k}: {got} vs {want}");
        }
        // A targets file for another map size is refused, naming the tensor.
        let t2 =
            crate::train::Targets { bev_semantic_map: Tensor::zeros((2, h, w + 1), DType::U32, &dev).unwrap(), ..t };
        t2.save(&tp).unwrap();
        let e = format!("{:#}", loss_with_config(&cfg, None, &inp, &tp, ConvBackend::Candle).unwrap_err());
        assert!(e.contains("bev_semantic_map"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
