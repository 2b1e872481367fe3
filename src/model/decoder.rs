//! The query decoder: torch `nn.TransformerDecoder` of `nn.TransformerDecoderLayer`s
//! (TransFuser) or DRAMA's `MTransformerDecoderLayer` (Mamba-2 in place of self-attention),
//! post-norm, ReLU FFN, no final norm. Names: `layers.{i}.{self_attn | _mamba2,
//! multihead_attn, linear1, linear2, norm1, norm2, norm3}`; the attentions use torch MHA's
//! packed `in_proj_weight` `[3D, D]` (rows q, k, v) / `in_proj_bias` and `out_proj`.
//!
//! Feature state dropout lives here too: in training mode only, each BEV key is masked with
//! probability `bev_dropout` and the status key with `status_dropout` (per sample, per forward,
//! the same mask in every layer), as a `memory_key_padding_mask`, i.e. an additive −∞ on the
//! cross-attention logits. At inference it is a no-op.

use std::sync::Arc;

use candle_core::{DType, Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

use crate::model::config::{DecoderKind, FsdConfig, ModelConfig};
use crate::model::layers::{HostNorm, LayerNorm, Linear, attention, layer_norm};
use crate::model::mamba2::Mamba2;
use crate::model::nhwc::{PackedLinear, Precision};

/// An attention's projections packed for the block kernels (inference only).
#[derive(Debug)]
struct PackedMha {
    q: PackedLinear,
    kv: PackedLinear,
    qkv: PackedLinear,
    out: PackedLinear,
}

/// torch `nn.MultiheadAttention` (batch_first, bias, no dropout at the configured rate 0).
#[derive(Clone, Debug)]
pub struct MultiheadAttention {
    w_q: Tensor,
    w_kv: Tensor,
    b_q: Tensor,
    b_kv: Tensor,
    w_qkv: Tensor,
    b_qkv: Tensor,
    out_proj: Linear,
    n_head: usize,
    packed: Option<Arc<PackedMha>>,
}

impl MultiheadAttention {
    /// Loads `in_proj_weight`, `in_proj_bias`, `out_proj.{weight,bias}` under `vb`.
    pub fn new(d: usize, n_head: usize, vb: VarBuilder) -> Result<Self> {
        // torch: xavier_uniform_ on in_proj_weight, zero biases.
        let xb = (6.0 / (d + 3 * d) as f64).sqrt();
        let w = vb.get_with_hints((3 * d, d), "in_proj_weight", Init::Uniform { lo: -xb, up: xb })?;
        let b = vb.get_with_hints(3 * d, "in_proj_bias", Init::Const(0.0))?;
        let out_proj = Linear::new(d, d, true, vb.pp("out_proj"))?;
        Ok(Self {
            w_q: w.narrow(0, 0, d)?,
            w_kv: w.narrow(0, d, 2 * d)?,
            b_q: b.narrow(0, 0, d)?,
            b_kv: b.narrow(0, d, 2 * d)?,
            w_qkv: w,
            b_qkv: b,
            out_proj,
            n_head,
            packed: None,
        })
    }

    /// Packs the projections for the block kernels at `precision` (`None`: candle's matmul).
    fn pack(&mut self, precision: Option<Precision>) -> Result<()> {
        self.packed = match precision {
            None => None,
            Some(p) => {
                let lin = |w: &Tensor, b: &Tensor| -> Result<PackedLinear> {
                    let (n, k) = w.dims2()?;
                    let wv = w.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
                    Ok(PackedLinear::new(&wv, (n, k), Some(&b.to_vec1::<f32>()?), p))
                };
                Some(Arc::new(PackedMha {
                    q: lin(&self.w_q, &self.b_q)?,
                    kv: lin(&self.w_kv, &self.b_kv)?,
                    qkv: lin(&self.w_qkv, &self.b_qkv)?,
                    out: PackedLinear::from_linear(&self.out_proj, p)?,
                }))
            }
        };
        Ok(())
    }

    /// The packed projections, at inference only.
    fn packed(&self, train: bool) -> Option<&PackedMha> {
        if train { None } else { self.packed.as_deref() }
    }

    /// Self-attention at inference on host rows `x` `[b·t, d]` (packed only).
    fn self_host(&self, p: &PackedMha, x: &[f32], b: usize, t: usize) -> Vec<f32> {
        let d = p.out.out_dim();
        let qkv = p.qkv.forward(x, b * t);
        let y = attention_host(&qkv, 3 * d, 0, &qkv, 3 * d, d, 2 * d, b, t, t, d, self.n_head);
        p.out.forward(&y, b * t)
    }

    /// Cross-attention at inference: queries from `x` `[b·tq, d]`, keys and values from `mem`
    /// `[b·tk, d]` (packed only; no mask, feature state dropout being a training-only mask).
    fn cross_host(&self, p: &PackedMha, x: &[f32], mem: &[f32], b: usize, tq: usize, tk: usize) -> Vec<f32> {
        let d = p.out.out_dim();
        let q = p.q.forward(x, b * tq);
        let kv = p.kv.forward(mem, b * tk);
        let y = attention_host(&q, d, 0, &kv, 2 * d, 0, d, b, tq, tk, d, self.n_head);
        p.out.forward(&y, b * tq)
    }

    fn proj(x: &Tensor, w: &Tensor, b: &Tensor) -> Result<Tensor> {
        let (bs, t, d) = x.dims3()?;
        x.reshape((bs * t, d))?.matmul(&w.t()?)?.broadcast_add(b)?.reshape((bs, t, ()))
    }

    /// Self-attention (one packed projection).
    pub fn forward_self(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let d = x.dim(2)?;
        let packed = self.packed(train);
        let qkv = match packed {
            Some(p) => p.qkv.forward_tensor(x)?,
            None => Self::proj(x, &self.w_qkv, &self.b_qkv)?,
        };
        let (q, k, v) = (qkv.narrow(2, 0, d)?, qkv.narrow(2, d, d)?, qkv.narrow(2, 2 * d, d)?);
        let y = attention(&q, &k, &v, self.n_head, None, 0.0, train)?;
        match packed {
            Some(p) => p.out.forward_tensor(&y),
            None => self.out_proj.forward(&y),
        }
    }

    /// Cross-attention of `x` on `mem`, with an optional additive key mask `[B, 1, 1, Tk]`.
    pub fn forward_cross(&self, x: &Tensor, mem: &Tensor, mask: Option<&Tensor>, train: bool) -> Result<Tensor> {
        let d = x.dim(2)?;
        let packed = self.packed(train);
        let (q, kv) = match packed {
            Some(p) => (p.q.forward_tensor(x)?, p.kv.forward_tensor(mem)?),
            None => (Self::proj(x, &self.w_q, &self.b_q)?, Self::proj(mem, &self.w_kv, &self.b_kv)?),
        };
        let (k, v) = (kv.narrow(2, 0, d)?, kv.narrow(2, d, d)?);
        let y = attention(&q, &k, &v, self.n_head, mask, 0.0, train)?;
        match packed {
            Some(p) => p.out.forward_tensor(&y),
            None => self.out_proj.forward(&y),
        }
    }
}

/// Scaled dot-product attention on host rows, as [`attention`] computes it at inference: per
/// batch and head, `softmax(q·kᵀ / √hd)·v`. Row `r` of `q` holds the query at column `q_off`
/// (row length `q_stride`); rows of `kv` hold the key at `k_off` and the value at `v_off`.
/// Returns `[b·tq, d]`.
#[allow(clippy::too_many_arguments)]
fn attention_host(
    q: &[f32],
    q_stride: usize,
    q_off: usize,
    kv: &[f32],
    kv_stride: usize,
    k_off: usize,
    v_off: usize,
    b: usize,
    tq: usize,
    tk: usize,
    d: usize,
    n_head: usize,
) -> Vec<f32> {
    use rayon::prelude::*;
    let hd = d / n_head;
    let scale = 1.0 / (hd as f32).sqrt();
    // One task per (batch, head): [tq, hd] each, scattered back into rows afterwards.
    let mut heads = vec![0f32; b * n_head * tq * hd];
    heads.par_chunks_mut(tq * hd).enumerate().for_each(|(bh, out)| {
        let (bi, h) = (bh / n_head, bh % n_head);
        let mut scores = vec![0f32; tk];
        for (i, o) in out.chunks_exact_mut(hd).enumerate() {
            let qr = &q[(bi * tq + i) * q_stride + q_off + h * hd..][..hd];
            for (j, sc) in scores.iter_mut().enumerate() {
                let kr = &kv[(bi * tk + j) * kv_stride + k_off + h * hd..][..hd];
                *sc = qr.iter().zip(kr).map(|(a, b)| a * b).sum::<f32>() * scale;
            }
            let m = scores.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let mut sum = 0f32;
            for sc in scores.iter_mut() {
                *sc = (*sc - m).exp();
                sum += *sc;
            }
            o.fill(0.0);
            for (j, &w) in scores.iter().enumerate() {
                let vr = &kv[(bi * tk + j) * kv_stride + v_off + h * hd..][..hd];
                for (acc, &v) in o.iter_mut().zip(vr) {
                    *acc += w * v;
                }
            }
            let inv = 1.0 / sum;
            o.iter_mut().for_each(|v| *v *= inv);
        }
    });
    let mut y = vec![0f32; b * tq * d];
    y.par_chunks_mut(d).enumerate().for_each(|(r, row)| {
        let (bi, i) = (r / tq, r % tq);
        for (h, dst) in row.chunks_exact_mut(hd).enumerate() {
            dst.copy_from_slice(&heads[((bi * n_head + h) * tq + i) * hd..][..hd]);
        }
    });
    y
}

/// `x ← LayerNorm(x + r)` row by row (the decoder's post-norm residual), on host rows of width `d`.
fn add_norm_host(x: &mut [f32], r: &[f32], norm: &HostNorm) {
    use rayon::prelude::*;
    let d = norm.0.len();
    x.par_chunks_mut(d).zip(r.par_chunks(d)).for_each(|(row, add)| {
        row.iter_mut().zip(add).for_each(|(v, a)| *v += a);
        crate::kernels::math::layer_norm(row, &norm.0, &norm.1, norm.2);
    });
}

#[derive(Clone, Debug)]
enum SelfMixer {
    Attn(MultiheadAttention),
    Mamba(Box<Mamba2>),
}

/// One post-norm decoder layer: `x = LN1(x + Mix(x))`, `x = LN2(x + CrossAttn(x, mem))`,
/// `x = LN3(x + FFN(x))`.
#[derive(Clone, Debug)]
pub struct DecoderLayer {
    mixer: SelfMixer,
    cross: MultiheadAttention,
    linear1: Linear,
    linear2: Linear,
    norm1: LayerNorm,
    norm2: LayerNorm,
    norm3: LayerNorm,
    /// `linear1` and `linear2` packed for the block kernels (inference only).
    packed_ffn: Option<Arc<(PackedLinear, PackedLinear)>>,
    /// norm1..3 as host values, for [`DecoderLayer::forward_host`] (set with the packing).
    host_norms: Option<Arc<[HostNorm; 3]>>,
}

impl DecoderLayer {
    fn new(cfg: &ModelConfig, vb: VarBuilder) -> Result<Self> {
        let d = cfg.tf_d_model;
        let mixer = match cfg.decoder {
            DecoderKind::Transformer => {
                SelfMixer::Attn(MultiheadAttention::new(d, cfg.tf_num_head, vb.pp("self_attn"))?)
            }
            DecoderKind::MambaTransformer => {
                SelfMixer::Mamba(Box::new(Mamba2::new(d, &cfg.decoder_mamba, vb.pp("_mamba2"))?))
            }
        };
        Ok(Self {
            mixer,
            cross: MultiheadAttention::new(d, cfg.tf_num_head, vb.pp("multihead_attn"))?,
            linear1: Linear::new(d, cfg.tf_d_ffn, true, vb.pp("linear1"))?,
            linear2: Linear::new(cfg.tf_d_ffn, d, true, vb.pp("linear2"))?,
            norm1: layer_norm(d, 1e-5, vb.pp("norm1"))?,
            norm2: layer_norm(d, 1e-5, vb.pp("norm2"))?,
            norm3: layer_norm(d, 1e-5, vb.pp("norm3"))?,
            packed_ffn: None,
            host_norms: None,
        })
    }

    fn pack(&mut self, precision: Option<Precision>) -> Result<()> {
        match &mut self.mixer {
            SelfMixer::Attn(a) => a.pack(precision)?,
            SelfMixer::Mamba(m) => m.pack_projections(precision)?,
        }
        self.cross.pack(precision)?;
        self.packed_ffn = match precision {
            None => None,
            Some(p) => Some(Arc::new((
                PackedLinear::from_linear(&self.linear1, p)?,
                PackedLinear::from_linear(&self.linear2, p)?,
            ))),
        };
        self.host_norms = match precision {
            None => None,
            Some(_) => {
                Some(Arc::new([self.norm1.host_params()?, self.norm2.host_params()?, self.norm3.host_params()?]))
            }
        };
        Ok(())
    }

    /// Whether [`DecoderLayer::forward_host`] can run: one `pack` call sets every part it reads.
    fn host_ready(&self) -> bool {
        self.host_norms.is_some()
    }

    /// The layer at inference on host rows (`x` `[b·tq, d]`, `mem` `[b·tk, d]`), once packed.
    fn forward_host(&self, x: &mut [f32], mem: &[f32], b: usize, tq: usize, tk: usize) -> Result<()> {
        let (Some(ffn), Some(norms), Some(cross)) = (&self.packed_ffn, &self.host_norms, self.cross.packed(false))
        else {
            candle_core::bail!("decoder layer is not packed for the host pass");
        };
        let m = match &self.mixer {
            SelfMixer::Attn(a) => {
                let Some(p) = a.packed(false) else { candle_core::bail!("self-attention is not packed") };
                a.self_host(p, x, b, tq)
            }
            SelfMixer::Mamba(mb) => mb.forward_host(x, b, tq)?,
        };
        add_norm_host(x, &m, &norms[0]);
        let c = self.cross.cross_host(cross, x, mem, b, tq, tk);
        add_norm_host(x, &c, &norms[1]);
        let mut h = ffn.0.forward(x, b * tq);
        h.iter_mut().for_each(|v| *v = v.max(0.0));
        let f = ffn.1.forward(&h, b * tq);
        add_norm_host(x, &f, &norms[2]);
        Ok(())
    }

    fn forward(&self, x: &Tensor, mem: &Tensor, mask: Option<&Tensor>, train: bool) -> Result<Tensor> {
        let m = match &self.mixer {
            SelfMixer::Attn(a) => a.forward_self(x, train)?,
            SelfMixer::Mamba(mb) => mb.forward_t(x, train)?,
        };
        let x = self.norm1.forward_t(&(x + m)?, train)?;
        let x = self.norm2.forward_t(&(&x + self.cross.forward_cross(&x, mem, mask, train)?)?, train)?;
        let f = match (&self.packed_ffn, train) {
            (Some(p), false) => p.1.forward_tensor(&p.0.forward_tensor(&x)?.relu()?)?,
            _ => self.linear2.forward(&self.linear1.forward(&x)?.relu()?)?,
        };
        self.norm3.forward_t(&(x + f)?, train)
    }
}

/// The decoder stack plus the feature-state-dropout settings.
#[derive(Clone, Debug)]
pub struct Decoder {
    layers: Vec<DecoderLayer>,
    fsd: Option<FsdConfig>,
}

impl Decoder {
    /// Loads `layers.{0..n}` under `vb` (`_tf_decoder`).
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> Result<Self> {
        let layers =
            (0..cfg.tf_num_layers).map(|i| DecoderLayer::new(cfg, vb.pp("layers").pp(i))).collect::<Result<_>>()?;
        Ok(Self { layers, fsd: cfg.fsd.clone() })
    }

    /// Packs every layer's projections for the block kernels at `precision` (`None`: candle's
    /// matmul). Training always runs the candle layers.
    pub fn pack(&mut self, precision: Option<Precision>) -> Result<()> {
        self.layers.iter_mut().try_for_each(|l| l.pack(precision))
    }

    /// The FSD key mask `[B, 1, 1, T]` (0 or −∞) for `t_bev` BEV tokens plus the status token,
    /// drawn only when `train` and FSD is configured.
    pub fn fsd_mask(&self, b: usize, t_bev: usize, train: bool, dev: &candle_core::Device) -> Result<Option<Tensor>> {
        let Some(fsd) = (if train { self.fsd.as_ref() } else { None }) else {
            return Ok(None);
        };
        let bev = crate::model::rng::uniform((b, t_bev), dev)?.lt(fsd.bev_dropout)?;
        let st = crate::model::rng::uniform((b, 1), dev)?.lt(fsd.status_dropout)?;
        let masked = Tensor::cat(&[bev, st], 1)?; // u8, 1 = masked
        let ninf = Tensor::full(f32::NEG_INFINITY, (b, t_bev + 1), dev)?;
        let zero = Tensor::zeros((b, t_bev + 1), DType::F32, dev)?;
        Ok(Some(masked.where_cond(&ninf, &zero)?.reshape((b, 1, 1, t_bev + 1))?))
    }

    /// Runs the layers on `query` `[B, Q, D]` with memory `mem` `[B, T, D]` (dropout is 0 in
    /// the official config, so `train` only selects differentiable kernels).
    pub fn forward(&self, query: &Tensor, mem: &Tensor, mask: Option<&Tensor>, train: bool) -> Result<Tensor> {
        // Inference on packed layers: every layer on host rows, no candle op between them.
        if !train && mask.is_none() && self.layers.iter().all(DecoderLayer::host_ready) {
            let ((b, tq, d), (_, tk, _)) = (query.dims3()?, mem.dims3()?);
            let mut x = query.flatten_all()?.to_vec1::<f32>()?;
            let m = mem.flatten_all()?.to_vec1::<f32>()?;
            for l in &self.layers {
                l.forward_host(&mut x, &m, b, tq, tk)?;
            }
            return Tensor::from_vec(x, (b, tq, d), query.device());
        }
        let mut x = query.clone();
        for l in &self.layers {
            x = l.forward(&x, mem, mask, train)?;
        }
        Ok(x)
    }
}
