//! Output heads, as in NAVSIM's `TransfuserModel`: `_trajectory_head._mlp.{0,2}` (8 poses of
//! x, y, heading with heading = π·tanh), `_agent_head._mlp_states.{0,2}` (30 boxes x, y,
//! heading, length, width with x, y = 32·tanh and heading = π·tanh) and
//! `_agent_head._mlp_label.0` (one logit per box), and `_bev_semantic_head.{0,2}` (3×3 conv +
//! ReLU, 1×1 conv to 7 classes, bilinear resize to 128×256).

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::model::config::ModelConfig;
use crate::model::layers::{Conv2d, Linear, resize_bilinear};

/// Trajectory MLP: D → FFN → ReLU → poses·3.
#[derive(Clone, Debug)]
pub struct TrajectoryHead {
    l0: Linear,
    l2: Linear,
    num_poses: usize,
}

impl TrajectoryHead {
    /// Loads `_mlp.0`, `_mlp.2` under `vb`.
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            l0: Linear::new(cfg.tf_d_model, cfg.tf_d_ffn, true, vb.pp("_mlp.0"))?,
            l2: Linear::new(cfg.tf_d_ffn, cfg.num_poses * 3, true, vb.pp("_mlp.2"))?,
            num_poses: cfg.num_poses,
        })
    }

    /// `[B, 1, D]` → `[B, poses, 3]`.
    pub fn forward(&self, q: &Tensor) -> Result<Tensor> {
        let b = q.dim(0)?;
        let y = self.l2.forward(&self.l0.forward(q)?.relu()?)?.reshape((b, self.num_poses, 3))?;
        let xy = y.narrow(2, 0, 2)?;
        let heading = (y.narrow(2, 2, 1)?.tanh()? * std::f64::consts::PI)?;
        Tensor::cat(&[xy, heading], 2)
    }
}

/// Agent head: box states and labels.
#[derive(Clone, Debug)]
pub struct AgentHead {
    s0: Linear,
    s2: Linear,
    label: Linear,
}

impl AgentHead {
    /// Loads `_mlp_states.{0,2}` and `_mlp_label.0` under `vb`.
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            s0: Linear::new(cfg.tf_d_model, cfg.tf_d_ffn, true, vb.pp("_mlp_states.0"))?,
            s2: Linear::new(cfg.tf_d_ffn, 5, true, vb.pp("_mlp_states.2"))?,
            label: Linear::new(cfg.tf_d_model, 1, true, vb.pp("_mlp_label.0"))?,
        })
    }

    /// `[B, N, D]` → (states `[B, N, 5]`, labels `[B, N]`).
    pub fn forward(&self, q: &Tensor) -> Result<(Tensor, Tensor)> {
        let s = self.s2.forward(&self.s0.forward(q)?.relu()?)?;
        let point = (s.narrow(2, 0, 2)?.tanh()? * 32.0)?;
        let heading = (s.narrow(2, 2, 1)?.tanh()? * std::f64::consts::PI)?;
        let states = Tensor::cat(&[point, heading, s.narrow(2, 3, 2)?], 2)?;
        let labels = self.label.forward(q)?.squeeze(2)?;
        Ok((states, labels))
    }
}

/// BEV semantic head on the FPN output.
#[derive(Clone, Debug)]
pub struct BevSemanticHead {
    c0: Conv2d,
    c2: Conv2d,
    out_hw: (usize, usize),
}

impl BevSemanticHead {
    /// Loads `0` (3×3) and `2` (1×1) under `vb`.
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> Result<Self> {
        let ch = cfg.bev_features_channels;
        Ok(Self {
            c0: Conv2d::new(ch, ch, 3, 1, 1, true, vb.pp("0"))?,
            c2: Conv2d::new(ch, cfg.num_bev_classes, 1, 1, 0, true, vb.pp("2"))?,
            out_hw: cfg.bev_semantic_size(),
        })
    }

    /// `[B, 64, 64, 64]` → `[B, 7, 128, 256]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = self.c2.forward(&self.c0.forward(x)?.relu()?)?;
        resize_bilinear(&y, self.out_hw.0, self.out_hw.1)
    }
}
