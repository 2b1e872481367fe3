//! timm ResNet34 (`features_only=True`) with stage-wise access, so the fusion blocks can run
//! between stages. Parameter names are timm's: `conv1`, `bn1`,
//! `layer{1..4}.{i}.{conv1,bn1,conv2,bn2,downsample.0,downsample.1}`.

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use crate::model::layers::{BatchNormMode, ConvBn, maxpool_3x3_s2};

/// timm `BasicBlock`: conv3×3(stride) → BN → ReLU → conv3×3 → BN, plus the (downsampled)
/// shortcut, then ReLU.
#[derive(Clone, Debug)]
pub struct BasicBlock {
    conv1: ConvBn,
    conv2: ConvBn,
    downsample: Option<ConvBn>,
}

impl BasicBlock {
    fn new(cin: usize, cout: usize, stride: usize, vb: VarBuilder, mode: BatchNormMode) -> Result<Self> {
        let conv1 = ConvBn::new(cin, cout, 3, stride, 1, &vb, "conv1", "bn1", mode)?;
        let conv2 = ConvBn::new(cout, cout, 3, 1, 1, &vb, "conv2", "bn2", mode)?;
        let downsample = if stride != 1 || cin != cout {
            // timm default: 1x1 conv (stride) + BN, as `downsample.0` / `downsample.1`.
            Some(ConvBn::new(cin, cout, 1, stride, 0, &vb, "downsample.0", "downsample.1", mode)?)
        } else {
            None
        };
        Ok(Self { conv1, conv2, downsample })
    }

    /// `(conv1, conv2, downsample)`.
    pub(crate) fn convs(&self) -> (&ConvBn, &ConvBn, Option<&ConvBn>) {
        (&self.conv1, &self.conv2, self.downsample.as_ref())
    }

    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let y = self.conv1.forward_act(x, train, None, true)?;
        let sc = match &self.downsample {
            Some(d) => d.forward_t(x, train)?,
            None => x.clone(),
        };
        self.conv2.forward_act(&y, train, Some(&sc), true)
    }
}

/// A ResNet trunk without pooling / fc, run stage by stage.
#[derive(Clone, Debug)]
pub struct ResNet {
    stem: ConvBn,
    layers: Vec<Vec<BasicBlock>>,
}

impl ResNet {
    /// Builds a BasicBlock ResNet (ResNet34 with `blocks = [3, 4, 6, 3]`,
    /// `channels = [64, 128, 256, 512]`) with `in_chans` input channels under `vb`.
    pub fn new(
        in_chans: usize,
        stem_channels: usize,
        blocks: [usize; 4],
        channels: [usize; 4],
        vb: VarBuilder,
        mode: BatchNormMode,
    ) -> Result<Self> {
        let stem = ConvBn::new(in_chans, stem_channels, 7, 2, 3, &vb, "conv1", "bn1", mode)?;
        let mut layers = Vec::with_capacity(4);
        let mut cin = stem_channels;
        for s in 0..4 {
            let vbl = vb.pp(format!("layer{}", s + 1));
            let stride = if s == 0 { 1 } else { 2 };
            let mut stage = Vec::with_capacity(blocks[s]);
            for i in 0..blocks[s] {
                let (ci, st) = if i == 0 { (cin, stride) } else { (channels[s], 1) };
                stage.push(BasicBlock::new(ci, channels[s], st, vbl.pp(i), mode)?);
            }
            cin = channels[s];
            layers.push(stage);
        }
        Ok(Self { stem, layers })
    }

    /// The stem convolution (with its BatchNorm).
    pub(crate) fn stem_conv(&self) -> &ConvBn {
        &self.stem
    }

    /// The blocks of the four stages.
    pub(crate) fn blocks(&self) -> &[Vec<BasicBlock>] {
        &self.layers
    }

    /// Stem: conv 7×7/2 → BN → ReLU (timm's `act1` return layer, reduction 2).
    pub fn stem(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.stem.forward_act(x, train, None, true)
    }

    /// Stage `i` (0-based): stage 0 is maxpool 3×3/2 then layer1, stages 1..3 are layer2..4.
    pub fn stage(&self, i: usize, x: &Tensor, train: bool) -> Result<Tensor> {
        let mut x = if i == 0 { maxpool_3x3_s2(x, train)? } else { x.clone() };
        for b in &self.layers[i] {
            x = b.forward_t(&x, train)?;
        }
        Ok(x)
    }
}
