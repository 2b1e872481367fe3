//! Multi-scale convolution (MSC). **This is a reconstruction, not the official code**: the
//! released DRAMA code (commit 70d7d94) has no MSC. The only public description is the project
//! page's figure: three convolutions with kernels 5, 7 and 9 whose outputs are summed (⊕),
//! then an MLP, on both inputs, with outputs the size of layer1's (64 × 64×256 camera,
//! 64 × 64×64 LiDAR).
//!
//! Form chosen (placement "A" of the spec): a residual block after layer1 (64 channels,
//! stride 4), before the stage-1 fusion, on each branch:
//! `x + MLP(dw5(x) + dw7(x) + dw9(x))`, with depthwise 'same' convolutions with bias and a
//! per-pixel MLP `C → hidden → ReLU → C` (1×1 convs with bias).
//!
//! Size fitted to the paper's Table 3 (rounded to 0.1 M): T+MSC ≈ 56.2 M and DRAMA ≈ 50.6 M
//! require the two MSC blocks together to have between ≈179.9 k and ≈222.5 k parameters. Each
//! block has 155·C + 3·C (convs) + 2·C·hidden + hidden + C (MLP); with C = 64 the feasible
//! hidden widths are 618..=783, and hidden = 704 (11·C) sits at the centre: 100,992 per branch,
//! 201,984 in total, giving t-msc = 56,172,133 and drama-msc = 50,629,461.
//!
//! Names (ours, since there is no official module): `_backbone.{image,lidar}_msc.convs.{k}.*`
//! and `_backbone.{image,lidar}_msc.mlp.{0,2}.*`.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::model::config::MscConfig;
use crate::model::layers::{Conv2d, torch_default};

/// One MSC block.
#[derive(Clone, Debug)]
pub struct Msc {
    /// Combined depthwise kernel `[C, K, K]` (K = largest kernel): because the branch outputs
    /// are summed and all use 'same' padding, the sum of the zero-padded kernels is one
    /// depthwise conv.
    kernel: Tensor,
    bias: Tensor,
    kmax: usize,
    mlp1: Conv2d,
    mlp2: Conv2d,
}

impl Msc {
    /// Loads one block for `c` channels.
    pub fn new(c: usize, cfg: &MscConfig, vb: VarBuilder) -> Result<Self> {
        let kmax = *cfg.kernels.iter().max().unwrap_or(&1);
        let mut kernel: Option<Tensor> = None;
        let mut bias: Option<Tensor> = None;
        for (i, &k) in cfg.kernels.iter().enumerate() {
            let vbk = vb.pp("convs").pp(i);
            let w = vbk.get_with_hints((c, 1, k, k), "weight", torch_default(k * k))?;
            let b = vbk.get_with_hints(c, "bias", torch_default(k * k))?;
            let pad = (kmax - k) / 2;
            let w = w.squeeze(1)?.pad_with_zeros(1, pad, pad)?.pad_with_zeros(2, pad, pad)?;
            kernel = Some(match kernel {
                None => w,
                Some(s) => (s + w)?,
            });
            bias = Some(match bias {
                None => b,
                Some(s) => (s + b)?,
            });
        }
        let mlp1 = Conv2d::new(c, cfg.mlp_hidden, 1, 1, 0, true, vb.pp("mlp.0"))?;
        let mlp2 = Conv2d::new(cfg.mlp_hidden, c, 1, 1, 0, true, vb.pp("mlp.2"))?;
        Ok(Self { kernel: kernel.unwrap(), bias: bias.unwrap(), kmax, mlp1, mlp2 })
    }

    /// `(combined depthwise kernel [C, K, K], its bias [C], K, (mlp1, mlp2))`, for packing.
    pub(crate) fn parts(&self) -> (&Tensor, &Tensor, usize, (&Conv2d, &Conv2d)) {
        (&self.kernel, &self.bias, self.kmax, (&self.mlp1, &self.mlp2))
    }

    /// `x + MLP(Σ_k dw_k(x))` on `[B, C, H, W]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (_, c, h, w) = x.dims4()?;
        let k = self.kmax;
        let p = k / 2;
        let xp = x.pad_with_zeros(2, p, p)?.pad_with_zeros(3, p, p)?;
        // Depthwise conv as a sum of K² shifted slices times per-channel taps (candle's grouped
        // conv2d would run C separate convolutions).
        let taps = self.kernel.reshape((c, k * k))?.t()?.contiguous()?; // [K², C]
        let mut acc: Option<Tensor> = None;
        for dy in 0..k {
            for dx in 0..k {
                let t = taps.get(dy * k + dx)?.reshape((1, c, 1, 1))?;
                let s = xp.narrow(2, dy, h)?.narrow(3, dx, w)?.broadcast_mul(&t)?;
                acc = Some(match acc {
                    None => s,
                    Some(a) => (a + s)?,
                });
            }
        }
        let y = acc.unwrap().broadcast_add(&self.bias.reshape((1, c, 1, 1))?)?;
        let y = self.mlp2.forward(&self.mlp1.forward(&y)?.relu()?)?;
        x + y
    }
}
