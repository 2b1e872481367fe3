//! Small building blocks shared by the network modules: linear layers, layer norm, 2-D
//! convolutions with optional BatchNorm (folded or not), bilinear resizing, attention and the
//! few activations candle lacks (softplus).
//!
//! Everything is written against plain candle tensor ops so that it is differentiable (the
//! training path) unless noted otherwise.

use candle_core::{D, DType, Device, Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

/// Default PyTorch `nn.Linear` / `nn.Conv*` initialiser (kaiming-uniform with a = √5, which is
/// U(±1/√fan_in)); the same bound is used for the bias. Hints only: the actual seeded values are
/// produced in `weights::init` from the parameter names, see there.
pub(crate) fn torch_default(fan_in: usize) -> Init {
    let b = 1.0 / (fan_in as f64).sqrt();
    Init::Uniform { lo: -b, up: b }
}

/// A dense layer `y = x Wᵀ + b` with PyTorch's weight layout `[out, in]`.
#[derive(Clone, Debug)]
pub struct Linear {
    weight: Tensor,
    bias: Option<Tensor>,
}

impl Linear {
    /// Loads `weight` (`[out, in]`) and, when `bias` is set, `bias` (`[out]`) under `vb`.
    pub fn new(in_dim: usize, out_dim: usize, bias: bool, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints((out_dim, in_dim), "weight", torch_default(in_dim))?;
        let bias = if bias { Some(vb.get_with_hints(out_dim, "bias", torch_default(in_dim))?) } else { None };
        Ok(Self { weight, bias })
    }

    /// The weight tensor `[out, in]`.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// The bias `[out]`, when the layer has one.
    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        // Flatten the leading dims so that the product is a single 2-D gemm (candle's batched
        // broadcast matmul would otherwise copy the weight once per batch entry).
        let dims = x.dims().to_vec();
        let in_dim = *dims.last().unwrap();
        let rows: usize = dims[..dims.len() - 1].iter().product();
        let x2 = x.reshape((rows, in_dim))?;
        let mut y = x2.matmul(&self.weight.t()?)?;
        if let Some(b) = &self.bias {
            y = y.broadcast_add(b)?;
        }
        let mut out_dims = dims;
        *out_dims.last_mut().unwrap() = self.weight.dim(0)?;
        y.reshape(out_dims)
    }
}

/// `nn.LayerNorm(dim)` with weight and bias over the last dim.
#[derive(Clone, Debug)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

/// A LayerNorm's weight, bias and epsilon as host values.
pub(crate) type HostNorm = (Vec<f32>, Vec<f32>, f32);

impl LayerNorm {
    /// Weight, bias and epsilon as host values (for the host passes of inference).
    pub(crate) fn host_params(&self) -> Result<HostNorm> {
        Ok((self.weight.to_vec1::<f32>()?, self.bias.to_vec1::<f32>()?, self.eps as f32))
    }

    /// Applies the norm. Inference uses candle's fused kernel; training uses the composed
    /// (differentiable) form, because the fused op has no backward pass.
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        if !train {
            return candle_nn::ops::layer_norm(&x.contiguous()?, &self.weight, &self.bias, self.eps as f32);
        }
        let mean = x.mean_keepdim(D::Minus1)?;
        let xc = x.broadcast_sub(&mean)?;
        let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
        xc.broadcast_div(&(var + self.eps)?.sqrt()?)?.broadcast_mul(&self.weight)?.broadcast_add(&self.bias)
    }
}

/// `nn.LayerNorm(dim)` with weight and bias.
pub(crate) fn layer_norm(dim: usize, eps: f64, vb: VarBuilder) -> Result<LayerNorm> {
    let weight = vb.get_with_hints(dim, "weight", Init::Const(1.0))?;
    let bias = vb.get_with_hints(dim, "bias", Init::Const(0.0))?;
    Ok(LayerNorm { weight, bias, eps })
}

/// RMSNorm over the last dim times `weight` (fused kernel at inference, composed in training).
pub(crate) fn rms_norm_t(x: &Tensor, weight: &Tensor, eps: f64, train: bool) -> Result<Tensor> {
    if !train {
        return candle_nn::ops::rms_norm(&x.contiguous()?, weight, eps as f32);
    }
    let ms = x.sqr()?.mean_keepdim(D::Minus1)?;
    x.broadcast_div(&(ms + eps)?.sqrt()?)?.broadcast_mul(weight)
}

/// How BatchNorm layers are realised when a model is built.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum BatchNormMode {
    /// Keep BatchNorm as a separate layer: exact PyTorch semantics, usable for training
    /// (batch statistics in training mode) and eval (running statistics).
    Unfolded,
    /// Fold the eval-mode BatchNorm into the preceding convolution's weight and bias at build
    /// time: one fewer pass over every activation, inference only.
    Folded,
}

/// `nn.BatchNorm2d` (eps 1e-5, momentum 0.1). In training mode it normalises with the batch
/// statistics and, when the running statistics are variables (a model built for training from a
/// `VarMap`), updates them in place as torch does: `running = 0.9·running + 0.1·batch`, with the
/// unbiased batch variance.
#[derive(Clone, Debug)]
pub struct BatchNorm2d {
    weight: Tensor,
    bias: Tensor,
    running_mean: Tensor,
    running_var: Tensor,
    eps: f64,
}

impl BatchNorm2d {
    /// Loads `weight`, `bias`, `running_mean`, `running_var` under `vb`.
    pub fn new(c: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            weight: vb.get_with_hints(c, "weight", Init::Const(1.0))?,
            bias: vb.get_with_hints(c, "bias", Init::Const(0.0))?,
            running_mean: vb.get_with_hints(c, "running_mean", Init::Const(0.0))?,
            running_var: vb.get_with_hints(c, "running_var", Init::Const(1.0))?,
            eps: 1e-5,
        })
    }

    /// Per-channel (scale, shift) such that eval-mode BN is `x * scale + shift`.
    pub fn scale_shift(&self) -> Result<(Tensor, Tensor)> {
        let scale = self.weight.broadcast_div(&(&self.running_var + self.eps)?.sqrt()?)?;
        let shift = (&self.bias - self.running_mean.broadcast_mul(&scale)?)?;
        Ok((scale, shift))
    }

    /// Applies the layer to `[B, C, H, W]`.
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        if train {
            return self.forward_train(x, None, false);
        }
        let shape = (1, x.dim(1)?, 1, 1);
        let xn = x
            .broadcast_sub(&self.running_mean.reshape(shape)?)?
            .broadcast_div(&(self.running_var.reshape(shape)? + self.eps)?.sqrt()?)?;
        xn.broadcast_mul(&self.weight.reshape(shape)?)?.broadcast_add(&self.bias.reshape(shape)?)
    }

    /// Training mode, then `+ residual` when given and ReLU when `relu`, as one op
    /// ([`crate::model::bn_grad`]); the running statistics are updated when they are variables.
    pub fn forward_train(&self, x: &Tensor, residual: Option<&Tensor>, relu: bool) -> Result<Tensor> {
        let (y, stats) =
            crate::model::bn_grad::batch_norm_train(x, &self.weight, &self.bias, self.eps, residual, relu)?;
        if self.running_mean.is_variable() && self.running_var.is_variable() {
            let n = stats.count as f64;
            let unbiased = n / (n - 1.0).max(1.0);
            let dev = x.device();
            let batch_mean = Tensor::from_vec(stats.mean, self.running_mean.dims(), dev)?;
            let batch_var = (Tensor::from_vec(stats.var, self.running_var.dims(), dev)? * unbiased)?;
            let m = (self.running_mean.affine(0.9, 0.0)? + batch_mean.affine(0.1, 0.0)?)?;
            let v = (self.running_var.affine(0.9, 0.0)? + batch_var.affine(0.1, 0.0)?)?;
            candle_core::Var::from_tensor(&self.running_mean)?.set(&m)?;
            candle_core::Var::from_tensor(&self.running_var)?.set(&v)?;
        }
        Ok(y)
    }
}

/// A 2-D convolution (square kernel, symmetric padding) with an optional bias.
#[derive(Clone, Debug)]
pub struct Conv2d {
    weight: Tensor,
    bias: Option<Tensor>,
    stride: usize,
    padding: usize,
}

impl Conv2d {
    /// A 1×1 convolution as the dense layer it is (`[out, in]` weight, optional bias), packed
    /// for the block kernels at `precision`; an error for any other kernel size.
    pub(crate) fn pack_pointwise(
        &self,
        precision: crate::model::Precision,
    ) -> Result<crate::model::nhwc::PackedLinear> {
        let (cout, cin, kh, kw) = self.weight.dims4()?;
        if (kh, kw, self.stride, self.padding) != (1, 1, 1, 0) {
            candle_core::bail!(
                "pack_pointwise: a {kh}x{kw} convolution (stride {}, padding {})",
                self.stride,
                self.padding
            );
        }
        let w = self.weight.flatten_all()?.to_vec1::<f32>()?;
        let b = self.bias.as_ref().map(|b| b.to_vec1::<f32>()).transpose()?;
        Ok(crate::model::nhwc::PackedLinear::new(&w, (cout, cin), b.as_deref(), precision))
    }

    /// Loads `weight` `[out, in, k, k]` and optionally `bias` `[out]` under `vb`, with PyTorch's
    /// default initialiser as hint.
    pub fn new(
        cin: usize,
        cout: usize,
        k: usize,
        stride: usize,
        padding: usize,
        bias: bool,
        vb: VarBuilder,
    ) -> Result<Self> {
        let fan_in = cin * k * k;
        let weight = vb.get_with_hints((cout, cin, k, k), "weight", torch_default(fan_in))?;
        let bias = if bias { Some(vb.get_with_hints(cout, "bias", torch_default(fan_in))?) } else { None };
        Ok(Self { weight, bias, stride, padding })
    }

    /// `(weight [out, in, k, k], bias)`.
    pub(crate) fn parts(&self) -> (&Tensor, Option<&Tensor>) {
        (&self.weight, self.bias.as_ref())
    }

    /// Builds from explicit tensors.
    pub fn from_tensors(weight: Tensor, bias: Option<Tensor>, stride: usize, padding: usize) -> Self {
        Self { weight, bias, stride, padding }
    }
}

impl Module for Conv2d {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (_, _, kh, kw) = self.weight.dims4()?;
        let y = if kh == 1 && kw == 1 && self.stride == 1 && self.padding == 0 {
            // 1x1 conv as one gemm over channels: [Cout, Cin] x [B, Cin, H*W].
            let (b, c, h, w) = x.dims4()?;
            let cout = self.weight.dim(0)?;
            let wm = self.weight.reshape((cout, c))?;
            let xf = x.reshape((b, c, h * w))?;
            wm.broadcast_left(b)?.matmul(&xf)?.reshape((b, cout, h, w))?
        } else if self.weight.is_variable() && (self.stride == 1 || !x.track_op()) {
            // A network being trained: the same convolution with a faster backward pass (candle's is quicker
            // only for strided convolutions inside the network).
            crate::model::conv_grad::conv2d(x, &self.weight, self.padding, self.stride)?
        } else {
            x.conv2d(&self.weight, self.padding, self.stride, 1, 1)?
        };
        match &self.bias {
            None => Ok(y),
            Some(b) => y.broadcast_add(&b.reshape((1, (), 1, 1))?),
        }
    }
}

/// A bias-free convolution followed by BatchNorm, either kept separate or folded.
#[derive(Clone, Debug)]
pub enum ConvBn {
    /// Convolution then BatchNorm (exact PyTorch semantics in train and eval mode).
    Unfolded(Conv2d, BatchNorm2d),
    /// BatchNorm folded into the convolution: `W' = W·γ/σ`, `b' = β − μ·γ/σ`.
    Folded(Conv2d),
}

impl ConvBn {
    /// Loads conv `conv_name.weight` (no bias) and BN `bn_name.*` under `vb`.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        cin: usize,
        cout: usize,
        k: usize,
        stride: usize,
        padding: usize,
        vb: &VarBuilder,
        conv_name: &str,
        bn_name: &str,
        mode: BatchNormMode,
    ) -> Result<Self> {
        let fan_out = cout * k * k;
        // timm's ResNet initialiser: kaiming-normal, fan_out, ReLU gain.
        let std = (2.0 / fan_out as f64).sqrt();
        let weight =
            vb.pp(conv_name).get_with_hints((cout, cin, k, k), "weight", Init::Randn { mean: 0.0, stdev: std })?;
        let conv = Conv2d::from_tensors(weight, None, stride, padding);
        let bn = BatchNorm2d::new(cout, vb.pp(bn_name))?;
        match mode {
            BatchNormMode::Unfolded => Ok(Self::Unfolded(conv, bn)),
            BatchNormMode::Folded => {
                let (scale, shift) = bn.scale_shift()?;
                let w = conv.weight.broadcast_mul(&scale.reshape(((), 1, 1, 1))?)?;
                Ok(Self::Folded(Conv2d::from_tensors(w, Some(shift), stride, padding)))
            }
        }
    }

    /// The convolution with BatchNorm folded in: `(weight [out, in, k, k], bias [out], stride,
    /// padding)`, computed from the separate layers when they are kept apart.
    pub fn folded(&self) -> Result<(Tensor, Tensor, usize, usize)> {
        match self {
            Self::Folded(c) => {
                let bias = match &c.bias {
                    Some(b) => b.clone(),
                    None => Tensor::zeros(c.weight.dim(0)?, c.weight.dtype(), c.weight.device())?,
                };
                Ok((c.weight.clone(), bias, c.stride, c.padding))
            }
            Self::Unfolded(c, bn) => {
                let (scale, shift) = bn.scale_shift()?;
                let w = c.weight.broadcast_mul(&scale.reshape(((), 1, 1, 1))?)?;
                Ok((w, shift, c.stride, c.padding))
            }
        }
    }

    /// Applies conv + BN, then `+ residual` when given and ReLU when `relu`; in training mode the three
    /// after the convolution run as one op.
    pub fn forward_act(&self, x: &Tensor, train: bool, residual: Option<&Tensor>, relu: bool) -> Result<Tensor> {
        if let (true, Self::Unfolded(c, bn)) = (train, self) {
            return bn.forward_train(&c.forward(x)?, residual, relu);
        }
        let mut y = self.forward_t(x, train)?;
        if let Some(r) = residual {
            y = (y + r)?;
        }
        if relu { y.relu() } else { Ok(y) }
    }

    /// Applies conv + BN.
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        match self {
            Self::Unfolded(c, bn) => bn.forward_t(&c.forward(x)?, train),
            Self::Folded(c) => {
                if train {
                    candle_core::bail!("a model built with folded BatchNorm cannot run in training mode")
                }
                c.forward(x)
            }
        }
    }
}

/// Interpolation matrix `[out, in]` of PyTorch's bilinear resize with `align_corners=False`
/// (source index `(dst + 0.5)·in/out − 0.5`, clamped at 0).
pub(crate) fn bilinear_matrix(n_in: usize, n_out: usize, dev: &Device) -> Result<Tensor> {
    let mut m = vec![0f32; n_out * n_in];
    let scale = n_in as f64 / n_out as f64;
    for o in 0..n_out {
        let src = ((o as f64 + 0.5) * scale - 0.5).max(0.0);
        let i0 = (src.floor() as usize).min(n_in - 1);
        let i1 = (i0 + 1).min(n_in - 1);
        let l1 = (src - i0 as f64) as f32;
        m[o * n_in + i0] += 1.0 - l1;
        m[o * n_in + i1] += l1;
    }
    Tensor::from_vec(m, (n_out, n_in), dev)
}

/// Bilinear resize of `[B, C, H, W]` to `[B, C, h, w]`, PyTorch `F.interpolate(...,
/// mode="bilinear", align_corners=False)`. Written as two matmuls with constant interpolation
/// matrices (`Y = R_h·X·R_wᵀ`) because candle's `upsample_bilinear2d` has no backward pass; the
/// result is the same and the cost is negligible at the sizes used here.
pub fn resize_bilinear(x: &Tensor, h: usize, w: usize) -> Result<Tensor> {
    let (b, c, hi, wi) = x.dims4()?;
    if hi == h && wi == w {
        return Ok(x.clone());
    }
    let dev = x.device();
    let x = if wi != w {
        let rw = bilinear_matrix(wi, w, dev)?.t()?; // [wi, w]
        x.reshape((b * c * hi, wi))?.matmul(&rw)?.reshape((b, c, hi, w))?
    } else {
        x.clone()
    };
    if hi != h {
        let rh = bilinear_matrix(hi, h, dev)?; // [h, hi]
        // [h, hi] x [B*C, hi, w]
        rh.broadcast_left(b * c)?.matmul(&x.reshape((b * c, hi, w))?)?.reshape((b, c, h, w))
    } else {
        Ok(x)
    }
}

/// `log(1 + e)` for `e ∈ [0, 1]`, accurate for small `e` (candle has no `log1p`): the classic
/// `log(u)·e/(u−1)` with `u = 1 + e`.
fn log1p_small(e: &Tensor) -> Result<Tensor> {
    let u = (e + 1.0)?;
    let d = (&u - 1.0)?;
    // Where u rounds to exactly 1 the true value is ≈ e < 6e-8; guard the division.
    let is_zero = d.eq(0.0)?.to_dtype(e.dtype())?;
    let d_safe = (d + &is_zero)?;
    let r = (u.log()? * e)?.div(&d_safe)?;
    r + (is_zero * e)?
}

/// `softplus(x) = log(1 + exp(x))`, computed stably as `relu(x) + log1p(exp(−|x|))`.
pub fn softplus(x: &Tensor) -> Result<Tensor> {
    let e = x.abs()?.neg()?.exp()?;
    x.relu()? + log1p_small(&e)?
}

/// Scaled dot-product attention over `n_head` heads. `q`: `[B, Tq, C]`, `k`, `v`: `[B, Tk, C]`.
/// `mask_bias`, when given, is added to the logits (`[B, 1, 1, Tk]`, 0 or −∞). Dropout on the
/// attention probabilities is applied only when `train` and `p > 0`.
pub(crate) fn attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    n_head: usize,
    mask_bias: Option<&Tensor>,
    dropout_p: f32,
    train: bool,
) -> Result<Tensor> {
    let (b, tq, c) = q.dims3()?;
    let tk = k.dim(1)?;
    let hd = c / n_head;
    let q = q.reshape((b, tq, n_head, hd))?.transpose(1, 2)?.contiguous()?;
    let k = k.reshape((b, tk, n_head, hd))?.transpose(1, 2)?.contiguous()?;
    let v = v.reshape((b, tk, n_head, hd))?.transpose(1, 2)?.contiguous()?;
    let scale = 1.0 / (hd as f64).sqrt();
    let mut att = (q.matmul(&k.t()?)? * scale)?;
    if let Some(m) = mask_bias {
        att = att.broadcast_add(m)?;
    }
    // The fused softmax has no backward pass: use the composed one when training.
    let mut att =
        if train { candle_nn::ops::softmax(&att, D::Minus1)? } else { candle_nn::ops::softmax_last_dim(&att)? };
    if train && dropout_p > 0.0 {
        att = crate::model::rng::dropout(&att, dropout_p)?;
    }
    let y = att.matmul(&v)?; // [B, H, Tq, hd]
    y.transpose(1, 2)?.reshape((b, tq, c))
}

/// Dropout that is the identity outside training.
pub(crate) fn dropout(x: &Tensor, p: f32, train: bool) -> Result<Tensor> {
    if train && p > 0.0 { crate::model::rng::dropout(x, p) } else { Ok(x.clone()) }
}

/// 3×3 / stride 2 / padding 1 max-pool on a non-negative input (it follows a ReLU, so zero
/// padding is exact). Inference uses candle's pool; training uses [`crate::model::pool_grad`],
/// because candle's pool has no backward for kernel ≠ stride.
pub(crate) fn maxpool_3x3_s2(x: &Tensor, train: bool) -> Result<Tensor> {
    if train {
        // Differentiable, and padding never wins (as in torch).
        return crate::model::pool_grad::max_pool_3x3_s2(x);
    }
    // Zero padding equals torch's −∞ padding here: the input is a ReLU's output.
    x.pad_with_zeros(2, 1, 1)?.pad_with_zeros(3, 1, 1)?.max_pool2d_with_stride(3, 2)
}

/// The largest absolute difference between two tensors of the same shape, in f32.
pub(crate) fn max_abs_diff(a: &Tensor, b: &Tensor) -> Result<f32> {
    (a.to_dtype(DType::F32)? - b.to_dtype(DType::F32)?)?.abs()?.flatten_all()?.max(D::Minus1)?.to_scalar::<f32>()
}
