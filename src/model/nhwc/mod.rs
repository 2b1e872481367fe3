//! The NHWC inference path of the two ResNet trunks (`--conv-backend nhwc`, the default).
//!
//! Activations stay NHWC from the stem to layer4, in zero-bordered buffers ([`Act`]) whose
//! channel count is padded to a multiple of 32. Every convolution is then a sum of shifted
//! GEMMs over that buffer (no im2col; only the 7×7 stem gathers its rows), run as 32 × 32
//! blocks by [`crate::kernels`], with bias, residual and ReLU applied to each block while it
//! is in cache and written straight into the next layer's buffer. BatchNorm is folded and the
//! weights are packed once, when the trunks are built. Pooling to the fusion anchors and the
//! bilinear upsampling of the fused residuals run in the same layout, so the only layout
//! changes are the network's inputs (NCHW → NHWC) and the final LiDAR feature (NHWC → NCHW,
//! 8 × 8 pixels).
//!
//! Two precisions ([`Precision`]): `fp32` (AMX on split bf16 pairs, or AVX-512 FMAs; equal to
//! the candle path to rounding) and
//! `bf16` (bf16 weights and activations, f32 accumulation on AMX tiles). The candle path
//! ([`ConvBackend::Candle`]) remains for training and for bisecting.

mod act;
mod attention;
mod conv;
mod linear;
mod msc;
mod ops;
mod trunk;

#[cfg(test)]
mod tests;

use std::{fmt, str::FromStr};

pub use act::{Act, ActPool, AlignedBuf};
pub use attention::self_attention;
pub use conv::PackedConv;
pub use linear::PackedLinear;
pub use msc::FastMsc;
pub use ops::{add_upsampled, avg_pool_to, maxpool_3x3_s2};
pub use trunk::{FastResNet, FastTrunks, TrunkPair};

use crate::kernels::{self, Bf16, BlockA, Isa, MB, NB};

/// Numeric precision of the NHWC trunks.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// f32 weights and activations (AVX-512 when available).
    #[default]
    Fp32,
    /// bf16 weights and activations with f32 accumulation, on AMX tiles. Falls back to fp32
    /// (with a log line) where the CPU or kernel has no AMX.
    Bf16,
}

impl Precision {
    /// The name used by flags, metrics and `GetModelInfo`.
    pub fn name(self) -> &'static str {
        match self {
            Precision::Fp32 => "fp32",
            Precision::Bf16 => "bf16",
        }
    }
}

impl fmt::Display for Precision {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Precision {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "fp32" | "f32" => Ok(Precision::Fp32),
            "bf16" => Ok(Precision::Bf16),
            _ => Err(format!("unknown precision {s:?} (expected fp32 or bf16)")),
        }
    }
}

/// Which implementation runs the trunk convolutions at inference.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ConvBackend {
    /// This module's NHWC path.
    #[default]
    Nhwc,
    /// candle's `conv2d` on NCHW tensors (the differentiable path training uses).
    Candle,
}

impl ConvBackend {
    /// The name used by flags and reports.
    pub fn name(self) -> &'static str {
        match self {
            ConvBackend::Nhwc => "nhwc",
            ConvBackend::Candle => "candle",
        }
    }
}

impl fmt::Display for ConvBackend {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for ConvBackend {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "nhwc" => Ok(ConvBackend::Nhwc),
            "candle" => Ok(ConvBackend::Candle),
            _ => Err(format!("unknown conv backend {s:?} (expected nhwc or candle)")),
        }
    }
}

/// How the fp32 trunks run their 3×3 stride-1 convolutions (`--conv3x3`, `DRAMA_CONV3X3`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Conv3x3 {
    /// Winograd's form where the fp32 kernel is an FMA kernel (AVX-512, AVX2, plain Rust); the
    /// direct form on the split AMX kernel, whose tiles are faster than the FMAs it would trade them for.
    #[default]
    Auto,
    /// The shifted GEMMs over the zero-bordered input (9 taps per output block).
    Direct,
    /// Winograd's F(2×2, 3×3): 2.25 times fewer multiplies, on the FMA kernels (on an AMX machine
    /// too, where it replaces the split kernel for those layers).
    Winograd,
}

impl Conv3x3 {
    /// The name used by flags and reports.
    pub fn name(self) -> &'static str {
        match self {
            Conv3x3::Auto => "auto",
            Conv3x3::Direct => "direct",
            Conv3x3::Winograd => "winograd",
        }
    }
}

impl fmt::Display for Conv3x3 {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Conv3x3 {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "auto" => Ok(Conv3x3::Auto),
            "direct" => Ok(Conv3x3::Direct),
            "winograd" => Ok(Conv3x3::Winograd),
            _ => Err(format!("unknown 3x3 convolution form {s:?} (expected auto, direct or winograd)")),
        }
    }
}

static CONV3X3: std::sync::OnceLock<Conv3x3> = std::sync::OnceLock::new();

/// Fixes the form of the fp32 3×3 convolutions for this process (models built afterwards pack for
/// it) and returns it. The first call decides; a later call asking for another logs a warning.
pub fn select_conv3x3(want: Conv3x3) -> Conv3x3 {
    let chosen = *CONV3X3.get_or_init(|| want);
    if chosen != want {
        tracing::warn!(chosen = chosen.name(), requested = want.name(), "the 3x3 convolution form was already chosen");
    }
    chosen
}

/// The form [`select_conv3x3`] fixed, else the one `DRAMA_CONV3X3` names, else [`Conv3x3::Auto`].
pub fn conv3x3() -> Conv3x3 {
    if let Some(&c) = CONV3X3.get() {
        return c;
    }
    let want = match std::env::var("DRAMA_CONV3X3") {
        Ok(v) => v.parse().unwrap_or_else(|e: String| {
            tracing::warn!("DRAMA_CONV3X3: {e}; using auto");
            Conv3x3::Auto
        }),
        Err(_) => Conv3x3::Auto,
    };
    select_conv3x3(want)
}

/// Whether fp32 trunks on kernel `isa` run their 3×3 stride-1 convolutions in the Winograd form.
pub fn winograd_for(isa: Isa) -> bool {
    match conv3x3() {
        Conv3x3::Direct => false,
        Conv3x3::Winograd => true,
        Conv3x3::Auto => isa != Isa::AmxBf16x3,
    }
}

/// An element type of the NHWC path, with its kernels.
pub trait Elem: Copy + Default + PartialEq + Send + Sync + fmt::Debug + 'static {
    /// The precision this element type realises.
    const PRECISION: Precision;
    /// Rounds from f32.
    fn from_f32(v: f32) -> Self;
    /// Widens to f32.
    fn to_f32(self) -> f32;
    /// Packs weights `[taps][k][n]` into kernel panels.
    fn pack(w: &[f32], taps: usize, k: usize, n: usize) -> Vec<Self>;
    /// One 32 × 32 block (see [`kernels::BlockA`]).
    fn block(isa: Isa, a: &BlockA<'_, Self>, panel: &[Self], acc: &mut [f32; MB * NB]);
    /// Bias + residual + optional ReLU for one output row of a block.
    fn epilogue(acc: &[f32], bias: &[f32], res: Option<&[Self]>, relu: bool, out: &mut [Self]);
    /// `dst[i] ← src[i]` where `src[i] > dst[i]` (a max-pool step; NaN never replaces a value).
    fn max_assign(dst: &mut [Self], src: &[Self]);
    /// The values as f32, where they are (the Winograd form runs on f32 only).
    fn as_f32(s: &[Self]) -> Option<&[f32]> {
        let _ = s;
        None
    }
    /// Splits runs of `run` values into bf16 pairs for [`kernels::split_block`]
    /// (see [`kernels::split_f32`]; a bf16 value splits into itself and zero).
    fn split(src: &[Self], run: usize, dst: &mut [Bf16]) {
        for (s, d) in src.chunks_exact(run).zip(dst.chunks_exact_mut(2 * run)) {
            let (hi, lo) = d.split_at_mut(run);
            for ((v, h), l) in s.iter().zip(hi).zip(lo) {
                (*h, *l) = kernels::split_one(v.to_f32());
            }
        }
    }
}

impl Elem for f32 {
    const PRECISION: Precision = Precision::Fp32;
    #[inline(always)]
    fn from_f32(v: f32) -> Self {
        v
    }
    #[inline(always)]
    fn to_f32(self) -> f32 {
        self
    }
    fn pack(w: &[f32], taps: usize, k: usize, n: usize) -> Vec<Self> {
        kernels::pack_f32(w, taps, k, n)
    }
    fn block(isa: Isa, a: &BlockA<'_, Self>, panel: &[Self], acc: &mut [f32; MB * NB]) {
        kernels::f32_block(isa, a, panel, acc)
    }
    fn epilogue(acc: &[f32], bias: &[f32], res: Option<&[Self]>, relu: bool, out: &mut [Self]) {
        kernels::epilogue_f32(acc, bias, res, relu, out)
    }
    fn max_assign(dst: &mut [Self], src: &[Self]) {
        kernels::math::max_assign_f32(dst, src)
    }
    fn split(src: &[Self], run: usize, dst: &mut [Bf16]) {
        kernels::split_f32(src, run, dst)
    }
    fn as_f32(s: &[Self]) -> Option<&[f32]> {
        Some(s)
    }
}

impl Elem for Bf16 {
    const PRECISION: Precision = Precision::Bf16;
    #[inline(always)]
    fn from_f32(v: f32) -> Self {
        Bf16::from_f32(v)
    }
    #[inline(always)]
    fn to_f32(self) -> f32 {
        Bf16::to_f32(self)
    }
    fn pack(w: &[f32], taps: usize, k: usize, n: usize) -> Vec<Self> {
        kernels::pack_bf16(w, taps, k, n)
    }
    fn block(isa: Isa, a: &BlockA<'_, Self>, panel: &[Self], acc: &mut [f32; MB * NB]) {
        kernels::bf16_block(isa, a, panel, acc)
    }
    fn epilogue(acc: &[f32], bias: &[f32], res: Option<&[Self]>, relu: bool, out: &mut [Self]) {
        kernels::epilogue_bf16(acc, bias, res, relu, out)
    }
    fn max_assign(dst: &mut [Self], src: &[Self]) {
        kernels::math::max_assign_bf16(dst, src)
    }
}

/// Rounds `c` up to the channel granularity of the NHWC buffers.
pub(crate) fn padded_channels(c: usize) -> usize {
    c.div_ceil(kernels::K_ALIGN) * kernels::K_ALIGN
}
