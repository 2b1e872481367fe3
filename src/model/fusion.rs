//! The four TransFuser fusion stages (GPT or DRAMA's Mamba fusion), the channel-mapping 1×1
//! convs and the BEV FPN. Names follow `TransfuserBackbone`: `transformers.{i}.{pos_emb,
//! blocks..., ln_f}`, `lidar_channel_to_img.{i}`, `img_channel_to_lidar.{i}`, `c5_conv`,
//! `up_conv5`, `up_conv4`.

use std::sync::Arc;

use candle_core::{Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

use crate::model::config::{FusionKind, ModelConfig};
use crate::model::layers::{Conv2d, HostNorm, LayerNorm, Linear, attention, dropout, layer_norm, resize_bilinear};
use crate::model::mamba2::Mamba2;
use crate::model::nhwc::PackedLinear;

/// TransFuser's `SelfAttention`: separate `key`, `query`, `value` and `proj` Linears.
#[derive(Clone, Debug)]
struct GptSelfAttention {
    key: Linear,
    query: Linear,
    value: Linear,
    proj: Linear,
    n_head: usize,
    attn_pdrop: f32,
    resid_pdrop: f32,
}

/// A pre-norm GPT block: `x += Attn(LN1 x)`, `x += MLP(LN2 x)` (MLP: C → 4C → ReLU → C).
#[derive(Clone, Debug)]
struct GptBlock {
    ln1: LayerNorm,
    ln2: LayerNorm,
    attn: GptSelfAttention,
    mlp0: Linear,
    mlp2: Linear,
    /// The block's inference parameters for the block kernels and the host pass.
    packed: Option<Arc<GptPacked>>,
}

/// A GPT block packed for inference: query, key and value as one `[3C, C]` layer (one GEMM, the
/// rows `[q | k | v]` that [`crate::model::nhwc::self_attention`] reads), the output projection, the
/// MLP and both norms as host values.
#[derive(Debug)]
struct GptPacked {
    qkv: PackedLinear,
    proj: PackedLinear,
    mlp0: PackedLinear,
    mlp2: PackedLinear,
    ln1: HostNorm,
    ln2: HostNorm,
}

impl GptBlock {
    fn new(c: usize, cfg: &ModelConfig, vb: VarBuilder) -> Result<Self> {
        let va = vb.pp("attn");
        Ok(Self {
            ln1: layer_norm(c, 1e-5, vb.pp("ln1"))?,
            ln2: layer_norm(c, 1e-5, vb.pp("ln2"))?,
            attn: GptSelfAttention {
                key: Linear::new(c, c, true, va.pp("key"))?,
                query: Linear::new(c, c, true, va.pp("query"))?,
                value: Linear::new(c, c, true, va.pp("value"))?,
                proj: Linear::new(c, c, true, va.pp("proj"))?,
                n_head: cfg.gpt_n_head,
                attn_pdrop: cfg.attn_pdrop,
                resid_pdrop: cfg.resid_pdrop,
            },
            mlp0: Linear::new(c, cfg.gpt_block_exp * c, true, vb.pp("mlp.0"))?,
            mlp2: Linear::new(cfg.gpt_block_exp * c, c, true, vb.pp("mlp.2"))?,
            packed: None,
        })
    }

    fn pack(&mut self, precision: Option<crate::model::Precision>) -> Result<()> {
        self.packed = match precision {
            None => None,
            Some(p) => {
                let a = &self.attn;
                let c = a.query.weight().dim(1)?;
                let (mut w, mut bias) = (Vec::with_capacity(3 * c * c), Vec::with_capacity(3 * c));
                for l in [&a.query, &a.key, &a.value] {
                    w.extend(l.weight().flatten_all()?.to_vec1::<f32>()?);
                    match l.bias() {
                        Some(b) => bias.extend(b.to_vec1::<f32>()?),
                        None => bias.extend(std::iter::repeat_n(0f32, c)),
                    }
                }
                let f = |l: &Linear| PackedLinear::from_linear(l, p);
                Some(Arc::new(GptPacked {
                    qkv: PackedLinear::new(&w, (3 * c, c), Some(&bias), p),
                    proj: f(&a.proj)?,
                    mlp0: f(&self.mlp0)?,
                    mlp2: f(&self.mlp2)?,
                    ln1: self.ln1.host_params()?,
                    ln2: self.ln2.host_params()?,
                }))
            }
        };
        Ok(())
    }

    /// The block at inference on host rows `x` `[b·t, C]` (packed only), in place.
    fn forward_host(&self, x: &mut [f32], b: usize, t: usize) -> Result<()> {
        use rayon::prelude::*;
        let Some(p) = &self.packed else { candle_core::bail!("GPT block is not packed for the host pass") };
        let (rows, c) = (b * t, x.len() / (b * t).max(1));
        let norm = |x: &[f32], (w, bias, eps): &HostNorm| {
            let mut h = x.to_vec();
            h.par_chunks_mut(c).for_each(|row| crate::kernels::math::layer_norm(row, w, bias, *eps));
            h
        };
        let add = |x: &mut [f32], y: &[f32]| x.par_iter_mut().zip(y).for_each(|(a, &v)| *a += v);
        let qkv = p.qkv.forward(&norm(x, &p.ln1), rows);
        let y = crate::model::nhwc::self_attention(&qkv, b, t, c, self.attn.n_head);
        add(x, &p.proj.forward(&y, rows));
        let mut h = p.mlp0.forward(&norm(x, &p.ln2), rows);
        h.par_iter_mut().for_each(|v| *v = v.max(0.0));
        add(x, &p.mlp2.forward(&h, rows));
        Ok(())
    }

    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let a = &self.attn;
        let h = self.ln1.forward_t(x, train)?;
        // Eval runs the packed layers when there are any; training always the candle ones.
        if let (Some(p), false) = (&self.packed, train) {
            let c = x.dim(2)?;
            let qkv = p.qkv.forward_tensor(&h)?;
            let (q, k, v) = (qkv.narrow(2, 0, c)?, qkv.narrow(2, c, c)?, qkv.narrow(2, 2 * c, c)?);
            let x = (x + p.proj.forward_tensor(&attention(&q, &k, &v, a.n_head, None, 0.0, false)?)?)?;
            let h = self.ln2.forward_t(&x, false)?;
            return x + p.mlp2.forward_tensor(&p.mlp0.forward_tensor(&h)?.relu()?)?;
        }
        let y = attention(
            &a.query.forward(&h)?,
            &a.key.forward(&h)?,
            &a.value.forward(&h)?,
            a.n_head,
            None,
            a.attn_pdrop,
            train,
        )?;
        let y = dropout(&a.proj.forward(&y)?, a.resid_pdrop, train)?;
        let x = (x + y)?;
        let h = self.ln2.forward_t(&x, train)?;
        let h = self.mlp2.forward(&self.mlp0.forward(&h)?.relu()?)?;
        x + dropout(&h, a.resid_pdrop, train)?
    }
}

/// What [`FusionStage::mix_host`] reads, prepared once at load: the channel maps as packed dense
/// layers, the positional embedding `[T, C]` and `ln_f`.
#[derive(Debug)]
struct HostStage {
    lidar_to_img: PackedLinear,
    img_to_lidar: PackedLinear,
    pos_emb: Vec<f32>,
    ln_f: crate::model::layers::HostNorm,
}

/// The token mixer of one fusion stage.
#[derive(Clone, Debug)]
enum Mixer {
    Gpt(Vec<GptBlock>),
    Mamba(Box<Mamba2>),
}

/// One fusion stage: pool both branches to the anchors, map LiDAR channels to image channels,
/// tokenise (image row-major, then LiDAR), add the positional embedding, dropout, mix, LayerNorm,
/// split, map channels back, upsample bilinearly and add as residuals.
#[derive(Clone, Debug)]
pub struct FusionStage {
    /// The stage's inference parameters as host buffers, once packed (see [`FusionStage::mix_host`]).
    host: Option<Arc<HostStage>>,
    pos_emb: Tensor, // [1, T, C]
    mixer: Mixer,
    ln_f: LayerNorm,
    lidar_to_img: Conv2d,
    img_to_lidar: Conv2d,
    img_anchors: (usize, usize),
    lidar_anchors: (usize, usize),
    embd_pdrop: f32,
}

impl FusionStage {
    /// Stage `i` with image width `c_img` and LiDAR width `c_lidar`. `vb` is the backbone's
    /// builder (`_backbone`).
    pub fn new(i: usize, c_img: usize, c_lidar: usize, cfg: &ModelConfig, vb: &VarBuilder) -> Result<Self> {
        let vt = vb.pp("transformers").pp(i);
        let t = cfg.n_fusion_tokens();
        let c = c_img;
        let pos_emb = vt.get_with_hints((1, t, c), "pos_emb", Init::Const(0.0))?;
        let mixer = match cfg.fusion {
            FusionKind::Gpt => Mixer::Gpt(
                (0..cfg.gpt_n_layer).map(|j| GptBlock::new(c, cfg, vt.pp("blocks").pp(j))).collect::<Result<_>>()?,
            ),
            FusionKind::Mamba => Mixer::Mamba(Box::new(Mamba2::new(c, &cfg.fusion_mamba, vt.pp("blocks"))?)),
        };
        let ln_f = layer_norm(c, 1e-5, vt.pp("ln_f"))?;
        let lidar_to_img = Conv2d::new(c_lidar, c_img, 1, 1, 0, true, vb.pp("lidar_channel_to_img").pp(i))?;
        let img_to_lidar = Conv2d::new(c_img, c_lidar, 1, 1, 0, true, vb.pp("img_channel_to_lidar").pp(i))?;
        Ok(Self {
            host: None,
            pos_emb,
            mixer,
            ln_f,
            lidar_to_img,
            img_to_lidar,
            img_anchors: cfg.img_anchors,
            lidar_anchors: cfg.lidar_anchors,
            embd_pdrop: cfg.embd_pdrop,
        })
    }

    /// Packs the mixer's projections for the block kernels (`None`: candle's matmul), and the rest of
    /// the stage, for [`FusionStage::mix_host`].
    pub fn pack_mixer(&mut self, precision: Option<crate::model::Precision>) -> Result<()> {
        self.host = None;
        match &mut self.mixer {
            Mixer::Mamba(m) => m.pack_projections(precision)?,
            Mixer::Gpt(blocks) => blocks.iter_mut().try_for_each(|b| b.pack(precision))?,
        }
        if let Some(p) = precision {
            self.host = Some(Arc::new(HostStage {
                lidar_to_img: self.lidar_to_img.pack_pointwise(p)?,
                img_to_lidar: self.img_to_lidar.pack_pointwise(p)?,
                pos_emb: self.pos_emb.flatten_all()?.to_vec1::<f32>()?,
                ln_f: self.ln_f.host_params()?,
            }));
        }
        Ok(())
    }

    /// [`FusionStage::mix`] at inference on host buffers, for a packed stage (`None` otherwise):
    /// `img` is the pooled image map `[B, iv, ih, C]` and `lidar` the pooled LiDAR
    /// map `[B, lv, lh, Cl]`, both NHWC; the residuals come back in the same layouts. NHWC rows
    /// are the tokens in TransFuser's order (row-major), so no permutes are needed.
    pub fn mix_host(&self, img: &[f32], lidar: &[f32], b: usize) -> Result<Option<(Vec<f32>, Vec<f32>)>> {
        use rayon::prelude::*;
        let Some(hs) = &self.host else { return Ok(None) };
        let (ti, tl) = (self.img_anchors.0 * self.img_anchors.1, self.lidar_anchors.0 * self.lidar_anchors.1);
        let (c, cl, t) = (hs.lidar_to_img.out_dim(), hs.img_to_lidar.out_dim(), ti + tl);
        if img.len() != b * ti * c || lidar.len() != b * tl * cl {
            candle_core::bail!(
                "fusion stage: pooled maps of {} and {} values, want {b}·{ti}·{c} and {b}·{tl}·{cl}",
                img.len(),
                lidar.len()
            );
        }
        let lidar_emb = hs.lidar_to_img.forward(lidar, b * tl);
        let mut x = vec![0f32; b * t * c];
        x.par_chunks_mut(c).enumerate().for_each(|(r, row)| {
            let (bi, tok) = (r / t, r % t);
            let src =
                if tok < ti { &img[(bi * ti + tok) * c..][..c] } else { &lidar_emb[(bi * tl + tok - ti) * c..][..c] };
            for ((o, &v), &p) in row.iter_mut().zip(src).zip(&hs.pos_emb[tok * c..(tok + 1) * c]) {
                *o = v + p;
            }
        });
        let mut x = match &self.mixer {
            Mixer::Mamba(m) => m.forward_host(&x, b, t)?,
            Mixer::Gpt(blocks) => {
                for blk in blocks {
                    blk.forward_host(&mut x, b, t)?;
                }
                x
            }
        };
        let (w, bias, eps) = &hs.ln_f;
        x.par_chunks_mut(c).for_each(|row| crate::kernels::math::layer_norm(row, w, bias, *eps));
        let (mut img_out, mut lidar_tok) = (Vec::with_capacity(b * ti * c), Vec::with_capacity(b * tl * c));
        for seq in x.chunks_exact(t * c) {
            img_out.extend_from_slice(&seq[..ti * c]);
            lidar_tok.extend_from_slice(&seq[ti * c..]);
        }
        Ok(Some((img_out, hs.img_to_lidar.forward(&lidar_tok, b * tl))))
    }

    /// The fusion anchors: image `(rows, cols)` and LiDAR `(rows, cols)`.
    pub fn anchors(&self) -> ((usize, usize), (usize, usize)) {
        (self.img_anchors, self.lidar_anchors)
    }

    /// Fuses `image` `[B, C, Hi, Wi]` and `lidar` `[B, Cl, Hl, Wl]`; returns both updated.
    pub fn forward_t(&self, image: &Tensor, lidar: &Tensor, train: bool) -> Result<(Tensor, Tensor)> {
        let (_, _, hi, wi) = image.dims4()?;
        let (_, _, hl, wl) = lidar.dims4()?;
        let (iv, ih) = self.img_anchors;
        let (lv, lh) = self.lidar_anchors;
        // Adaptive average pooling; the sizes divide exactly, so kernel = stride.
        let (img_out, lidar_out) = self.mix(&avg_pool_to(image, iv, ih)?, &avg_pool_to(lidar, lv, lh)?, train)?;
        let img_up = resize_bilinear(&img_out, hi, wi)?;
        let lidar_up = resize_bilinear(&lidar_out, hl, wl)?;
        Ok(((image + img_up)?, (lidar + lidar_up)?))
    }

    /// The stage on pooled maps: image `[B, C, iv, ih]` and LiDAR `[B, Cl, lv, lh]` at the
    /// anchors in, the residuals to upsample and add (same shapes) out.
    pub fn mix(&self, img_emb: &Tensor, lidar_pooled: &Tensor, train: bool) -> Result<(Tensor, Tensor)> {
        let (b, c, iv, ih) = img_emb.dims4()?;
        let (_, _, lv, lh) = lidar_pooled.dims4()?;
        let lidar_emb = self.lidar_to_img.forward(lidar_pooled)?;
        let ti = iv * ih;
        let tl = lv * lh;
        let img_tok = img_emb.permute((0, 2, 3, 1))?.reshape((b, ti, c))?;
        let lidar_tok = lidar_emb.permute((0, 2, 3, 1))?.reshape((b, tl, c))?;
        let tokens = Tensor::cat(&[img_tok, lidar_tok], 1)?;
        let mut x = dropout(&tokens.broadcast_add(&self.pos_emb)?, self.embd_pdrop, train)?;
        match &self.mixer {
            Mixer::Gpt(blocks) => {
                for blk in blocks {
                    x = blk.forward_t(&x, train)?;
                }
            }
            Mixer::Mamba(m) => x = m.forward_t(&x, train)?,
        }
        let x = self.ln_f.forward_t(&x, train)?;
        let img_out = x.narrow(1, 0, ti)?.reshape((b, iv, ih, c))?.permute((0, 3, 1, 2))?.contiguous()?;
        let lidar_out = x.narrow(1, ti, tl)?.reshape((b, lv, lh, c))?.permute((0, 3, 1, 2))?.contiguous()?;
        let lidar_out = self.img_to_lidar.forward(&lidar_out)?;
        Ok((img_out, lidar_out))
    }
}

/// `nn.AdaptiveAvgPool2d((h, w))` when the input size is a multiple of `(h, w)`.
fn avg_pool_to(x: &Tensor, h: usize, w: usize) -> Result<Tensor> {
    let (_, _, hi, wi) = x.dims4()?;
    let (kh, kw) = (hi / h, wi / w);
    if kh == 1 && kw == 1 {
        return Ok(x.clone());
    }
    x.avg_pool2d_with_stride((kh, kw), (kh, kw))
}

/// The BEV FPN (top-down): `p5 = ReLU(c5_conv x)`, `p4 = ReLU(up_conv5(up×2 p5))`,
/// `p3 = ReLU(up_conv4(resize p4 to (H/4, W/4)))`.
#[derive(Clone, Debug)]
pub struct Fpn {
    c5_conv: Conv2d,
    up_conv5: Conv2d,
    up_conv4: Conv2d,
    up_factor: usize,
    out_hw: (usize, usize),
}

impl Fpn {
    /// Loads `c5_conv`, `up_conv5`, `up_conv4` under the backbone's `vb`.
    pub fn new(cfg: &ModelConfig, vb: &VarBuilder) -> Result<Self> {
        let ch = cfg.bev_features_channels;
        Ok(Self {
            c5_conv: Conv2d::new(cfg.resnet_channels[3], ch, 1, 1, 0, true, vb.pp("c5_conv"))?,
            up_conv5: Conv2d::new(ch, ch, 3, 1, 1, true, vb.pp("up_conv5"))?,
            up_conv4: Conv2d::new(ch, ch, 3, 1, 1, true, vb.pp("up_conv4"))?,
            up_factor: cfg.bev_upsample_factor,
            out_hw: (cfg.lidar_height / cfg.bev_down_sample_factor, cfg.lidar_width / cfg.bev_down_sample_factor),
        })
    }

    /// `[B, 512, 8, 8]` → `[B, 64, 64, 64]` at full size.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let p5 = self.c5_conv.forward(x)?.relu()?;
        let (_, _, h, w) = p5.dims4()?;
        let p4 = self.up_conv5.forward(&resize_bilinear(&p5, h * self.up_factor, w * self.up_factor)?)?.relu()?;
        self.up_conv4.forward(&resize_bilinear(&p4, self.out_hw.0, self.out_hw.1)?)?.relu()
    }
}
