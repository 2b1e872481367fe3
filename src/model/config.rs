//! One configuration struct for every network variant, with the named variants of the paper's
//! ablation (Table 3) and small test configurations of the same code.

use anyhow::{Result, bail};
use serde::{Deserialize, Serialize};

/// Settings of one `mamba_ssm.Mamba2` module (the fields that matter for its shapes and maths;
/// `d_model` comes from where it is used).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MambaConfig {
    /// SSM state size N.
    pub d_state: usize,
    /// Width of the causal depthwise conv over time.
    pub d_conv: usize,
    /// d_inner = expand · d_model.
    pub expand: usize,
    /// Head dimension P; heads H = d_inner / P.
    pub headdim: usize,
    /// Number of B/C groups G.
    pub ngroups: usize,
    /// SSD chunk length Q. The scan's result does not depend on it (chunking is exact; only
    /// rounding differs, see the SSD-vs-recurrence tests), only its cost: mamba_ssm's GPU
    /// kernel uses 256; on the CPU 64 is 3–4× faster for the 320 fusion tokens (5 chunks, no
    /// padding) because the per-chunk Q×Q decay matrices shrink.
    pub chunk_size: usize,
}

impl MambaConfig {
    /// DRAMA's fusion Mamba: `Mamba2(d_state=64, d_conv=4, expand=2, headdim=8)` (ngroups 1),
    /// scanned in chunks of 64 (see [`MambaConfig::chunk_size`]).
    pub fn drama_fusion() -> Self {
        Self { d_state: 64, d_conv: 4, expand: 2, headdim: 8, ngroups: 1, chunk_size: 64 }
    }
    /// DRAMA's decoder Mamba: `Mamba2(d_model=256, d_state=64, d_conv=4, expand=2, headdim=16)`
    /// (31 queries: one chunk).
    pub fn drama_decoder() -> Self {
        Self { d_state: 64, d_conv: 4, expand: 2, headdim: 16, ngroups: 1, chunk_size: 64 }
    }
}

/// What fuses the image and LiDAR tokens at each of the four stages.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FusionKind {
    /// TransFuser's GPT: `n_layer` pre-norm transformer blocks.
    Gpt,
    /// DRAMA's Mamba fusion: one Mamba-2 per stage in place of the blocks.
    Mamba,
}

/// Decoder layer type.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DecoderKind {
    /// torch `nn.TransformerDecoderLayer` (self-attention, cross-attention, FFN; post-norm).
    Transformer,
    /// DRAMA's Mamba-Transformer layer: Mamba-2 in place of self-attention.
    MambaTransformer,
}

/// Feature state dropout (training only): key-padding masks on the decoder's keys/values.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FsdConfig {
    /// Probability of masking each BEV token (official `bev_dropout`).
    pub bev_dropout: f32,
    /// Probability of masking the status token (official `status_dropout`).
    pub status_dropout: f32,
}

/// Multi-scale convolution. **A reconstruction**: the released DRAMA code has no MSC; the
/// project-page figure shows Conv@5, Conv@7, Conv@9 summed then an MLP, after the stem, on
/// both branches. See `msc.rs` for the exact form and how its size was fitted.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MscConfig {
    /// Depthwise kernel sizes (summed).
    pub kernels: Vec<usize>,
    /// Hidden width of the per-pixel MLP (C → hidden → C).
    pub mlp_hidden: usize,
}

/// The whole network's configuration. Defaults are NAVSIM TransFuser's / DRAMA's; every width
/// and resolution is a field so that small configurations of the same code serve tests.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    /// Variant name this config was made from (informational).
    pub variant: String,
    /// Camera input height (256).
    pub camera_height: usize,
    /// Camera input width (1024).
    pub camera_width: usize,
    /// LiDAR raster channels (1).
    pub lidar_channels: usize,
    /// LiDAR raster height (256).
    pub lidar_height: usize,
    /// LiDAR raster width (256).
    pub lidar_width: usize,
    /// ResNet stem width (64).
    pub stem_channels: usize,
    /// BasicBlocks per stage ([3, 4, 6, 3] for ResNet34).
    pub resnet_layers: [usize; 4],
    /// Stage widths ([64, 128, 256, 512]).
    pub resnet_channels: [usize; 4],
    /// Image anchors (vertical, horizontal): 8 × 32.
    pub img_anchors: (usize, usize),
    /// LiDAR anchors: 8 × 8.
    pub lidar_anchors: (usize, usize),
    /// Fusion type.
    pub fusion: FusionKind,
    /// GPT blocks per stage (2).
    pub gpt_n_layer: usize,
    /// GPT heads (4).
    pub gpt_n_head: usize,
    /// GPT MLP expansion (4).
    pub gpt_block_exp: usize,
    /// Embedding dropout after the positional embedding (0.1).
    pub embd_pdrop: f32,
    /// GPT residual dropout (0.1).
    pub resid_pdrop: f32,
    /// GPT attention dropout (0.1).
    pub attn_pdrop: f32,
    /// Fusion Mamba settings (used when `fusion` is `Mamba`).
    pub fusion_mamba: MambaConfig,
    /// BEV FPN channels (64).
    pub bev_features_channels: usize,
    /// FPN first upsampling factor (2).
    pub bev_upsample_factor: usize,
    /// FPN output = LiDAR resolution / this (4).
    pub bev_down_sample_factor: usize,
    /// Decoder width (256).
    pub tf_d_model: usize,
    /// Decoder FFN width (1024).
    pub tf_d_ffn: usize,
    /// Decoder layers (3).
    pub tf_num_layers: usize,
    /// Decoder heads (8).
    pub tf_num_head: usize,
    /// Decoder type.
    pub decoder: DecoderKind,
    /// Decoder Mamba settings (used for `MambaTransformer`).
    pub decoder_mamba: MambaConfig,
    /// Feature state dropout, `None` = off.
    pub fsd: Option<FsdConfig>,
    /// Multi-scale convolution (reconstruction), `None` = off (as in the released code).
    pub msc: Option<MscConfig>,
    /// Agent boxes (30).
    pub num_bounding_boxes: usize,
    /// Trajectory poses (8).
    pub num_poses: usize,
    /// BEV semantic classes (7).
    pub num_bev_classes: usize,
    /// Status vector length (8: command one-hot 4, velocity 2, acceleration 2).
    pub status_dim: usize,
}

const VARIANTS: &[&str] = &["transfuser", "t-msc", "t-mf", "t-fsd", "t-mt", "drama", "drama-msc"];

impl ModelConfig {
    /// NAVSIM TransFuser at full size.
    pub fn transfuser() -> Self {
        Self {
            variant: "transfuser".into(),
            camera_height: 256,
            camera_width: 1024,
            lidar_channels: 1,
            lidar_height: 256,
            lidar_width: 256,
            stem_channels: 64,
            resnet_layers: [3, 4, 6, 3],
            resnet_channels: [64, 128, 256, 512],
            img_anchors: (8, 32),
            lidar_anchors: (8, 8),
            fusion: FusionKind::Gpt,
            gpt_n_layer: 2,
            gpt_n_head: 4,
            gpt_block_exp: 4,
            embd_pdrop: 0.1,
            resid_pdrop: 0.1,
            attn_pdrop: 0.1,
            fusion_mamba: MambaConfig::drama_fusion(),
            bev_features_channels: 64,
            bev_upsample_factor: 2,
            bev_down_sample_factor: 4,
            tf_d_model: 256,
            tf_d_ffn: 1024,
            tf_num_layers: 3,
            tf_num_head: 8,
            decoder: DecoderKind::Transformer,
            decoder_mamba: MambaConfig::drama_decoder(),
            fsd: None,
            msc: None,
            num_bounding_boxes: 30,
            num_poses: 8,
            num_bev_classes: 7,
            status_dim: 8,
        }
    }

    /// The reconstructed MSC (see `msc.rs`): kernels 5/7/9, MLP hidden 704.
    pub fn default_msc() -> MscConfig {
        MscConfig { kernels: vec![5, 7, 9], mlp_hidden: 704 }
    }

    /// Official FSD rates (bev 0.1, status 0.5).
    pub fn default_fsd() -> FsdConfig {
        FsdConfig { bev_dropout: 0.1, status_dropout: 0.5 }
    }

    /// Applies a variant's switches (MSC / MF / FSD / MT) to `self`, keeping sizes.
    pub fn with_variant(mut self, name: &str) -> Result<Self> {
        let (msc, mf, fsd, mt) = match name {
            "transfuser" => (false, false, false, false),
            "t-msc" => (true, false, false, false),
            "t-mf" => (false, true, false, false),
            "t-fsd" => (false, false, true, false),
            "t-mt" => (false, false, false, true),
            "drama" => (false, true, true, true),
            "drama-msc" => (true, true, true, true),
            other => bail!("unknown model variant {other:?}; known: {}", VARIANTS.join(", ")),
        };
        self.variant = name.to_string();
        self.msc = msc.then(Self::default_msc);
        self.fusion = if mf { FusionKind::Mamba } else { FusionKind::Gpt };
        self.fsd = fsd.then(Self::default_fsd);
        self.decoder = if mt { DecoderKind::MambaTransformer } else { DecoderKind::Transformer };
        Ok(self)
    }

    /// A full-size variant by name: `transfuser`, `t-msc`, `t-mf`, `t-fsd`, `t-mt`, `drama`
    /// (= the released official code: MF + FSD + MT, no MSC), `drama-msc`.
    pub fn variant(name: &str) -> Result<Self> {
        Self::transfuser().with_variant(name)
    }

    /// The variant names [`ModelConfig::variant`] accepts.
    pub fn variant_names() -> &'static [&'static str] {
        VARIANTS
    }

    /// A tiny configuration of the same code for fast tests (camera 64×256, LiDAR 64×64,
    /// channels 8/16/32/64, one block per stage, decoder width 32, BEV map 32×64), with the
    /// switches of variant `name`. SSD chunk 8 so that the fusion scan spans several chunks.
    pub fn small(name: &str) -> Result<Self> {
        let mut c = Self::transfuser();
        c.camera_height = 64;
        c.camera_width = 256;
        c.lidar_height = 64;
        c.lidar_width = 64;
        c.stem_channels = 8;
        c.resnet_layers = [1, 1, 1, 1];
        c.resnet_channels = [8, 16, 32, 64];
        c.img_anchors = (2, 8);
        c.lidar_anchors = (2, 2);
        c.bev_features_channels = 16;
        c.tf_d_model = 32;
        c.tf_d_ffn = 64;
        c.tf_num_head = 4;
        c.fusion_mamba = MambaConfig { d_state: 8, d_conv: 4, expand: 2, headdim: 4, ngroups: 1, chunk_size: 8 };
        c.decoder_mamba = MambaConfig { d_state: 8, d_conv: 4, expand: 2, headdim: 8, ngroups: 1, chunk_size: 16 };
        let mut c = c.with_variant(name)?;
        if let Some(m) = &mut c.msc {
            m.mlp_hidden = 32;
        }
        Ok(c)
    }

    /// Number of fusion tokens: image anchors then LiDAR anchors (320 at full size).
    pub fn n_fusion_tokens(&self) -> usize {
        self.img_anchors.0 * self.img_anchors.1 + self.lidar_anchors.0 * self.lidar_anchors.1
    }

    /// BEV tokens fed to the decoder: the final LiDAR map, (H/32)·(W/32) (64 at full size).
    pub fn n_bev_tokens(&self) -> usize {
        (self.lidar_height / 32) * (self.lidar_width / 32)
    }

    /// Decoder queries: 1 trajectory + boxes (31).
    pub fn n_queries(&self) -> usize {
        1 + self.num_bounding_boxes
    }

    /// BEV semantic map size (H/2, W): (128, 256) at full size.
    pub fn bev_semantic_size(&self) -> (usize, usize) {
        (self.lidar_height / 2, self.lidar_width)
    }

    /// Checks the divisibility constraints the architecture relies on.
    pub fn validate(&self) -> Result<()> {
        let chk =
            |ok: bool, what: &str| -> Result<()> { if ok { Ok(()) } else { bail!("invalid model config: {what}") } };
        chk(
            self.camera_height.is_multiple_of(32) && self.camera_width.is_multiple_of(32),
            "camera size must be a multiple of 32",
        )?;
        chk(
            self.lidar_height.is_multiple_of(32) && self.lidar_width.is_multiple_of(32),
            "LiDAR size must be a multiple of 32",
        )?;
        for s in 0..4 {
            let r = 4 << s;
            chk(
                (self.camera_height / r).is_multiple_of(self.img_anchors.0)
                    && (self.camera_width / r).is_multiple_of(self.img_anchors.1),
                "image stage sizes must be multiples of the image anchors",
            )?;
            chk(
                (self.lidar_height / r).is_multiple_of(self.lidar_anchors.0)
                    && (self.lidar_width / r).is_multiple_of(self.lidar_anchors.1),
                "LiDAR stage sizes must be multiples of the LiDAR anchors",
            )?;
            let c = self.resnet_channels[s];
            chk(c.is_multiple_of(self.gpt_n_head), "GPT heads must divide the stage width")?;
            chk(
                (c * self.fusion_mamba.expand).is_multiple_of(self.fusion_mamba.headdim),
                "fusion headdim must divide d_inner",
            )?;
        }
        chk(self.tf_d_model.is_multiple_of(self.tf_num_head), "decoder heads must divide d_model")?;
        if let Some(msc) = &self.msc {
            chk(
                !msc.kernels.is_empty() && msc.kernels.iter().all(|k| k % 2 == 1) && msc.mlp_hidden > 0,
                "MSC needs at least one odd kernel size and a non-zero MLP width",
            )?;
        }
        chk(
            (self.tf_d_model * self.decoder_mamba.expand).is_multiple_of(self.decoder_mamba.headdim),
            "decoder headdim must divide d_inner",
        )?;
        Ok(())
    }
}
