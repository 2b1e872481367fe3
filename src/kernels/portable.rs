//! Plain-Rust kernels: the fallback without AVX-512, and the reference the ISA kernels are
//! tested against. They read the same operands and packed panels as the fast kernels.

use super::{Bf16, BlockA, HALF, K_ALIGN, MB, NB};

/// Reference f32 block ([`super::pack_f32`] panels).
pub(super) fn f32_block(a: &BlockA<'_, f32>, panel: &[f32], acc: &mut [f32; MB * NB]) {
    acc.fill(0.0);
    for (t, &off) in a.taps.iter().enumerate() {
        for i in 0..MB {
            let row = a.base[i / HALF] + off + (i % HALF) * a.lda;
            let out = &mut acc[i * NB..(i + 1) * NB];
            for kk in 0..a.k {
                let av = a.a[row + kk];
                let w = &panel[(t * a.k + kk) * NB..(t * a.k + kk + 1) * NB];
                for (o, &wv) in out.iter_mut().zip(w) {
                    *o += av * wv;
                }
            }
        }
    }
}

/// Reference bf16 block ([`super::pack_bf16`] panels), products and sums in f32.
pub(super) fn bf16_block(a: &BlockA<'_, Bf16>, panel: &[Bf16], acc: &mut [f32; MB * NB]) {
    acc.fill(0.0);
    let kc_n = a.k / K_ALIGN;
    for (t, &off) in a.taps.iter().enumerate() {
        for i in 0..MB {
            let row = a.base[i / HALF] + off + (i % HALF) * a.lda;
            for kc in 0..kc_n {
                for half in 0..2 {
                    let tile = &panel[((t * kc_n + kc) * 2 + half) * 512..][..512];
                    for r in 0..K_ALIGN / 2 {
                        let a0 = a.a[row + kc * K_ALIGN + 2 * r].to_f32();
                        let a1 = a.a[row + kc * K_ALIGN + 2 * r + 1].to_f32();
                        for c in 0..16 {
                            let w0 = tile[(r * 16 + c) * 2].to_f32();
                            let w1 = tile[(r * 16 + c) * 2 + 1].to_f32();
                            acc[i * NB + half * 16 + c] += a0 * w0 + a1 * w1;
                        }
                    }
                }
            }
        }
    }
}

/// Reference split block ([`super::split_block`]): the three products of each pair of parts,
/// in f32.
pub(super) fn split_block(a: &BlockA<'_, Bf16>, panel: &[Bf16], acc: &mut [f32; MB * NB]) {
    acc.fill(0.0);
    let kc_n = a.k / K_ALIGN;
    for (t, &off) in a.taps.iter().enumerate() {
        for i in 0..MB {
            let row = a.base[i / HALF] + off + (i % HALF) * a.lda;
            for kc in 0..kc_n {
                let tiles = &panel[(t * kc_n + kc) * 4 * 512..][..4 * 512];
                for half in 0..2 {
                    let (th, tl) = (&tiles[half * 512..][..512], &tiles[(2 + half) * 512..][..512]);
                    for r in 0..K_ALIGN / 2 {
                        let kk = row + kc * K_ALIGN + 2 * r;
                        let (h0, h1) = (a.a[kk].to_f32(), a.a[kk + 1].to_f32());
                        let (l0, l1) = (a.a[kk + a.k].to_f32(), a.a[kk + a.k + 1].to_f32());
                        for c in 0..16 {
                            let (wh0, wh1) = (th[(r * 16 + c) * 2].to_f32(), th[(r * 16 + c) * 2 + 1].to_f32());
                            let (wl0, wl1) = (tl[(r * 16 + c) * 2].to_f32(), tl[(r * 16 + c) * 2 + 1].to_f32());
                            acc[i * NB + half * 16 + c] +=
                                (h0 * wh0 + h1 * wh1) + (h0 * wl0 + h1 * wl1) + (l0 * wh0 + l1 * wh1);
                        }
                    }
                }
            }
        }
    }
}

/// The split loop body (see [`super::split_f32`]), shared by the plain and the AVX-512 build.
#[inline(always)]
pub(super) fn split_f32_body(src: &[f32], run: usize, dst: &mut [Bf16]) {
    for (s, d) in src.chunks_exact(run).zip(dst.chunks_exact_mut(2 * run)) {
        let (hi, lo) = d.split_at_mut(run);
        for ((&v, h), l) in s.iter().zip(hi).zip(lo) {
            (*h, *l) = super::split_one(v);
        }
    }
}

pub(super) fn split_f32(src: &[f32], run: usize, dst: &mut [Bf16]) {
    split_f32_body(src, run, dst)
}

/// The epilogue body, shared by the plain build and the AVX-512 build (`#[inline(always)]` so
/// that it is compiled once per target-feature set it is inlined into).
#[inline(always)]
pub(super) fn epilogue_f32_body(acc: &[f32], bias: &[f32], res: Option<&[f32]>, relu: bool, out: &mut [f32]) {
    let n = out.len();
    let (acc, bias) = (&acc[..n], &bias[..n]);
    match res {
        Some(r) => {
            let r = &r[..n];
            for j in 0..n {
                let v = acc[j] + bias[j] + r[j];
                out[j] = if relu { v.max(0.0) } else { v };
            }
        }
        None => {
            for j in 0..n {
                let v = acc[j] + bias[j];
                out[j] = if relu { v.max(0.0) } else { v };
            }
        }
    }
}

/// The bf16 epilogue body (see [`epilogue_f32_body`]). Written out rather than shared with the f32
/// one through conversion closures: that generic form measured 1.5x slower in the AVX-512 build
/// (the epilogue's share of the bf16 trunks went from 13 % to 18 % of the block kernel's time).
#[inline(always)]
pub(super) fn epilogue_bf16_body(acc: &[f32], bias: &[f32], res: Option<&[Bf16]>, relu: bool, out: &mut [Bf16]) {
    let n = out.len();
    let (acc, bias) = (&acc[..n], &bias[..n]);
    match res {
        Some(r) => {
            let r = &r[..n];
            for j in 0..n {
                let v = acc[j] + bias[j] + r[j].to_f32();
                out[j] = Bf16::from_f32(if relu { v.max(0.0) } else { v });
            }
        }
        None => {
            for j in 0..n {
                let v = acc[j] + bias[j];
                out[j] = Bf16::from_f32(if relu { v.max(0.0) } else { v });
            }
        }
    }
}

pub(super) fn epilogue_f32(acc: &[f32], bias: &[f32], res: Option<&[f32]>, relu: bool, out: &mut [f32]) {
    epilogue_f32_body(acc, bias, res, relu, out)
}

pub(super) fn epilogue_bf16(acc: &[f32], bias: &[f32], res: Option<&[Bf16]>, relu: bool, out: &mut [Bf16]) {
    epilogue_bf16_body(acc, bias, res, relu, out)
}
