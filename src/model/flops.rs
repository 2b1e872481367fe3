//! The analytic FLOP count of a forward pass: convolution and matmul multiply-accumulates only (BN,
//! activations, pooling, resizes and softmax are memory-bound extras of a few percent), FLOPs = 2 × MACs.

use super::config::{DecoderKind, FusionKind, MambaConfig, ModelConfig};
use super::mamba2::Mamba2Dims;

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

/// Forward FLOPs per sample of the two ResNet34 trunks alone (what the peers in `benches/` run).
pub fn trunk_flops_per_sample(cfg: &ModelConfig) -> f64 {
    2.0 * (resnet_macs(cfg, 3, cfg.camera_height, cfg.camera_width)
        + resnet_macs(cfg, cfg.lidar_channels, cfg.lidar_height, cfg.lidar_width))
}
