//! The DRAMA network (Mamba fusion + Mamba-Transformer decoder + feature state dropout, the
//! released official code at `Chengran-Yuan/DRAMA@70d7d94`), NAVSIM's TransFuser and the
//! paper's ablations, in candle, from one code base and one [`ModelConfig`].
//!
//! * Variants by name: `transfuser`, `t-msc`, `t-mf`, `t-fsd`, `t-mt`, `drama`, `drama-msc`
//!   ([`ModelConfig::variant`]). Parameter counts are exact ([`weights::parameter_count`]).
//! * Tensor names are the official PyTorch `state_dict` keys of `TransfuserModel` (timm ResNet
//!   names, the GPT's key/query/value/proj, torch MHA's packed `in_proj_weight`, mamba_ssm's
//!   Mamba2 names), so official checkpoints load without a renaming table ([`weights::load`]).
//! * The multi-scale convolution (MSC) is **a reconstruction**: it is not in the released code;
//!   see [`msc`] for the form and how its size was fitted to the paper's Table 3.
//! * Inputs are NAVSIM's features: `camera` `[B, 3, 256, 1024]` RGB in [0, 1] (no mean/std
//!   normalisation, as NAVSIM feeds it), `lidar` `[B, 1, 256, 256]`, `status` `[B, 8]`
//!   (driving command one-hot 4, velocity 2, acceleration 2).

pub mod bench;
pub mod cli;
pub mod config;
pub mod decoder;
pub mod fusion;
pub mod heads;
pub mod layers;
pub mod mamba2;
pub mod msc;
pub mod resnet;
pub mod weights;

use std::time::Instant;

use candle_core::{Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

pub use config::{DecoderKind, FsdConfig, FusionKind, MambaConfig, ModelConfig, MscConfig};
pub use layers::BatchNormMode;
pub use weights::{LoadedModel, parameter_count};

use decoder::Decoder;
use fusion::{Fpn, FusionStage};
use heads::{AgentHead, BevSemanticHead, TrajectoryHead};
use layers::{Conv2d, Linear};
use msc::Msc;
use resnet::ResNet;

/// The network's outputs (NAVSIM's names).
#[derive(Clone, Debug)]
pub struct ModelOutput {
    /// `[B, 8, 3]`: x, y, heading (heading = π·tanh).
    pub trajectory: Tensor,
    /// `[B, 30, 5]`: x, y (32·tanh), heading (π·tanh), length, width.
    pub agent_states: Tensor,
    /// `[B, 30]`: box logits.
    pub agent_labels: Tensor,
    /// `[B, 7, 128, 256]`: BEV semantic logits.
    pub bev_semantic_map: Tensor,
}

/// The full network. Immutable after construction and `Send + Sync`: share one behind an `Arc`
/// across worker threads.
#[derive(Clone, Debug)]
pub struct DramaModel {
    cfg: ModelConfig,
    image_encoder: ResNet,
    lidar_encoder: ResNet,
    image_msc: Option<Msc>,
    lidar_msc: Option<Msc>,
    fusion: Vec<FusionStage>,
    fpn: Fpn,
    bev_downscale: Conv2d,
    status_encoding: Linear,
    keyval_embedding: Tensor,
    query_embedding: Tensor,
    decoder: Decoder,
    trajectory_head: TrajectoryHead,
    agent_head: AgentHead,
    bev_semantic_head: BevSemanticHead,
    bn_mode: BatchNormMode,
}

impl DramaModel {
    /// Builds the network from `vb` with BatchNorm kept as separate layers (exact PyTorch
    /// semantics; usable for training and eval). Tensor names are the official state_dict keys
    /// without the `agent._transfuser_model.` prefix.
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> Result<Self> {
        Self::new_with_bn(cfg, vb, BatchNormMode::Unfolded)
    }

    /// Builds the network with the given BatchNorm handling ([`BatchNormMode::Folded`] folds
    /// BN into the convolutions: inference only, faster).
    pub fn new_with_bn(cfg: &ModelConfig, vb: VarBuilder, bn_mode: BatchNormMode) -> Result<Self> {
        cfg.validate().map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        let vbb = vb.pp("_backbone");
        let ch = cfg.resnet_channels;
        let image_encoder = ResNet::new(3, cfg.stem_channels, cfg.resnet_layers, ch, vbb.pp("image_encoder"), bn_mode)?;
        let lidar_encoder = ResNet::new(
            cfg.lidar_channels,
            cfg.stem_channels,
            cfg.resnet_layers,
            ch,
            vbb.pp("lidar_encoder"),
            bn_mode,
        )?;
        let (image_msc, lidar_msc) = match &cfg.msc {
            Some(m) => (Some(Msc::new(ch[0], m, vbb.pp("image_msc"))?), Some(Msc::new(ch[0], m, vbb.pp("lidar_msc"))?)),
            None => (None, None),
        };
        let fusion = (0..4).map(|i| FusionStage::new(i, ch[i], ch[i], cfg, &vbb)).collect::<Result<Vec<_>>>()?;
        let fpn = Fpn::new(cfg, &vbb)?;
        let d = cfg.tf_d_model;
        let bev_downscale = Conv2d::new(ch[3], d, 1, 1, 0, true, vb.pp("_bev_downscale"))?;
        let status_encoding = Linear::new(cfg.status_dim, d, true, vb.pp("_status_encoding"))?;
        let randn = Init::Randn { mean: 0.0, stdev: 1.0 };
        let keyval_embedding = vb.get_with_hints((cfg.n_bev_tokens() + 1, d), "_keyval_embedding.weight", randn)?;
        let query_embedding = vb.get_with_hints((cfg.n_queries(), d), "_query_embedding.weight", randn)?;
        let decoder = Decoder::new(cfg, vb.pp("_tf_decoder"))?;
        Ok(Self {
            cfg: cfg.clone(),
            image_encoder,
            lidar_encoder,
            image_msc,
            lidar_msc,
            fusion,
            fpn,
            bev_downscale,
            status_encoding,
            keyval_embedding,
            query_embedding,
            decoder,
            trajectory_head: TrajectoryHead::new(cfg, vb.pp("_trajectory_head"))?,
            agent_head: AgentHead::new(cfg, vb.pp("_agent_head"))?,
            bev_semantic_head: BevSemanticHead::new(cfg, vb.pp("_bev_semantic_head"))?,
            bn_mode,
        })
    }

    /// The configuration the model was built with.
    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    /// How BatchNorm was realised.
    pub fn bn_mode(&self) -> BatchNormMode {
        self.bn_mode
    }

    /// Inference (eval mode: no dropout, no FSD, BN running statistics).
    pub fn forward(&self, camera: &Tensor, lidar: &Tensor, status: &Tensor) -> Result<ModelOutput> {
        self.forward_impl(camera, lidar, status, false, None)
    }

    /// Forward in training (`train = true`: dropout, FSD masks, BN batch statistics) or eval
    /// mode.
    pub fn forward_t(&self, camera: &Tensor, lidar: &Tensor, status: &Tensor, train: bool) -> Result<ModelOutput> {
        self.forward_impl(camera, lidar, status, train, None)
    }

    /// Eval-mode forward that also returns wall-clock milliseconds per part (image trunk, LiDAR
    /// trunk, fusion, FPN, decoder, heads), to see where the time goes.
    pub fn forward_timed(
        &self,
        camera: &Tensor,
        lidar: &Tensor,
        status: &Tensor,
    ) -> Result<(ModelOutput, Vec<(&'static str, f64)>)> {
        let mut t = Vec::new();
        let out = self.forward_impl(camera, lidar, status, false, Some(&mut t))?;
        Ok((out, t))
    }

    fn check_inputs(&self, camera: &Tensor, lidar: &Tensor, status: &Tensor) -> Result<()> {
        let c = &self.cfg;
        let (b, ci, hi, wi) = camera.dims4()?;
        let (bl, cl, hl, wl) = lidar.dims4()?;
        let (bs, sd) = status.dims2()?;
        if (ci, hi, wi) != (3, c.camera_height, c.camera_width) {
            candle_core::bail!(
                "camera_feature must be [B, 3, {}, {}], got {:?}",
                c.camera_height,
                c.camera_width,
                camera.dims()
            )
        }
        if (cl, hl, wl) != (c.lidar_channels, c.lidar_height, c.lidar_width) {
            candle_core::bail!(
                "lidar_feature must be [B, {}, {}, {}], got {:?}",
                c.lidar_channels,
                c.lidar_height,
                c.lidar_width,
                lidar.dims()
            )
        }
        if sd != c.status_dim {
            candle_core::bail!("status_feature must be [B, {}], got {:?}", c.status_dim, status.dims())
        }
        if bl != b || bs != b {
            candle_core::bail!("batch sizes differ: camera {b}, lidar {bl}, status {bs}")
        }
        Ok(())
    }

    fn forward_impl(
        &self,
        camera: &Tensor,
        lidar: &Tensor,
        status: &Tensor,
        train: bool,
        mut timings: Option<&mut Vec<(&'static str, f64)>>,
    ) -> Result<ModelOutput> {
        self.check_inputs(camera, lidar, status)?;
        let mut clock = Instant::now();
        let mut lap = |name: &'static str, timings: &mut Option<&mut Vec<(&'static str, f64)>>| {
            if let Some(t) = timings.as_deref_mut() {
                let now = Instant::now();
                let ms = now.duration_since(clock).as_secs_f64() * 1e3;
                if let Some(e) = t.iter_mut().find(|(n, _)| *n == name) {
                    e.1 += ms;
                } else {
                    t.push((name, ms));
                }
                clock = now;
            }
        };
        let b = camera.dim(0)?;
        let mut img = self.image_encoder.stem(camera, train)?;
        lap("image_trunk", &mut timings);
        let mut lid = self.lidar_encoder.stem(lidar, train)?;
        lap("lidar_trunk", &mut timings);
        for i in 0..4 {
            img = self.image_encoder.stage(i, &img, train)?;
            // The (reconstructed) MSC sits after layer1, before the first fusion.
            if i == 0
                && let Some(m) = &self.image_msc
            {
                img = m.forward(&img)?;
            }
            lap("image_trunk", &mut timings);
            lid = self.lidar_encoder.stage(i, &lid, train)?;
            if i == 0
                && let Some(m) = &self.lidar_msc
            {
                lid = m.forward(&lid)?;
            }
            lap("lidar_trunk", &mut timings);
            (img, lid) = self.fusion[i].forward_t(&img, &lid, train)?;
            lap("fusion", &mut timings);
        }
        // The fused feature is the LiDAR map (transformer_decoder_join).
        let bev_up = self.fpn.forward(&lid)?;
        lap("fpn", &mut timings);
        let d = self.cfg.tf_d_model;
        let bev = self.bev_downscale.forward(&lid)?.flatten_from(2)?.transpose(1, 2)?; // [B, 64, D]
        let st = self.status_encoding.forward(status)?.unsqueeze(1)?; // [B, 1, D]
        let keyval = Tensor::cat(&[bev, st], 1)?.broadcast_add(&self.keyval_embedding)?;
        let query = self.query_embedding.unsqueeze(0)?.broadcast_as((b, self.cfg.n_queries(), d))?.contiguous()?;
        let mask = self.decoder.fsd_mask(b, self.cfg.n_bev_tokens(), train, camera.device())?;
        let q = self.decoder.forward(&query, &keyval, mask.as_ref(), train)?;
        lap("decoder", &mut timings);
        let bev_semantic_map = self.bev_semantic_head.forward(&bev_up)?;
        let trajectory = self.trajectory_head.forward(&q.narrow(1, 0, 1)?)?;
        let (agent_states, agent_labels) = self.agent_head.forward(&q.narrow(1, 1, self.cfg.num_bounding_boxes)?)?;
        lap("heads", &mut timings);
        Ok(ModelOutput { trajectory, agent_states, agent_labels, bev_semantic_map })
    }
}

#[cfg(test)]
mod tests;
