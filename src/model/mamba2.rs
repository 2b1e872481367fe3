//! Mamba-2 as in `mamba_ssm.modules.mamba2.Mamba2` (v2.2.2, the version DRAMA pins), with the
//! chunked SSD algorithm for the forward pass and the plain sequential recurrence kept as the
//! reference the tests compare it with.
//!
//! Parameter names and layouts are mamba_ssm's: `in_proj.weight` (output columns
//! `[z | x | B | C | dt]`), `conv1d.weight` `[conv_dim, 1, d_conv]`, `conv1d.bias`, `dt_bias`,
//! `A_log`, `D`, `norm.weight`, `out_proj.weight`.

use candle_core::{D, DType, Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

use std::sync::Arc;

use crate::kernels::scan::LANES;
use crate::model::config::MambaConfig;
use crate::model::layers::{Linear, rms_norm_t, softplus};
use crate::model::nhwc::{PackedLinear, Precision};

/// Derived sizes of one Mamba-2 module.
#[derive(Clone, Copy, Debug)]
pub struct Mamba2Dims {
    /// Model width.
    pub d_model: usize,
    /// expand · d_model.
    pub d_inner: usize,
    /// Heads H.
    pub nheads: usize,
    /// Head dim P.
    pub headdim: usize,
    /// State size N.
    pub d_state: usize,
    /// Groups G.
    pub ngroups: usize,
    /// d_inner + 2·G·N.
    pub conv_dim: usize,
    /// Conv width.
    pub d_conv: usize,
    /// Chunk length Q.
    pub chunk_size: usize,
}

impl Mamba2Dims {
    /// Sizes for `d_model` under `cfg`.
    pub fn new(d_model: usize, cfg: &MambaConfig) -> Self {
        let d_inner = cfg.expand * d_model;
        let nheads = d_inner / cfg.headdim;
        Self {
            d_model,
            d_inner,
            nheads,
            headdim: cfg.headdim,
            d_state: cfg.d_state,
            ngroups: cfg.ngroups,
            conv_dim: d_inner + 2 * cfg.ngroups * cfg.d_state,
            d_conv: cfg.d_conv,
            chunk_size: cfg.chunk_size,
        }
    }

    /// Width of `in_proj`'s output: 2·d_inner + 2·G·N + H.
    pub fn in_proj_dim(&self) -> usize {
        2 * self.d_inner + 2 * self.ngroups * self.d_state + self.nheads
    }

    /// Exact parameter count of the module.
    pub fn parameter_count(&self) -> usize {
        self.d_model * self.in_proj_dim()
            + self.conv_dim * (self.d_conv + 1)
            + 3 * self.nheads
            + self.d_inner
            + self.d_inner * self.d_model
    }
}

/// One `Mamba2` module (full-sequence forward, no inference cache: every request is a whole
/// sequence, so no conv/SSM state needs to be carried between calls).
#[derive(Clone, Debug)]
pub struct Mamba2 {
    dims: Mamba2Dims,
    in_proj: Linear,
    conv_w: Tensor, // [d_conv, conv_dim] (tap-major, for the shifted-slice conv)
    conv_b: Tensor, // [conv_dim]
    dt_bias: Tensor,
    a_log: Tensor,
    d: Tensor,
    norm_w: Tensor,
    out_proj: Linear,
    /// `in_proj` and `out_proj` packed for the block kernels, and the host pass's parameters
    /// (inference only; see [`Mamba2::pack_projections`]).
    packed: Option<Arc<Packed>>,
}

/// What [`Mamba2::pack_projections`] prepares once, at load.
#[derive(Debug)]
struct Packed {
    in_proj: PackedLinear,
    out_proj: PackedLinear,
    host: HostParams,
}

/// The parameters of the host pass as f32 slices: the conv taps `[K][conv_dim]`, `A = −exp(A_log)`.
#[derive(Debug)]
struct HostParams {
    conv_w: Vec<f32>,
    conv_b: Vec<f32>,
    dt_bias: Vec<f32>,
    a: Vec<f32>,
    d: Vec<f32>,
    norm_w: Vec<f32>,
}

impl Mamba2 {
    /// Loads the module's parameters under `vb` (mamba_ssm names).
    pub fn new(d_model: usize, cfg: &MambaConfig, vb: VarBuilder) -> Result<Self> {
        let dims = Mamba2Dims::new(d_model, cfg);
        let in_proj = Linear::new(d_model, dims.in_proj_dim(), false, vb.pp("in_proj"))?;
        let cb = 1.0 / (dims.d_conv as f64).sqrt();
        let conv_w =
            vb.get_with_hints((dims.conv_dim, 1, dims.d_conv), "conv1d.weight", Init::Uniform { lo: -cb, up: cb })?;
        let conv_b = vb.get_with_hints(dims.conv_dim, "conv1d.bias", Init::Uniform { lo: -cb, up: cb })?;
        let dt_bias = vb.get_with_hints(dims.nheads, "dt_bias", Init::Const(-4.0))?;
        let a_log = vb.get_with_hints(dims.nheads, "A_log", Init::Const(1.0))?;
        let d = vb.get_with_hints(dims.nheads, "D", Init::Const(1.0))?;
        let norm_w = vb.get_with_hints(dims.d_inner, "norm.weight", Init::Const(1.0))?;
        let out_proj = Linear::new(dims.d_inner, d_model, false, vb.pp("out_proj"))?;
        // [conv_dim, 1, K] -> [K, conv_dim]: each row is one broadcastable tap. A transpose
        // view only; no arithmetic happens at build time.
        let conv_w = conv_w.squeeze(1)?.t()?;
        Ok(Self { dims, in_proj, conv_w, conv_b, dt_bias, a_log, d, norm_w, out_proj, packed: None })
    }

    /// Runs the inference projections on the block kernels at `precision` (`None`: candle's
    /// matmul). Training never uses them.
    pub fn pack_projections(&mut self, precision: Option<Precision>) -> Result<()> {
        self.packed = match precision {
            None => None,
            Some(p) => Some(Arc::new(Packed {
                in_proj: PackedLinear::from_linear(&self.in_proj, p)?,
                out_proj: PackedLinear::from_linear(&self.out_proj, p)?,
                host: self.host_params()?,
            })),
        };
        Ok(())
    }

    /// The module's sizes.
    pub fn dims(&self) -> &Mamba2Dims {
        &self.dims
    }

    /// Inference over `u`: `[B, L, d_model]` → `[B, L, d_model]`. On f32 inputs the conv, the
    /// recurrence, the gate and the norm run as one host pass ([`Mamba2::forward_scan`]);
    /// otherwise the chunked SSD.
    pub fn forward(&self, u: &Tensor) -> Result<Tensor> {
        self.forward_t(u, false)
    }

    /// Forward in training (`train`: the differentiable chunked SSD and norm) or inference
    /// mode. Mamba2 has no dropout, so the two compute the same values.
    pub fn forward_t(&self, u: &Tensor, train: bool) -> Result<Tensor> {
        if !train && u.dtype() == DType::F32 {
            return self.forward_scan(u);
        }
        self.forward_impl(u, false, train)
    }

    /// The chunked-SSD forward (the differentiable form training runs), at inference.
    pub fn forward_ssd(&self, u: &Tensor) -> Result<Tensor> {
        self.forward_impl(u, false, false)
    }

    /// Inference with the recurrence on the host in f32, parallel over blocks of 16 channels: the projections
    /// run on the block kernels once packed (candle's matmul before), everything between them
    /// is one pass over plain slices.
    pub fn forward_scan(&self, u: &Tensor) -> Result<Tensor> {
        let (b, l, d_model) = u.dims3()?;
        let y = self.forward_host(&u.flatten_all()?.to_vec1::<f32>()?, b, l)?;
        Tensor::from_vec(y, (b, l, d_model), u.device())
    }

    /// [`Mamba2::forward_scan`] on host rows: `u` is `[b, l, d_model]` row-major, and so is the result.
    pub fn forward_host(&self, u: &[f32], b: usize, l: usize) -> Result<Vec<f32>> {
        use crate::kernels::math;
        use rayon::prelude::*;
        let Mamba2Dims { d_model, d_inner, nheads, headdim, d_state, ngroups, conv_dim, d_conv, .. } = self.dims;
        if u.len() != b * l * d_model {
            candle_core::bail!("mamba2 input has {} values, want {b}·{l}·{d_model}", u.len());
        }
        let in_dim = self.dims.in_proj_dim();
        let dev = candle_core::Device::Cpu;
        let zxbcdt = match &self.packed {
            Some(p) => p.in_proj.forward(u, b * l),
            None => {
                let t = Tensor::from_slice(u, (b, l, d_model), &dev)?;
                self.in_proj.forward(&t)?.flatten_all()?.to_vec1::<f32>()?
            }
        };
        let computed;
        let hp = match &self.packed {
            Some(p) => &p.host,
            None => {
                computed = self.host_params()?;
                &computed
            }
        };
        let mut y = vec![0f32; b * l * d_inner];
        let gsize = d_inner / ngroups;
        let per_group = gsize.div_ceil(LANES);
        let mut xbc = vec![0f32; l * conv_dim];
        let mut dt = vec![0f32; l * nheads];
        let mut decay = vec![0f32; l * nheads];
        let mut yb = vec![0f32; ngroups * per_group * l * LANES];
        for bi in 0..b {
            let rows = &zxbcdt[bi * l * in_dim..(bi + 1) * l * in_dim];
            // Per token: the causal depthwise conv (K taps, left zero padding) + bias + SiLU over
            // [x | B | C], and the heads' step sizes and decays.
            xbc.par_chunks_mut(conv_dim)
                .zip(dt.par_chunks_mut(nheads))
                .zip(decay.par_chunks_mut(nheads))
                .enumerate()
                .for_each(|(t, ((out, dtr), der))| {
                    out.copy_from_slice(&hp.conv_b);
                    for k in 0..d_conv {
                        // Tap k reads step t − (K − 1) + k.
                        let Some(src_t) = (t + k).checked_sub(d_conv - 1) else { continue };
                        let src = &rows[src_t * in_dim + d_inner..src_t * in_dim + d_inner + conv_dim];
                        math::mul_acc(out, src, &hp.conv_w[k * conv_dim..(k + 1) * conv_dim]);
                    }
                    math::silu_inplace(out);
                    let raw = &rows[t * in_dim + d_inner + conv_dim..t * in_dim + d_inner + conv_dim + nheads];
                    math::dt_decay(raw, &hp.dt_bias, &hp.a, dtr, der);
                });
            // The recurrence on blocks of 16 channels within one group (see `kernels::scan`):
            // yb[block][t][lane].
            yb.par_chunks_mut(l * LANES).enumerate().for_each(|(blk, out)| {
                let (g, j) = (blk / per_group, blk % per_group);
                let c0 = g * gsize + j * LANES;
                let mut block = crate::kernels::scan::ScanBlock {
                    xbc: &xbc,
                    stride: conv_dim,
                    x_off: c0,
                    width: LANES.min(gsize - j * LANES),
                    b_off: d_inner + g * d_state,
                    c_off: d_inner + ngroups * d_state + g * d_state,
                    dt: &dt,
                    dt_stride: nheads,
                    decay: &decay,
                    dt_cols: [0; LANES],
                    d: [0.0; LANES],
                    n: d_state,
                };
                for lane in 0..block.width {
                    let h = (c0 + lane) / headdim;
                    (block.dt_cols[lane], block.d[lane]) = (h, hp.d[h]);
                }
                let mut state = vec![0f32; d_state * LANES];
                crate::kernels::scan::scan_block(&block, l, &mut state, out);
            });
            // Gate with SiLU(z), then RMSNorm per group of d_inner / G, times the norm weight.
            y[bi * l * d_inner..(bi + 1) * l * d_inner].par_chunks_mut(d_inner).enumerate().for_each(|(t, out)| {
                let z = &rows[t * in_dim..t * in_dim + d_inner];
                for (g, og) in out.chunks_exact_mut(gsize).enumerate() {
                    for (j, o) in og.chunks_mut(LANES).enumerate() {
                        let blk = g * per_group + j;
                        o.copy_from_slice(&yb[(blk * l + t) * LANES..][..o.len()]);
                    }
                    let span = g * gsize..(g + 1) * gsize;
                    math::gate_rms_norm(og, &z[span.clone()], &hp.norm_w[span], 1e-5);
                }
            });
        }
        match &self.packed {
            Some(p) => Ok(p.out_proj.forward(&y, b * l)),
            None => {
                self.out_proj.forward(&Tensor::from_vec(y, (b, l, d_inner), &dev)?)?.flatten_all()?.to_vec1::<f32>()
            }
        }
    }

    /// The parameters the host pass reads, as plain f32 slices.
    fn host_params(&self) -> Result<HostParams> {
        let vec = |t: &Tensor| -> Result<Vec<f32>> { t.contiguous()?.flatten_all()?.to_vec1::<f32>() };
        Ok(HostParams {
            conv_w: vec(&self.conv_w)?,
            conv_b: vec(&self.conv_b)?,
            dt_bias: vec(&self.dt_bias)?,
            a: vec(&self.a_log)?.iter().map(|v| -v.exp()).collect(),
            d: vec(&self.d)?,
            norm_w: vec(&self.norm_w)?,
        })
    }

    /// The same forward with the sequential recurrence instead of SSD (reference; slow,
    /// computed in f64 on the host, not differentiable).
    pub fn forward_reference(&self, u: &Tensor) -> Result<Tensor> {
        self.forward_impl(u, true, false)
    }

    fn forward_impl(&self, u: &Tensor, reference: bool, train: bool) -> Result<Tensor> {
        let Mamba2Dims { d_inner, nheads, headdim, d_state, ngroups, conv_dim, d_conv, .. } = self.dims;
        let (b, l, _) = u.dims3()?;
        let zxbcdt = self.in_proj.forward(u)?;
        let z = zxbcdt.narrow(2, 0, d_inner)?;
        let xbc = zxbcdt.narrow(2, d_inner, conv_dim)?;
        let dt = zxbcdt.narrow(2, d_inner + conv_dim, nheads)?;

        // Causal depthwise conv: left-pad K-1 zero steps and sum K shifted slices times one tap
        // each (candle's grouped conv1d would run conv_dim separate kernels).
        let xp = xbc.pad_with_zeros(1, d_conv - 1, 0)?;
        let mut acc = xp.narrow(1, 0, l)?.broadcast_mul(&self.conv_w.get(0)?)?;
        for k in 1..d_conv {
            acc = (acc + xp.narrow(1, k, l)?.broadcast_mul(&self.conv_w.get(k)?)?)?;
        }
        let xbc = candle_nn::ops::silu(&acc.broadcast_add(&self.conv_b)?)?;

        let x = xbc.narrow(2, 0, d_inner)?.reshape((b, l, nheads, headdim))?;
        let bm = xbc.narrow(2, d_inner, ngroups * d_state)?.reshape((b, l, ngroups, d_state))?;
        let cm = xbc.narrow(2, d_inner + ngroups * d_state, ngroups * d_state)?.reshape((b, l, ngroups, d_state))?;
        let dt = softplus(&dt.broadcast_add(&self.dt_bias)?)?;
        let a = self.a_log.exp()?.neg()?;

        let y = if reference {
            let (y, _) = ssd_sequential(&x, &dt, &a, &bm, &cm)?;
            y.to_dtype(u.dtype())?
        } else if train && xbc.dtype() == DType::F32 {
            // Training: the recurrence with its own backward pass (see `ssd_grad`).
            crate::model::ssd_grad::ssd_scan(&xbc, &dt, &a, headdim, ngroups)?
        } else {
            ssd_chunked(&x, &dt, &a, &bm, &cm, self.dims.chunk_size)?.0
        };
        // Skip connection D·x (D per head).
        let y = (y + x.broadcast_mul(&self.d.reshape((1, 1, nheads, 1))?)?)?;
        let y = y.reshape((b, l, d_inner))?;
        // Gated RMSNorm, gate first (norm_before_gate = False), per group of d_inner / G.
        let y = (y * candle_nn::ops::silu(&z)?)?;
        let y = if ngroups == 1 {
            rms_norm_t(&y, &self.norm_w, 1e-5, train)?
        } else {
            let g = d_inner / ngroups;
            let yg = y.reshape((b, l, ngroups, g))?;
            let ms = yg.sqr()?.mean_keepdim(D::Minus1)?;
            let yn = yg.broadcast_div(&(ms + 1e-5)?.sqrt()?)?.reshape((b, l, d_inner))?;
            yn.broadcast_mul(&self.norm_w)?
        };
        self.out_proj.forward(&y)
    }
}

/// The SSM scan `y = SSM(x, dt, A, B, C)` (without the D skip), chunked SSD as in mamba_ssm's
/// `ssd_minimal_discrete`, written as batched matmuls.
///
/// Shapes: `x` `[b, L, h, p]`, `dt` `[b, L, h]` (after softplus), `a` `[h]` (negative),
/// `bm`/`cm` `[b, L, g, n]`. Returns `y` `[b, L, h, p]` and the final state `[b, h, p, n]`.
///
/// The segment sums are formed from cumulative sums kept in f64, so `acum_i − acum_j` does not
/// cancel catastrophically in f32 when the decays are large; everything else is f32.
pub fn ssd_chunked(
    x: &Tensor,
    dt: &Tensor,
    a: &Tensor,
    bm: &Tensor,
    cm: &Tensor,
    chunk_size: usize,
) -> Result<(Tensor, Tensor)> {
    let (b, l, h, p) = x.dims4()?;
    let (_, _, g, n) = bm.dims4()?;
    let hg = h / g;
    let dtype = x.dtype();
    let dev = x.device();
    // Chunk length: never longer than the sequence (chunking is exact, so this only saves work).
    let q = chunk_size.min(l).max(1);
    let c = l.div_ceil(q);
    let lp = c * q;
    let pad = lp - l;
    // Padded steps have dt = 0 (decay 1, no input): outputs before them and the final state
    // are unchanged.
    let (x, dt, bm, cm) = if pad > 0 {
        (
            x.pad_with_zeros(1, 0, pad)?,
            dt.pad_with_zeros(1, 0, pad)?,
            bm.pad_with_zeros(1, 0, pad)?,
            cm.pad_with_zeros(1, 0, pad)?,
        )
    } else {
        (x.clone(), dt.clone(), bm.clone(), cm.clone())
    };

    // Xd = x·dt: [b, c, h, q, p]
    let xd = x.broadcast_mul(&dt.unsqueeze(3)?)?;
    let xd = xd.reshape((b, c, q, h, p))?.permute((0, 1, 3, 2, 4))?.contiguous()?;
    // a = A·dt: [b, c, h, q]; cumulative sum along q in f64.
    let av = dt.broadcast_mul(&a.reshape((1, 1, h))?)?;
    let av = av.reshape((b, c, q, h))?.permute((0, 1, 3, 2))?.contiguous()?;
    let acum = av.to_dtype(DType::F64)?.cumsum(3)?; // [b, c, h, q]
    let acum_last = acum.narrow(3, q - 1, 1)?; // [b, c, h, 1]

    // B, C per chunk: [b, c, g, q, n]
    let bc = bm.reshape((b, c, q, g, n))?.permute((0, 1, 3, 2, 4))?.contiguous()?;
    let cc = cm.reshape((b, c, q, g, n))?.permute((0, 1, 3, 2, 4))?.contiguous()?;

    // 1. Intra-chunk: Lmask[i, j] = exp(acum_i − acum_j) for i ≥ j, else 0.
    let diff = acum.unsqueeze(4)?.broadcast_sub(&acum.unsqueeze(3)?)?.to_dtype(dtype)?; // [b, c, h, q(i), q(j)]
    let upper = causal_neg_inf(q, dtype, dev)?;
    let lmask = diff.broadcast_add(&upper)?.exp()?;
    // G = C·Bᵀ per group: [b, c, g, q, q]
    let gmat = bmm(&cc, &bc.transpose(3, 4)?)?;
    let m = lmask.reshape((b, c, g, hg, q, q))?.broadcast_mul(&gmat.unsqueeze(3)?)?.reshape((b, c, h, q, q))?;
    let y_diag = bmm(&m, &xd)?; // [b, c, h, q, p]

    // 2. Chunk-local end states: state = Σ_j w_j · Xd_jᵀ ⊗ B_j, w_j = exp(acum_last − acum_j).
    let w = acum_last.broadcast_sub(&acum)?.to_dtype(dtype)?.exp()?; // [b, c, h, q]
    let xw = xd.broadcast_mul(&w.unsqueeze(4)?)?; // [b, c, h, q, p]
    // Stack the heads of a group so one matmul per (b, c, g): [b, c, g, hg·p, q] x [b, c, g, q, n]
    let xw = xw.reshape((b, c, g, hg, q, p))?.permute((0, 1, 2, 3, 5, 4))?.reshape((b, c, g, hg * p, q))?;
    let states = bmm(&xw, &bc)?.reshape((b, c, h, p, n))?;

    // 3. Inter-chunk recurrence: S_in(0) = 0, S_in(k+1) = exp(acum_last(k))·S_in(k) + state(k).
    let chunk_decay = acum_last.to_dtype(dtype)?.exp()?; // [b, c, h, 1]
    let mut s = Tensor::zeros((b, h, p, n), dtype, dev)?;
    let mut s_in = Vec::with_capacity(c);
    for k in 0..c {
        s_in.push(s.clone());
        let dk = chunk_decay.narrow(1, k, 1)?.reshape((b, h, 1, 1))?;
        s = (s.broadcast_mul(&dk)? + states.narrow(1, k, 1)?.squeeze(1)?)?;
    }
    let s_in = Tensor::stack(&s_in, 1)?; // [b, c, h, p, n]

    // 4. State -> output: Y_off[i] = exp(acum_i) · C_i · S_inᵀ, one matmul per (b, c, g):
    //    [b, c, g, q, n] x [b, c, g, n, hg·p]
    let st = s_in.reshape((b, c, g, hg, p, n))?.permute((0, 1, 2, 5, 3, 4))?.reshape((b, c, g, n, hg * p))?;
    let y_off = bmm(&cc, &st)?; // [b, c, g, q, hg·p]
    let y_off = y_off.reshape((b, c, g, q, hg, p))?.permute((0, 1, 2, 4, 3, 5))?.reshape((b, c, h, q, p))?;
    let y_off = y_off.broadcast_mul(&acum.to_dtype(dtype)?.exp()?.unsqueeze(4)?)?;

    let y = (y_diag + y_off)?; // [b, c, h, q, p]
    let y = y.permute((0, 1, 3, 2, 4))?.reshape((b, lp, h, p))?;
    let y = if pad > 0 { y.narrow(1, 0, l)? } else { y };
    Ok((y, s))
}

/// Batched matmul over all leading dims, flattened to one batch dim first (candle's matmul
/// rejects the odd strides that size-1 dims can carry after a permute).
fn bmm(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let ad = a.dims().to_vec();
    let bd = b.dims().to_vec();
    let r = ad.len();
    let batch: usize = ad[..r - 2].iter().product();
    let (m, k) = (ad[r - 2], ad[r - 1]);
    let nn = bd[r - 1];
    let a3 = a.contiguous()?.reshape((batch, m, k))?;
    let b3 = b.contiguous()?.reshape((batch, k, nn))?;
    let mut out = ad[..r - 2].to_vec();
    out.push(m);
    out.push(nn);
    a3.matmul(&b3)?.reshape(out)
}

/// `[q, q]` additive mask: 0 on and below the diagonal, −∞ above it.
fn causal_neg_inf(q: usize, dtype: DType, dev: &candle_core::Device) -> Result<Tensor> {
    let v: Vec<f32> = (0..q * q).map(|k| if k % q > k / q { f32::NEG_INFINITY } else { 0.0 }).collect();
    Tensor::from_vec(v, (q, q), dev)?.to_dtype(dtype)
}

/// The plain recurrence (ground truth), in f64 on the host. Per batch `b` and head `h`, with
/// state `S ∈ ℝ^{P×N}` starting at 0: `S ← exp(dt·A)·S + dt·(x ⊗ B)`, `y = S·C`.
/// Same shapes as [`ssd_chunked`]; returns f64 tensors `y` `[b, L, h, p]` and the final state
/// `[b, h, p, n]`.
pub fn ssd_sequential(x: &Tensor, dt: &Tensor, a: &Tensor, bm: &Tensor, cm: &Tensor) -> Result<(Tensor, Tensor)> {
    let (nb, l, h, p) = x.dims4()?;
    let (_, _, g, n) = bm.dims4()?;
    let hg = h / g;
    let f = |t: &Tensor| -> Result<Vec<f64>> { t.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>() };
    let (xv, dtv, av, bv, cv) = (f(x)?, f(dt)?, f(a)?, f(bm)?, f(cm)?);
    let mut y = vec![0f64; nb * l * h * p];
    let mut fin = vec![0f64; nb * h * p * n];
    for bi in 0..nb {
        for hi in 0..h {
            let gi = hi / hg;
            let mut s = vec![0f64; p * n];
            for t in 0..l {
                let dtt = dtv[(bi * l + t) * h + hi];
                let decay = (dtt * av[hi]).exp();
                let xo = ((bi * l + t) * h + hi) * p;
                let bo = ((bi * l + t) * g + gi) * n;
                for pi in 0..p {
                    let xs = dtt * xv[xo + pi];
                    let row = &mut s[pi * n..(pi + 1) * n];
                    let mut acc = 0.0;
                    for ni in 0..n {
                        row[ni] = decay * row[ni] + xs * bv[bo + ni];
                        acc += row[ni] * cv[bo + ni];
                    }
                    y[xo + pi] = acc;
                }
            }
            fin[(bi * h + hi) * p * n..(bi * h + hi + 1) * p * n].copy_from_slice(&s);
        }
    }
    let dev = x.device();
    Ok((Tensor::from_vec(y, (nb, l, h, p), dev)?, Tensor::from_vec(fin, (nb, h, p, n), dev)?))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::weights::Prng;
    use candle_core::Device;

    fn randn(rng: &mut Prng, shape: &[usize], mean: f64, std: f64) -> Tensor {
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|_| (mean + std * rng.normal()) as f32).collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    /// Chunked SSD vs the recurrence at (L, H, P, N, Q): f32 chunked against f64 sequential.
    fn check(l: usize, h: usize, p: usize, n: usize, q: usize, b: usize, seed: u64) {
        let mut rng = Prng::new(seed);
        let x = randn(&mut rng, &[b, l, h, p], 0.0, 1.0);
        let dt = softplus(&randn(&mut rng, &[b, l, h], -4.0, 1.0)).unwrap();
        let a: Vec<f32> = (0..h).map(|_| -(rng.uniform() * 2.77).exp() as f32).collect();
        let a = Tensor::from_vec(a, h, &Device::Cpu).unwrap();
        let bm = randn(&mut rng, &[b, l, 1, n], 0.0, 1.0);
        let cm = randn(&mut rng, &[b, l, 1, n], 0.0, 1.0);
        let (y, s) = ssd_chunked(&x, &dt, &a, &bm, &cm, q).unwrap();
        let (yr, sr) = ssd_sequential(&x, &dt, &a, &bm, &cm).unwrap();
        let yr = yr.to_dtype(DType::F32).unwrap();
        let sr = sr.to_dtype(DType::F32).unwrap();
        let scale = yr.abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
        let err = crate::model::layers::max_abs_diff(&y, &yr).unwrap();
        let serr = crate::model::layers::max_abs_diff(&s, &sr).unwrap();
        eprintln!(
            "SSD L={l} H={h} P={p} N={n} Q={q} B={b}: max |y| {scale:.3}, max abs err y {err:.2e}, final state {serr:.2e}"
        );
        assert!(err <= 2e-5 * scale.max(1.0), "L={l} H={h} P={p} N={n} Q={q}: max err {err} (|y| max {scale})");
        assert!(serr <= 2e-5 * scale.max(1.0), "final state err {serr}");
    }

    #[test]
    fn ssd_matches_recurrence_fusion_stage4_shape() {
        // DRAMA fusion stage 4: 320 tokens, H = 128, P = 8, N = 64, Q = 256 (2 chunks, padded).
        check(320, 128, 8, 64, 256, 1, 1);
    }

    #[test]
    fn ssd_matches_recurrence_decoder_shape() {
        // DRAMA decoder: 31 queries, H = 32, P = 16, N = 64.
        check(31, 32, 16, 64, 256, 2, 2);
    }

    #[test]
    fn ssd_matches_recurrence_many_chunks() {
        check(320, 16, 8, 64, 64, 2, 3);
        check(37, 4, 4, 8, 8, 3, 4);
    }

    #[test]
    fn mamba2_module_chunked_equals_reference() {
        let cfg = MambaConfig { d_state: 16, d_conv: 4, expand: 2, headdim: 8, ngroups: 1, chunk_size: 16 };
        let tensors = crate::model::weights::init_mamba_for_test(32, &cfg, 7).unwrap();
        let vb = VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu);
        let m = Mamba2::new(32, &cfg, vb).unwrap();
        let mut rng = Prng::new(9);
        let u = randn(&mut rng, &[2, 45, 32], 0.0, 1.0);
        let y = m.forward(&u).unwrap();
        let yr = m.forward_reference(&u).unwrap();
        let err = crate::model::layers::max_abs_diff(&y, &yr).unwrap();
        assert!(err < 1e-4, "module err {err}");
        // The differentiable SSD form (training) computes the same values.
        let ys = m.forward_t(&u, true).unwrap();
        let err = crate::model::layers::max_abs_diff(&ys, &yr).unwrap();
        assert!(err < 1e-4, "SSD module err {err}");
        // Causality: changing a later token must not change earlier outputs.
        let u2 = Tensor::cat(&[u.narrow(1, 0, 30).unwrap(), (u.narrow(1, 30, 15).unwrap() * 3.0).unwrap()], 1).unwrap();
        let y2 = m.forward(&u2).unwrap();
        let e2 =
            crate::model::layers::max_abs_diff(&y.narrow(1, 0, 30).unwrap(), &y2.narrow(1, 0, 30).unwrap()).unwrap();
        assert!(e2 < 1e-6, "not causal: {e2}");
    }

    #[test]
    fn mamba2_module_full_drama_dims() {
        // The real fusion (stage 4: d_model 512, 320 tokens) and decoder (256, 31 queries)
        // modules, chunked vs recurrence, including the official chunk length 256.
        for (d, cfg, l) in [
            (512usize, MambaConfig::drama_fusion(), 320usize),
            (512, MambaConfig { chunk_size: 256, ..MambaConfig::drama_fusion() }, 320),
            (256, MambaConfig::drama_decoder(), 31),
        ] {
            let tensors = crate::model::weights::init_mamba_for_test(d, &cfg, 3).unwrap();
            let vb = VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu);
            let m = Mamba2::new(d, &cfg, vb).unwrap();
            let mut rng = Prng::new(4);
            let u = randn(&mut rng, &[1, l, d], 0.0, 1.0);
            let yr = m.forward_reference(&u).unwrap();
            let scale = yr.abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
            for (form, y) in [("scan", m.forward(&u).unwrap()), ("ssd", m.forward_ssd(&u).unwrap())] {
                let err = crate::model::layers::max_abs_diff(&y, &yr).unwrap();
                eprintln!("Mamba2 {form} d={d} L={l} Q={}: max |y| {scale:.3}, max abs err {err:.2e}", cfg.chunk_size);
                assert!(err <= 2e-5 * scale.max(1.0), "{form} d={d} L={l}: {err}");
            }
        }
    }

    #[test]
    fn mamba2_parameter_counts() {
        assert_eq!(Mamba2Dims::new(256, &MambaConfig::drama_decoder()).parameter_count(), 437_984);
        // Fusion: 6.25C² + 140.75C + 640
        for c in [64usize, 128, 256, 512] {
            let n = Mamba2Dims::new(c, &MambaConfig::drama_fusion()).parameter_count();
            assert_eq!(n as f64, 6.25 * (c * c) as f64 + 140.75 * c as f64 + 640.0);
        }
    }
}
