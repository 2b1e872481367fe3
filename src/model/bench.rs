//! Forward-pass benchmark (`drama bench model`) and the analytic FLOP count it reports
//! against: convolution and matmul multiply-accumulates only (BN, activations, pooling,
//! resizes and softmax are memory-bound extras of a few percent), FLOPs = 2 × MACs.

use std::time::Instant;

use anyhow::Result;
use candle_core::{Device, Tensor};
use serde_json::json;

use crate::model::BatchNormMode;
use crate::model::config::{DecoderKind, FusionKind, MambaConfig, ModelConfig};
use crate::model::mamba2::Mamba2Dims;
use crate::model::weights::{self, Prng};

fn avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

fn resnet_macs(cfg: &ModelConfig, cin: usize, h: usize, w: usize) -> f64 {
    let mut m = (h / 2 * w / 2 * cfg.stem_channels * cin * 49) as f64;
    let mut c_prev = cfg.stem_channels;
    for s in 0..4 {
        let (hs, ws) = (h / (4 << s), w / (4 << s));
        let c = cfg.resnet_channels[s];
        let px = (hs * ws) as f64;
        for i in 0..cfg.resnet_layers[s] {
            let ci = if i == 0 { c_prev } else { c };
            m += px * (c * ci * 9 + c * c * 9) as f64;
            if i == 0 && (ci != c || s > 0) {
                m += px * (c * ci) as f64;
            }
        }
        c_prev = c;
    }
    m
}

fn mamba_macs(d_model: usize, mc: &MambaConfig, t: usize) -> f64 {
    let d = Mamba2Dims::new(d_model, mc);
    let q = mc.chunk_size.min(t);
    let c = t.div_ceil(q);
    let proj = (t * d_model * d.in_proj_dim() + t * d.d_inner * d_model) as f64;
    let conv = (t * d.conv_dim * d.d_conv) as f64;
    let (h, p, n, g) = (d.nheads, d.headdim, d.d_state, d.ngroups);
    let ssd = (c * (g * q * q * n + h * q * q * p + 2 * h * q * p * n)) as f64;
    proj + conv + ssd
}

/// Multiply-accumulates per sample, by part.
pub fn macs_breakdown(cfg: &ModelConfig) -> Vec<(&'static str, f64)> {
    let mut parts = Vec::new();
    parts.push(("image_resnet", resnet_macs(cfg, 3, cfg.camera_height, cfg.camera_width)));
    parts.push(("lidar_resnet", resnet_macs(cfg, cfg.lidar_channels, cfg.lidar_height, cfg.lidar_width)));
    if let Some(msc) = &cfg.msc {
        let c = cfg.resnet_channels[0];
        let per_px = (c * msc.kernels.iter().map(|k| k * k).sum::<usize>() + 2 * c * msc.mlp_hidden) as f64;
        let px = (cfg.camera_height / 4 * cfg.camera_width / 4 + cfg.lidar_height / 4 * cfg.lidar_width / 4) as f64;
        parts.push(("msc", per_px * px));
    }
    let t = cfg.n_fusion_tokens();
    let tl = cfg.lidar_anchors.0 * cfg.lidar_anchors.1;
    let mut fusion = 0.0;
    let mut chan = 0.0;
    for &c in &cfg.resnet_channels {
        chan += (2 * tl * c * c) as f64;
        fusion += match cfg.fusion {
            FusionKind::Gpt => {
                cfg.gpt_n_layer as f64 * ((4 * t * c * c + 2 * t * t * c + 2 * t * c * cfg.gpt_block_exp * c) as f64)
            }
            FusionKind::Mamba => mamba_macs(c, &cfg.fusion_mamba, t),
        };
    }
    parts.push(("fusion", fusion));
    parts.push(("channel_convs", chan));
    let ch = cfg.bev_features_channels;
    let (h8, w8) = (cfg.lidar_height / 32, cfg.lidar_width / 32);
    let (h4, w4) = (cfg.lidar_height / cfg.bev_down_sample_factor, cfg.lidar_width / cfg.bev_down_sample_factor);
    let up = cfg.bev_upsample_factor;
    parts.push((
        "fpn",
        (h8 * w8 * cfg.resnet_channels[3] * ch + h8 * up * w8 * up * ch * ch * 9 + h4 * w4 * ch * ch * 9) as f64,
    ));
    parts.push(("bev_head", (h4 * w4 * ch * ch * 9 + h4 * w4 * ch * cfg.num_bev_classes) as f64));
    let d = cfg.tf_d_model;
    let q = cfg.n_queries();
    let tk = cfg.n_bev_tokens() + 1;
    let mut dec = (h8 * w8 * cfg.resnet_channels[3] * d + cfg.status_dim * d) as f64;
    for _ in 0..cfg.tf_num_layers {
        dec += match cfg.decoder {
            DecoderKind::Transformer => (4 * q * d * d + 2 * q * q * d) as f64,
            DecoderKind::MambaTransformer => mamba_macs(d, &cfg.decoder_mamba, q),
        };
        dec += (2 * q * d * d + 2 * tk * d * d + 2 * q * tk * d + 2 * q * d * cfg.tf_d_ffn) as f64;
    }
    parts.push(("decoder", dec));
    let f = cfg.tf_d_ffn;
    let nb = cfg.num_bounding_boxes;
    parts.push(("heads", (d * f + f * cfg.num_poses * 3 + nb * (d * f + f * 5 + d)) as f64));
    parts
}

/// Forward FLOPs per sample (2 × MACs).
pub fn flops_per_sample(cfg: &ModelConfig) -> f64 {
    2.0 * macs_breakdown(cfg).iter().map(|(_, m)| m).sum::<f64>()
}

fn random_inputs(cfg: &ModelConfig, b: usize, seed: u64, dev: &Device) -> Result<(Tensor, Tensor, Tensor)> {
    let mut rng = Prng::new(seed);
    let mut u = |n: usize| -> Vec<f32> { (0..n).map(|_| rng.uniform() as f32).collect() };
    let cam = Tensor::from_vec(
        u(b * 3 * cfg.camera_height * cfg.camera_width),
        (b, 3, cfg.camera_height, cfg.camera_width),
        dev,
    )?;
    let lid = Tensor::from_vec(
        u(b * cfg.lidar_channels * cfg.lidar_height * cfg.lidar_width),
        (b, cfg.lidar_channels, cfg.lidar_height, cfg.lidar_width),
        dev,
    )?;
    let st = Tensor::from_vec(u(b * cfg.status_dim), (b, cfg.status_dim), dev)?;
    Ok((cam, lid, st))
}

/// Runs each variant at each batch size: one warm-up, then `iterations` timed forwards (eval,
/// BN folded, seeded init). Reports ms per sample (median and mean), achieved GFLOP/s from
/// [`flops_per_sample`], and a per-part time breakdown of one extra forward.
pub fn run(variants: &[String], batch_sizes: &[usize], iterations: usize) -> Result<serde_json::Value> {
    let dev = Device::Cpu;
    let iterations = iterations.max(1);
    let mut results = Vec::new();
    for v in variants {
        let cfg = ModelConfig::variant(v)?;
        let t = weights::init(&cfg, 0)?;
        let model = weights::model_from_tensors(&cfg, &t, BatchNormMode::Folded, &dev)?;
        drop(t);
        let flops = flops_per_sample(&cfg);
        for &b in batch_sizes {
            let (cam, lid, st) = random_inputs(&cfg, b, 1, &dev)?;
            model.forward(&cam, &lid, &st)?; // warm-up
            let mut ms = Vec::with_capacity(iterations);
            for _ in 0..iterations {
                let t0 = Instant::now();
                let out = model.forward(&cam, &lid, &st)?;
                let _ = out.trajectory.sum_all()?.to_scalar::<f32>()?;
                ms.push(t0.elapsed().as_secs_f64() * 1e3);
            }
            let (_, parts) = model.forward_timed(&cam, &lid, &st)?;
            let mut sorted = ms.clone();
            sorted.sort_by(|a, b| a.partial_cmp(b).unwrap());
            let median = sorted[sorted.len() / 2];
            let mean = ms.iter().sum::<f64>() / ms.len() as f64;
            let per_sample = median / b as f64;
            results.push(json!({
                "variant": v,
                "batch": b,
                "iterations": iterations,
                "ms_per_batch_median": median,
                "ms_per_batch_mean": mean,
                "ms_per_sample": per_sample,
                "gflop_per_sample": flops / 1e9,
                "gflop_per_s": flops * b as f64 / (median / 1e3) / 1e9,
                "breakdown_ms_per_batch": parts.iter().map(|(n, t)| json!({"part": n, "ms": t})).collect::<Vec<_>>(),
            }));
        }
    }
    Ok(json!({
        "threads": rayon::current_num_threads(),
        "avx512f": avx512(),
        "precision": "f32",
        "batchnorm": "folded",
        "results": results,
    }))
}
