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
//! * Inference can run the trunks, the fusion projections and the MSC on the project's NHWC
//!   kernels in fp32 or bf16 ([`nhwc`], [`DramaModel::set_conv_backend`]); models start on candle's
//!   ops, which training always uses.
//! * Inputs are NAVSIM's features: `camera` `[B, 3, 256, 1024]` RGB in [0, 1] (no mean/std
//!   normalisation, as NAVSIM feeds it), `lidar` `[B, 1, 256, 256]`, `status` `[B, 8]`
//!   (driving command one-hot 4, velocity 2, acceleration 2).

pub mod bn_grad;
pub mod config;
pub mod conv_grad;
pub mod decoder;
pub mod flops;
pub mod fusion;
pub mod heads;
pub mod layers;
pub mod mamba2;
pub mod msc;
pub mod nhwc;
pub mod pool_grad;
pub mod resnet;
pub mod rng;
pub mod shipped;
pub mod ssd_grad;
pub mod weights;

use std::{sync::Arc, time::Instant};

use candle_core::{DType, Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

pub use config::{DecoderKind, FsdConfig, FusionKind, MambaConfig, ModelConfig, MscConfig};
pub use layers::BatchNormMode;
pub use nhwc::{Conv3x3, ConvBackend, Precision};
pub use weights::{LoadedModel, parameter_count};

use decoder::Decoder;
use fusion::{Fpn, FusionStage};
use heads::{AgentHead, BevSemanticHead, TrajectoryHead};
use layers::{Conv2d, Linear};
use msc::Msc;
use nhwc::{Elem, FastTrunks, TrunkPair};
use resnet::ResNet;

/// Which outputs a forward pass computes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Outputs {
    /// All four heads (`drama model run`, training, tests).
    All,
    /// Only the trajectory: the FPN, the BEV semantic head and the agent head are skipped
    /// (serving, where no response carries them).
    Trajectory,
}

/// What runs the trunks of a model, as reported by `GetModelInfo` and `drama_build_info`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub struct TrunkRuntime {
    /// Convolution implementation.
    pub conv_backend: ConvBackend,
    /// Precision that runs (bf16 falls back to fp32 where no bf16 kernel runs).
    pub precision: Precision,
    /// Kernel instruction set (`candle` when the candle backend runs).
    pub isa: &'static str,
    /// How the 3×3 stride-1 convolutions run (`direct` on the candle backend and in bf16).
    pub conv3x3: Conv3x3,
}

/// Accumulates wall-clock time per named part (for [`DramaModel::forward_timed`]).
struct Laps<'a> {
    clock: Instant,
    parts: Option<&'a mut Vec<(&'static str, f64)>>,
}

impl Laps<'_> {
    fn lap(&mut self, name: &'static str) {
        if let Some(t) = self.parts.as_deref_mut() {
            let now = Instant::now();
            let ms = now.duration_since(self.clock).as_secs_f64() * 1e3;
            match t.iter_mut().find(|(n, _)| *n == name) {
                Some(e) => e.1 += ms,
                None => t.push((name, ms)),
            }
            self.clock = now;
        }
    }
}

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
    /// The packed NHWC trunks, when that backend is selected (inference only).
    fast: Option<Arc<FastTrunks>>,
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
            fast: None,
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

    /// Selects the implementation of the trunk convolutions for inference. The NHWC backend packs
    /// the (folded) trunk weights once, here; the candle backend drops them. Training
    /// (`forward_t` with `train = true`) always runs the candle path.
    pub fn set_conv_backend(&mut self, backend: ConvBackend, precision: Precision) -> Result<()> {
        self.fast = match backend {
            ConvBackend::Candle => None,
            ConvBackend::Nhwc => {
                let msc = self.image_msc.as_ref().zip(self.lidar_msc.as_ref());
                Some(Arc::new(FastTrunks::build(&self.image_encoder, &self.lidar_encoder, msc, precision)?))
            }
        };
        // The fusion's projections (Mamba's or the GPT's) run on the same kernels, at the precision
        // the trunks got.
        let mixer_precision = self.fast.as_ref().map(|f| f.precision());
        for stage in &mut self.fusion {
            stage.pack_mixer(mixer_precision)?;
        }
        // The decoder's projections too, but in fp32 whatever the trunks run: they are a small
        // share of the work and their outputs are the plan.
        self.decoder.pack(self.fast.as_ref().map(|_| Precision::Fp32))?;
        Ok(())
    }

    /// [`DramaModel::set_conv_backend`] by value.
    pub fn with_conv_backend(mut self, backend: ConvBackend, precision: Precision) -> Result<Self> {
        self.set_conv_backend(backend, precision)?;
        Ok(self)
    }

    /// What runs the trunks at inference.
    pub fn trunk_runtime(&self) -> TrunkRuntime {
        match &self.fast {
            None => TrunkRuntime {
                conv_backend: ConvBackend::Candle,
                precision: Precision::Fp32,
                isa: "candle",
                conv3x3: Conv3x3::Direct,
            },
            Some(f) => TrunkRuntime {
                conv_backend: ConvBackend::Nhwc,
                precision: f.precision(),
                isa: f.isa().name(),
                conv3x3: f.conv3x3(),
            },
        }
    }

    /// Inference of the trajectory alone `[B, 8, 3]`: the heads whose outputs a plan does not
    /// carry (BEV semantic map, agents, and the FPN feeding the first) are not computed.
    pub fn forward_trajectory(&self, camera: &Tensor, lidar: &Tensor, status: &Tensor) -> Result<Tensor> {
        let mut laps = Laps { clock: Instant::now(), parts: None };
        let (trajectory, _) = self.forward_impl(camera, lidar, status, false, Outputs::Trajectory, &mut laps)?;
        Ok(trajectory)
    }

    /// The two trunks alone, without the fusion between their stages (a benchmark against other
    /// runtimes on the same convolutions): layer4's camera `[B, 512, H/32, W/32]` and LiDAR
    /// features, on the backend [`DramaModel::set_conv_backend`] chose.
    pub fn forward_trunks(&self, camera: &Tensor, lidar: &Tensor) -> Result<(Tensor, Tensor)> {
        fn nhwc<T: Elem>(p: &TrunkPair<T>, camera: &Tensor, lidar: &Tensor) -> Result<(Tensor, Tensor)> {
            let run = |trunk: &nhwc::FastResNet<T>, x: &Tensor| -> Result<Tensor> {
                let mut a = trunk.stem(x)?;
                for i in 0..4 {
                    a = trunk.stage(i, a);
                }
                Tensor::from_vec(a.to_nchw(), (a.b(), a.c(), a.h(), a.w()), x.device())
            };
            Ok((run(&p.image, camera)?, run(&p.lidar, lidar)?))
        }
        match self.fast.as_deref() {
            Some(FastTrunks::F32(p)) => nhwc(p, camera, lidar),
            Some(FastTrunks::Bf16(p)) => nhwc(p, camera, lidar),
            None => {
                let run = |trunk: &ResNet, x: &Tensor| -> Result<Tensor> {
                    let mut a = trunk.stem(x, false)?;
                    for i in 0..4 {
                        a = trunk.stage(i, &a, false)?;
                    }
                    Ok(a)
                };
                Ok((run(&self.image_encoder, camera)?, run(&self.lidar_encoder, lidar)?))
            }
        }
    }

    /// Inference (eval mode: no dropout, no FSD, BN running statistics).
    pub fn forward(&self, camera: &Tensor, lidar: &Tensor, status: &Tensor) -> Result<ModelOutput> {
        self.forward_all(camera, lidar, status, false, None)
    }

    /// Forward in training (`train = true`: dropout, FSD masks, BN batch statistics) or eval
    /// mode.
    pub fn forward_t(&self, camera: &Tensor, lidar: &Tensor, status: &Tensor, train: bool) -> Result<ModelOutput> {
        self.forward_all(camera, lidar, status, train, None)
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
        let out = self.forward_all(camera, lidar, status, false, Some(&mut t))?;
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

    /// [`forward_t`](Self::forward_t) with the time per part (for profiling training steps).
    pub fn forward_t_timed(
        &self,
        camera: &Tensor,
        lidar: &Tensor,
        status: &Tensor,
        train: bool,
    ) -> Result<(ModelOutput, Vec<(&'static str, f64)>)> {
        let mut t = Vec::new();
        let out = self.forward_all(camera, lidar, status, train, Some(&mut t))?;
        Ok((out, t))
    }

    fn forward_all(
        &self,
        camera: &Tensor,
        lidar: &Tensor,
        status: &Tensor,
        train: bool,
        timings: Option<&mut Vec<(&'static str, f64)>>,
    ) -> Result<ModelOutput> {
        let mut laps = Laps { clock: Instant::now(), parts: timings };
        let (trajectory, rest) = self.forward_impl(camera, lidar, status, train, Outputs::All, &mut laps)?;
        let (agent_states, agent_labels, bev_semantic_map) =
            rest.ok_or_else(|| candle_core::Error::Msg("the heads were not computed".into()))?;
        Ok(ModelOutput { trajectory, agent_states, agent_labels, bev_semantic_map })
    }

    /// The trunks and fusion on candle's NCHW tensors: the fused LiDAR feature `[B, 512, 8, 8]`.
    fn trunks_candle(&self, camera: &Tensor, lidar: &Tensor, train: bool, laps: &mut Laps) -> Result<Tensor> {
        let mut img = self.image_encoder.stem(camera, train)?;
        laps.lap("image_trunk");
        let mut lid = self.lidar_encoder.stem(lidar, train)?;
        laps.lap("lidar_trunk");
        for i in 0..4 {
            img = self.image_encoder.stage(i, &img, train)?;
            // The (reconstructed) MSC sits after layer1, before the first fusion.
            if i == 0
                && let Some(m) = &self.image_msc
            {
                img = m.forward(&img)?;
            }
            laps.lap("image_trunk");
            lid = self.lidar_encoder.stage(i, &lid, train)?;
            if i == 0
                && let Some(m) = &self.lidar_msc
            {
                lid = m.forward(&lid)?;
            }
            laps.lap("lidar_trunk");
            (img, lid) = self.fusion[i].forward_t(&img, &lid, train)?;
            laps.lap("fusion");
        }
        Ok(lid)
    }

    /// The same on the NHWC path (eval only): only the pooled anchors and the fused residuals
    /// cross into candle, and the final LiDAR feature comes back as NCHW.
    fn trunks_nhwc<T: Elem>(
        &self,
        p: &TrunkPair<T>,
        camera: &Tensor,
        lidar: &Tensor,
        laps: &mut Laps,
    ) -> Result<Tensor> {
        let dev = camera.device();
        let b = camera.dim(0)?;
        let mut img = p.image.stem(camera)?;
        laps.lap("image_trunk");
        let mut lid = p.lidar.stem(lidar)?;
        laps.lap("lidar_trunk");
        for i in 0..4 {
            img = p.image.stage(i, img);
            // The (reconstructed) MSC sits after layer1, before the first fusion.
            if i == 0
                && let Some((m, _)) = &p.msc
            {
                img = m.forward(p.image.isa(), &img, Some(p.image.pool()));
            }
            laps.lap("image_trunk");
            lid = p.lidar.stage(i, lid);
            if i == 0
                && let Some((_, m)) = &p.msc
            {
                lid = m.forward(p.lidar.isa(), &lid, Some(p.lidar.pool()));
            }
            laps.lap("lidar_trunk");
            let ((iv, ih), (lv, lh)) = self.fusion[i].anchors();
            let nhwc_to_nchw = |v: Vec<f32>, h: usize, w: usize, c: usize| -> Result<Tensor> {
                Tensor::from_vec(v, (b, h, w, c), dev)?.permute((0, 3, 1, 2))
            };
            let (img_pooled, lid_pooled) = (nhwc::avg_pool_to(&img, iv, ih), nhwc::avg_pool_to(&lid, lv, lh));
            laps.lap("fusion_pool");
            // A packed stage (Mamba or GPT) runs on the host buffers; an unpacked one through candle.
            let (img_out, lid_out) = match self.fusion[i].mix_host(&img_pooled, &lid_pooled, b)? {
                Some(out) => out,
                None => {
                    let img_emb = nhwc_to_nchw(img_pooled, iv, ih, img.c())?;
                    let lid_emb = nhwc_to_nchw(lid_pooled, lv, lh, lid.c())?;
                    let (img_out, lid_out) = self.fusion[i].mix(&img_emb, &lid_emb, false)?;
                    let to_nhwc =
                        |t: &Tensor| -> Result<Vec<f32>> { t.permute((0, 2, 3, 1))?.flatten_all()?.to_vec1::<f32>() };
                    (to_nhwc(&img_out)?, to_nhwc(&lid_out)?)
                }
            };
            laps.lap("fusion_mix");
            // After the last stage only the LiDAR map is read (TransFuser's decoder join).
            if i < 3 {
                nhwc::add_upsampled(&mut img, &img_out, iv, ih);
            }
            nhwc::add_upsampled(&mut lid, &lid_out, lv, lh);
            laps.lap("fusion_add");
        }
        Tensor::from_vec(lid.to_nchw(), (b, lid.c(), lid.h(), lid.w()), dev)
    }

    /// The trunks and the fusion: the fused LiDAR feature `[B, C, H/32, W/32]` that the FPN and the
    /// decoder read.
    fn fused(&self, camera: &Tensor, lidar: &Tensor, train: bool, laps: &mut Laps) -> Result<Tensor> {
        match (&self.fast, train) {
            (Some(fast), false) => match fast.as_ref() {
                FastTrunks::F32(p) => self.trunks_nhwc(p, camera, lidar, laps),
                FastTrunks::Bf16(p) => self.trunks_nhwc(p, camera, lidar, laps),
            },
            _ => self.trunks_candle(camera, lidar, train, laps),
        }
    }

    /// The decoder over the fused feature's tokens and the status token: the query outputs
    /// `[B, 1 + boxes, D]` (the trajectory query first).
    fn decode(&self, lid: &Tensor, status: &Tensor, train: bool) -> Result<Tensor> {
        let b = lid.dim(0)?;
        let d = self.cfg.tf_d_model;
        let bev = self.bev_downscale.forward(lid)?.flatten_from(2)?.transpose(1, 2)?; // [B, 64, D]
        let st = self.status_encoding.forward(status)?.unsqueeze(1)?; // [B, 1, D]
        let keyval = Tensor::cat(&[bev, st], 1)?.broadcast_add(&self.keyval_embedding)?;
        let query = self.query_embedding.unsqueeze(0)?.broadcast_as((b, self.cfg.n_queries(), d))?.contiguous()?;
        let mask = self.decoder.fsd_mask(b, self.cfg.n_bev_tokens(), train, lid.device())?;
        self.decoder.forward(&query, &keyval, mask.as_ref(), train)
    }

    /// Inference of the trunks and the fusion alone (eval mode, on the backend
    /// [`DramaModel::set_conv_backend`] chose): the fused feature `[B, C, H/32, W/32]` that
    /// [`DramaModel::forward_from_fused`] takes. Training with frozen trunks computes it once per sample.
    pub fn forward_fused(&self, camera: &Tensor, lidar: &Tensor) -> Result<Tensor> {
        let status = Tensor::zeros((camera.dim(0)?, self.cfg.status_dim), DType::F32, camera.device())?;
        self.check_inputs(camera, lidar, &status)?;
        let mut laps = Laps { clock: Instant::now(), parts: None };
        self.fused(camera, lidar, false, &mut laps)
    }

    /// The decoder side from a fused feature ([`DramaModel::forward_fused`]) and the status, in training
    /// (`train`: dropout and FSD masks) or eval mode: the trajectory `[B, 8, 3]`, the agent states
    /// `[B, 30, 5]` and the agent logits `[B, 30]`. The BEV semantic head reads the trunks' side and is
    /// not computed.
    pub fn forward_from_fused(&self, fused: &Tensor, status: &Tensor, train: bool) -> Result<(Tensor, Tensor, Tensor)> {
        let c = &self.cfg;
        let (b, ch, h, w) = fused.dims4()?;
        let (bs, sd) = status.dims2()?;
        let want = c.n_bev_tokens();
        if ch != c.resnet_channels[3] || h * w != want {
            candle_core::bail!(
                "the fused feature must be [B, {}, H, W] with H·W = {want}, got {:?}",
                c.resnet_channels[3],
                fused.dims()
            )
        }
        if sd != c.status_dim || bs != b {
            candle_core::bail!("status_feature must be [{b}, {}], got {:?}", c.status_dim, status.dims())
        }
        let q = self.decode(fused, status, train)?;
        let trajectory = self.trajectory_head.forward(&q.narrow(1, 0, 1)?)?;
        let (agent_states, agent_labels) = self.agent_head.forward(&q.narrow(1, 1, c.num_bounding_boxes)?)?;
        Ok((trajectory, agent_states, agent_labels))
    }

    #[allow(clippy::type_complexity)]
    fn forward_impl(
        &self,
        camera: &Tensor,
        lidar: &Tensor,
        status: &Tensor,
        train: bool,
        outputs: Outputs,
        laps: &mut Laps,
    ) -> Result<(Tensor, Option<(Tensor, Tensor, Tensor)>)> {
        self.check_inputs(camera, lidar, status)?;
        let lid = self.fused(camera, lidar, train, laps)?;
        // The fused feature is the LiDAR map (transformer_decoder_join).
        let bev_up = match outputs {
            Outputs::All => Some(self.fpn.forward(&lid)?),
            Outputs::Trajectory => None,
        };
        laps.lap("fpn");
        let q = self.decode(&lid, status, train)?;
        laps.lap("decoder");
        let trajectory = self.trajectory_head.forward(&q.narrow(1, 0, 1)?)?;
        let rest = match bev_up {
            Some(bev_up) => {
                let bev_semantic_map = self.bev_semantic_head.forward(&bev_up)?;
                let (agent_states, agent_labels) =
                    self.agent_head.forward(&q.narrow(1, 1, self.cfg.num_bounding_boxes)?)?;
                Some((agent_states, agent_labels, bev_semantic_map))
            }
            None => None,
        };
        laps.lap("heads");
        Ok((trajectory, rest))
    }
}

#[cfg(test)]
mod tests;
