//! CPU compute kernels behind the NHWC convolution path (`model::nhwc`).
//!
//! Every trunk convolution reduces to one operation, a **block GEMM**: a 32 × 32 tile of
//! output (32 output pixels × 32 output channels) accumulated in f32 over a list of taps, each
//! tap a 32-row slice of the input read at a fixed offset (the shifted-GEMM form of a
//! convolution, see [`BlockA`]). This module owns that operation in three implementations,
//! chosen at run time from the CPU:
//!
//! * [`Isa::Amx`]: bf16 inputs, f32 accumulation on AMX tiles (`tdpbf16ps`), in [`amx`].
//! * [`Isa::Avx512Bf16`]: the same bf16 blocks on AVX-512 BF16 dot products (`vdpbf16ps`), for
//!   CPUs with AVX-512 BF16 but no AMX (Cooper Lake, Zen 4), in [`avx512`].
//! * [`Isa::Avx512`]: f32 with AVX-512 FMAs, in [`avx512`].
//! * [`Isa::Avx2`]: f32 with AVX2 FMAs (256-bit), in [`avx2`], for x86-64 CPUs without AVX-512
//!   (AMD Zen 1-3, Intel client cores).
//! * [`Isa::AmxBf16x3`]: f32 on AMX tiles, each operand split into two bf16 parts
//!   (`x = hi + lo + O(2⁻¹⁸·x)`) and the three significant products `hi·hi + hi·lo + lo·hi`
//!   accumulated in f32 (the 3xTF32 idea of GPU libraries), in [`amx`]: about 16 significant
//!   bits per product, 3× the bf16 work, and still past the FMA peak on AMX.
//! * [`Isa::Portable`]: plain Rust for both element types: the fallback on CPUs without
//!   AVX2 and the reference the others are tested against.
//!
//! All `unsafe` of the path lives in the two ISA modules, behind the safe, bounds-checking
//! entry points [`f32_block`], [`bf16_block`] and [`split_block`]; the callers never see a pointer.

pub mod bf16;
pub mod math;
mod portable;
pub mod scan;
pub mod winograd;

#[cfg(target_arch = "x86_64")]
mod amx;
#[cfg(target_arch = "x86_64")]
mod avx2;
#[cfg(target_arch = "x86_64")]
mod avx512;

use std::sync::OnceLock;

pub use bf16::Bf16;

/// Output rows (pixels) per block: two halves of [`HALF`] rows, each with its own base.
pub const MB: usize = 32;
/// Rows per half-block: the rows of one half are `lda` elements apart.
pub const HALF: usize = 16;
/// Output columns (channels) per block.
pub const NB: usize = 32;
/// The reduction length of each tap must be a multiple of this for the bf16 kernels (one AMX
/// tile row holds 32 bf16 values); the f32 kernels accept any length.
pub const K_ALIGN: usize = 32;

/// The instruction set a kernel runs on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Isa {
    /// Plain Rust (the compiler's baseline vector code).
    Portable,
    /// AVX-512F FMAs on f32.
    Avx512,
    /// AVX2 FMAs (256-bit) on f32.
    Avx2,
    /// AVX-512 BF16 dot products (`vdpbf16ps`) on bf16, accumulating in f32.
    Avx512Bf16,
    /// AMX tiles (`amx-tile` + `amx-bf16`) on bf16, accumulating in f32.
    Amx,
    /// AMX tiles on f32 operands split into bf16 pairs ([`split_block`]).
    AmxBf16x3,
}

impl Isa {
    /// Lower-case name, as logged and reported.
    pub fn name(self) -> &'static str {
        match self {
            Isa::Portable => "portable",
            Isa::Avx512 => "avx512",
            Isa::Avx2 => "avx2",
            Isa::Avx512Bf16 => "avx512-bf16",
            Isa::Amx => "amx",
            Isa::AmxBf16x3 => "amx-bf16x3",
        }
    }
}

/// What this CPU (and kernel) allow, detected once per process.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CpuCaps {
    /// AVX-512F (and BW, for the bf16 epilogues) usable.
    pub avx512: bool,
    /// AVX2 and FMA usable (every AVX-512 CPU has them too).
    pub avx2: bool,
    /// AVX-512 BF16 (`vdpbf16ps`) usable.
    pub avx512_bf16: bool,
    /// AMX tiles with bf16 usable: CPUID says so, the OS enabled the tile state in XCR0 and the
    /// kernel granted this process the tile data permission (`ARCH_REQ_XCOMP_PERM`).
    pub amx_bf16: bool,
}

/// The CPU's capabilities (detection runs once; the AMX permission request is made then).
/// Setting `DRAMA_DISABLE_AMX` (to anything) hides AMX, so that bf16 runs on AVX-512 BF16: for a
/// host whose AMX misbehaves, and to measure that fallback.
pub fn caps() -> CpuCaps {
    static CAPS: OnceLock<CpuCaps> = OnceLock::new();
    *CAPS.get_or_init(|| {
        #[cfg(target_arch = "x86_64")]
        {
            // The kernels in `avx512` are compiled for F, BW and VL (and FMA, which every AVX-512F CPU has).
            let avx512 = std::is_x86_feature_detected!("avx512f")
                && std::is_x86_feature_detected!("avx512bw")
                && std::is_x86_feature_detected!("avx512vl");
            let avx2 = std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma");
            let avx512_bf16 = avx512 && std::is_x86_feature_detected!("avx512bf16");
            let amx_bf16 = avx512 && std::env::var_os("DRAMA_DISABLE_AMX").is_none() && amx::request_permission();
            CpuCaps { avx512, avx2, avx512_bf16, amx_bf16 }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            CpuCaps { avx512: false, avx2: false, avx512_bf16: false, amx_bf16: false }
        }
    })
}

/// Which kernel runs fp32 (`--fp32-kernel`, `DRAMA_FP32_KERNEL`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Fp32Kernel {
    /// The fastest this CPU has: [`Isa::AmxBf16x3`] with AMX, else [`Isa::Avx512`], else
    /// [`Isa::Avx2`], else plain Rust.
    #[default]
    Auto,
    /// FMAs (full f32 products): AVX-512, else AVX2, else plain Rust.
    Avx512,
    /// AVX2 FMAs even where the CPU has AVX-512 (plain Rust without AVX2): to bisect, or to measure
    /// what CPUs without AVX-512 get.
    Avx2,
    /// The split AMX kernel (AVX-512 FMAs without AMX).
    AmxBf16x3,
}

impl std::str::FromStr for Fp32Kernel {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "auto" => Ok(Self::Auto),
            "avx512" => Ok(Self::Avx512),
            "avx2" => Ok(Self::Avx2),
            "amx-bf16x3" => Ok(Self::AmxBf16x3),
            _ => Err(format!("unknown fp32 kernel {s:?} (expected auto, avx512, avx2 or amx-bf16x3)")),
        }
    }
}

impl std::fmt::Display for Fp32Kernel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Auto => "auto",
            Self::Avx512 => "avx512",
            Self::Avx2 => "avx2",
            Self::AmxBf16x3 => "amx-bf16x3",
        })
    }
}

static F32_CHOICE: OnceLock<Isa> = OnceLock::new();

/// Fixes the kernel of the f32 path for this process (models built afterwards pack their weights for it)
/// and returns it. The first call decides: later calls return that choice and log a warning when they asked
/// for another.
pub fn select_f32_kernel(want: Fp32Kernel) -> Isa {
    let c = caps();
    let resolve = |k: Fp32Kernel| match k {
        Fp32Kernel::Auto | Fp32Kernel::AmxBf16x3 if c.amx_bf16 => Isa::AmxBf16x3,
        Fp32Kernel::Avx2 if c.avx2 => Isa::Avx2,
        Fp32Kernel::Avx2 => Isa::Portable,
        _ if c.avx512 => Isa::Avx512,
        _ if c.avx2 => Isa::Avx2,
        _ => Isa::Portable,
    };
    let chosen = *F32_CHOICE.get_or_init(|| {
        if want == Fp32Kernel::AmxBf16x3 && !c.amx_bf16 {
            tracing::warn!(
                "fp32 kernel amx-bf16x3 requested but this CPU or kernel has no AMX: using {}",
                resolve(want).name()
            );
        }
        if want == Fp32Kernel::Avx2 && !c.avx2 {
            tracing::warn!("fp32 kernel avx2 requested but this CPU has no AVX2 and FMA: using portable");
        }
        resolve(want)
    });
    if want != Fp32Kernel::Auto && chosen != resolve(want) {
        tracing::warn!(chosen = chosen.name(), requested = %want, "the fp32 kernel was already chosen for this process");
    }
    chosen
}

/// The kernel the f32 path uses: the one [`select_f32_kernel`] fixed, else the one that
/// `DRAMA_FP32_KERNEL` names, else the fastest this CPU has ([`Fp32Kernel::Auto`]).
pub fn f32_isa() -> Isa {
    if let Some(&isa) = F32_CHOICE.get() {
        return isa;
    }
    let want = std::env::var("DRAMA_FP32_KERNEL").ok().and_then(|v| v.parse().ok()).unwrap_or_default();
    select_f32_kernel(want)
}

/// The bf16 kernel to use on this CPU: AMX; else AVX-512 BF16 when it beats the f32 kernel here;
/// `None` otherwise (the model then runs fp32). `vdpbf16ps` does two multiply-adds per lane, but
/// on some cores it issues at a third of the FMA rate (this project's Emerald Rapids VM runs the
/// bf16 blocks 1.5-2x slower than the f32 ones), so the fallback is timed once, not assumed.
pub fn bf16_isa() -> Option<Isa> {
    static CHOICE: OnceLock<Option<Isa>> = OnceLock::new();
    *CHOICE.get_or_init(|| {
        let c = caps();
        if c.amx_bf16 {
            Some(Isa::Amx)
        } else if c.avx512_bf16 && avx512_bf16_beats_f32() {
            Some(Isa::Avx512Bf16)
        } else {
            None
        }
    })
}

/// Times a 3×3-convolution-shaped block (9 taps of 64) through the AVX-512 BF16 and the f32
/// kernels, best of 5 runs of 20 blocks each (a few milliseconds in all).
fn avx512_bf16_beats_f32() -> bool {
    let (k, lda) = (64, 64);
    let taps: Vec<usize> = (0..9).map(|t| ((t / 3) * 40 + t % 3) * 64).collect();
    let len = taps[8] + 40 * lda + k;
    let af = vec![0.5f32; len];
    let ab = vec![Bf16::from_f32(0.5); len];
    let pf = vec![0.25f32; panel_len(9, k)];
    let pb = vec![Bf16::from_f32(0.25); panel_len(9, k)];
    let mut acc = [0f32; MB * NB];
    let best = |run: &mut dyn FnMut()| {
        (0..5)
            .map(|_| {
                let t0 = std::time::Instant::now();
                for _ in 0..20 {
                    run();
                }
                t0.elapsed()
            })
            .min()
            .unwrap_or_default()
    };
    let tb = best(&mut || {
        bf16_block(Isa::Avx512Bf16, &BlockA { a: &ab, base: [0, 16 * lda], lda, taps: &taps, k }, &pb, &mut acc)
    });
    let tf = best(&mut || {
        f32_block(Isa::Avx512, &BlockA { a: &af, base: [0, 16 * lda], lda, taps: &taps, k }, &pf, &mut acc)
    });
    tracing::info!(
        bf16_us = tb.as_secs_f64() * 1e6,
        f32_us = tf.as_secs_f64() * 1e6,
        "AVX-512 BF16 vs f32 block timing"
    );
    tb < tf
}

/// The A operand of one block.
///
/// Row `i` of half `h` (`i < 16`) for tap `t` is the `k` contiguous elements starting at
/// `base[h] + taps[t] + i * lda` in `a`. For a 3×3 stride-s convolution over a zero-padded
/// NHWC image of padded width `Wp` and `C` channels, half `h` starts at the input pixel of its
/// first output pixel, `lda = s·C` and `taps[t] = (dy·Wp + dx)·C`: no im2col.
#[derive(Clone, Copy, Debug)]
pub struct BlockA<'a, T> {
    /// The input buffer.
    pub a: &'a [T],
    /// Element offset of row 0 of each half.
    pub base: [usize; 2],
    /// Element distance between consecutive rows of a half.
    pub lda: usize,
    /// Element offset of each tap.
    pub taps: &'a [usize],
    /// Reduction length per tap.
    pub k: usize,
}

impl<T> BlockA<'_, T> {
    /// Panics unless every element the block reads lies inside `a` (the kernels' safety
    /// precondition; a failure is a bug in the caller, never a property of client input).
    /// Each row is `parts · k` long (two parts for the split kernel).
    fn check(&self, k_align: usize, parts: usize) {
        assert!(self.k > 0 && self.k.is_multiple_of(k_align), "block k = {} is not a multiple of {k_align}", self.k);
        for &b in &self.base {
            for &t in self.taps {
                let end = b + t + (HALF - 1) * self.lda + parts * self.k;
                assert!(end <= self.a.len(), "block reads to {end}, past the input's {} elements", self.a.len());
            }
        }
    }
}

/// Number of elements of one packed weight panel (one block of [`NB`] output channels).
pub fn panel_len(taps: usize, k: usize) -> usize {
    taps * k * NB
}

/// Packs f32 weights `w[t][k][n]` (`taps × k × n`, row-major, `n` a multiple of [`NB`]) into
/// the f32 kernels' panels: for each block of 32 output channels, `[t][k][32]`.
pub fn pack_f32(w: &[f32], taps: usize, k: usize, n: usize) -> Vec<f32> {
    assert!(n.is_multiple_of(NB) && w.len() == taps * k * n, "pack_f32: bad shape");
    let mut out = Vec::with_capacity(w.len());
    for nb in 0..n / NB {
        for t in 0..taps {
            for kk in 0..k {
                let row = (t * k + kk) * n + nb * NB;
                out.extend_from_slice(&w[row..row + NB]);
            }
        }
    }
    out
}

/// Packs f32 weights `w[t][k][n]` into the AMX panels of bf16 pairs ("VNNI" layout): for each
/// block of 32 output channels, for each tap and each 32-long chunk of `k`, two 16 × 16 × 2
/// tiles (channels 0-15, then 16-31) holding `W[k0 + 2r + p][n0 + c]` at `[r][c][p]`.
pub fn pack_bf16(w: &[f32], taps: usize, k: usize, n: usize) -> Vec<Bf16> {
    assert!(n.is_multiple_of(NB) && k.is_multiple_of(K_ALIGN) && w.len() == taps * k * n, "pack_bf16: bad shape");
    let mut out = Vec::with_capacity(w.len());
    for nb in 0..n / NB {
        for t in 0..taps {
            for kc in 0..k / K_ALIGN {
                for half in 0..2 {
                    for r in 0..K_ALIGN / 2 {
                        for c in 0..16 {
                            for p in 0..2 {
                                let kk = kc * K_ALIGN + 2 * r + p;
                                let col = nb * NB + half * 16 + c;
                                out.push(Bf16::from_f32(w[(t * k + kk) * n + col]));
                            }
                        }
                    }
                }
            }
        }
    }
    out
}

/// `acc[i·32 + j] = Σ_t Σ_k A_t[i][k] · panel[t][k][j]` for one f32 block ([`pack_f32`] layout).
pub fn f32_block(isa: Isa, a: &BlockA<'_, f32>, panel: &[f32], acc: &mut [f32; MB * NB]) {
    a.check(1, 1);
    assert!(panel.len() >= panel_len(a.taps.len(), a.k), "f32 panel too short");
    match isa {
        #[cfg(target_arch = "x86_64")]
        // A caller holding the split ISA but plain f32 operands still gets the FMA kernel.
        Isa::Avx512 | Isa::AmxBf16x3 if caps().avx512 => avx512::f32_block(a, panel, acc),
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 | Isa::Avx512 | Isa::AmxBf16x3 if caps().avx2 => avx2::f32_block(a, panel, acc),
        _ => portable::f32_block(a, panel, acc),
    }
}

/// The bf16 block ([`pack_bf16`] layout), accumulated in f32. `isa` is [`Isa::Amx`],
/// [`Isa::Avx512Bf16`] or [`Isa::Portable`] (the reference, which reads the same packed panels);
/// an ISA the CPU lacks runs the reference.
pub fn bf16_block(isa: Isa, a: &BlockA<'_, Bf16>, panel: &[Bf16], acc: &mut [f32; MB * NB]) {
    a.check(K_ALIGN, 1);
    assert!(panel.len() >= panel_len(a.taps.len(), a.k), "bf16 panel too short");
    match isa {
        #[cfg(target_arch = "x86_64")]
        Isa::Amx if caps().amx_bf16 => amx::bf16_block(a, panel, acc),
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512Bf16 if caps().avx512_bf16 => avx512::bf16_block(a, panel, acc),
        _ => portable::bf16_block(a, panel, acc),
    }
}

/// Number of elements of one split panel ([`pack_split`]): two bf16 parts per weight.
pub fn split_panel_len(taps: usize, k: usize) -> usize {
    2 * panel_len(taps, k)
}

/// Packs f32 weights `w[t][k][n]` for [`split_block`]: each weight becomes `hi = bf16(w)` and
/// `lo = bf16(w − hi)`; for each block of 32 output channels, each tap and each 32-long chunk of
/// `k`, four VNNI tiles as [`pack_bf16`] lays them out: `hi` channels 0-15, `hi` 16-31, `lo` 0-15,
/// `lo` 16-31.
pub fn pack_split(w: &[f32], taps: usize, k: usize, n: usize) -> Vec<Bf16> {
    assert!(n.is_multiple_of(NB) && k.is_multiple_of(K_ALIGN) && w.len() == taps * k * n, "pack_split: bad shape");
    let mut out = Vec::with_capacity(2 * w.len());
    for nb in 0..n / NB {
        for t in 0..taps {
            for kc in 0..k / K_ALIGN {
                for part in 0..2 {
                    for half in 0..2 {
                        for r in 0..K_ALIGN / 2 {
                            for c in 0..16 {
                                for p in 0..2 {
                                    let kk = kc * K_ALIGN + 2 * r + p;
                                    let v = w[(t * k + kk) * n + nb * NB + half * 16 + c];
                                    let (hi, lo) = split_one(v);
                                    out.push(if part == 0 { hi } else { lo });
                                }
                            }
                        }
                    }
                }
            }
        }
    }
    out
}

/// `(hi, lo)` with `hi = bf16(v)` and `lo = bf16(v − hi)` (both round to nearest even), so that
/// `|v − hi − lo| ≤ 2⁻¹⁸·|v|` (`v − hi` is exact in f32).
#[inline(always)]
pub fn split_one(v: f32) -> (Bf16, Bf16) {
    let hi = Bf16::from_f32(v);
    (hi, Bf16::from_f32(v - hi.to_f32()))
}

/// Splits `src` run by run for [`split_block`]: each run of `run` values becomes its `run` high
/// parts followed by its `run` low parts (`dst` is twice as long as `src`). The AVX-512 build of
/// the same loop runs when the CPU has it.
pub fn split_f32(src: &[f32], run: usize, dst: &mut [Bf16]) {
    assert!(run > 0 && src.len().is_multiple_of(run) && dst.len() == 2 * src.len(), "split_f32: bad lengths");
    #[cfg(target_arch = "x86_64")]
    if caps().avx512 {
        return avx512::split_f32(src, run, dst);
    }
    portable::split_f32(src, run, dst)
}

/// The f32 block on split operands: `acc[i·32 + j] = Σ_t Σ_k (hi·hi + hi·lo + lo·hi)` of
/// `A_t[i][k]` and `panel[t][k][j]`, where every A row is its `k` high parts followed by its `k`
/// low parts ([`split_f32`]) and the panel is [`pack_split`]'s. About 16 significant bits per
/// product (the dropped `lo·lo` and the split's remainder are ≤ 2⁻¹⁶ of it). `isa` is
/// [`Isa::AmxBf16x3`] or [`Isa::Portable`] (the reference on the same operands).
pub fn split_block(isa: Isa, a: &BlockA<'_, Bf16>, panel: &[Bf16], acc: &mut [f32; MB * NB]) {
    a.check(K_ALIGN, 2);
    assert!(panel.len() >= split_panel_len(a.taps.len(), a.k), "split panel too short");
    match isa {
        #[cfg(target_arch = "x86_64")]
        Isa::AmxBf16x3 if caps().amx_bf16 => amx::split_block(a, panel, acc),
        _ => portable::split_block(a, panel, acc),
    }
}

/// One output row of an epilogue: `out[j] = act(acc[j] + bias[j] + res[j])` over `out.len()`
/// channels, `act` = ReLU when `relu`. The AVX-512 (else AVX2) build of the same code runs when the CPU
/// has it.
pub fn epilogue_f32(acc: &[f32], bias: &[f32], res: Option<&[f32]>, relu: bool, out: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if caps().avx512 {
        return avx512::epilogue_f32(acc, bias, res, relu, out);
    }
    #[cfg(target_arch = "x86_64")]
    if caps().avx2 {
        return avx2::epilogue_f32(acc, bias, res, relu, out);
    }
    portable::epilogue_f32(acc, bias, res, relu, out)
}

/// [`epilogue_f32`] with a bf16 residual and output (rounded to nearest even).
pub fn epilogue_bf16(acc: &[f32], bias: &[f32], res: Option<&[Bf16]>, relu: bool, out: &mut [Bf16]) {
    #[cfg(target_arch = "x86_64")]
    if caps().avx512 {
        return avx512::epilogue_bf16(acc, bias, res, relu, out);
    }
    #[cfg(target_arch = "x86_64")]
    if caps().avx2 {
        return avx2::epilogue_bf16(acc, bias, res, relu, out);
    }
    portable::epilogue_bf16(acc, bias, res, relu, out)
}

#[cfg(test)]
mod tests;
