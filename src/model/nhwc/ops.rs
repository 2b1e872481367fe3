//! The trunk's non-convolution operations in the NHWC layout: the stem's max-pool, pooling to
//! the fusion anchors and adding the fused residuals back with bilinear upsampling.

use std::sync::Arc;

use rayon::prelude::*;

use super::{Act, ActPool, Elem};

/// 3×3 / stride 2 / padding 1 max-pool. The input follows a ReLU, so its zero border is exact
/// (PyTorch pads with −∞, which never wins over values ≥ 0).
pub fn maxpool_3x3_s2<T: Elem>(x: &Act<T>, pool: Option<&Arc<ActPool<T>>>) -> Act<T> {
    assert_eq!(x.pad(), 1, "maxpool input border");
    let (ho, wo) = ((x.h() - 1) / 2 + 1, (x.w() - 1) / 2 + 1);
    let cs = x.cs();
    let mut out = Act::zeros(pool, x.b(), ho, wo, x.c(), cs, 1);
    let wp_out = out.wp();
    let (wp_in, plane_in, data) = (x.wp(), x.plane(), x.data());
    out.par_row_chunks(|bi, y0, y1, rows| {
        for y in y0..y1 {
            for xo in 0..wo {
                let o = ((y - y0) * wp_out + xo + 1) * cs;
                let dst = &mut rows[o..o + cs];
                // Padded input rows 2y..2y+2, columns 2x..2x+2.
                for dy in 0..3 {
                    for dx in 0..3 {
                        let p = bi * plane_in + ((2 * y + dy) * wp_in + 2 * xo + dx) * cs;
                        let src = &data[p..p + cs];
                        if dy == 0 && dx == 0 {
                            dst.copy_from_slice(src);
                        } else {
                            T::max_assign(dst, src);
                        }
                    }
                }
            }
        }
    });
    out
}

/// `AdaptiveAvgPool2d((ah, aw))` when the size divides exactly: the logical channels as f32
/// NHWC `[b, ah, aw, c]` (row-major tokens).
pub fn avg_pool_to<T: Elem>(x: &Act<T>, ah: usize, aw: usize) -> Vec<f32> {
    let (b, h, w, c) = (x.b(), x.h(), x.w(), x.c());
    assert!(h.is_multiple_of(ah) && w.is_multiple_of(aw), "anchors {ah}x{aw} do not divide {h}x{w}");
    let (kh, kw) = (h / ah, w / aw);
    let inv = 1.0 / (kh * kw) as f32;
    let mut out = vec![0f32; b * ah * aw * c];
    out.par_chunks_mut(aw * c).enumerate().for_each(|(row, tokens)| {
        let (bi, ay) = (row / ah, row % ah);
        for ax in 0..aw {
            let t = &mut tokens[ax * c..(ax + 1) * c];
            for y in ay * kh..(ay + 1) * kh {
                for xx in ax * kw..(ax + 1) * kw {
                    let p = x.pixel(bi, y, xx);
                    for (acc, v) in t.iter_mut().zip(&x.data()[p..p + c]) {
                        *acc += v.to_f32();
                    }
                }
            }
            for v in t.iter_mut() {
                *v *= inv;
            }
        }
    });
    out
}

/// Source indices and weights of PyTorch's bilinear resize (`align_corners=False`): output
/// `o` reads `i0` with weight `1 − l` and `i1` with weight `l`.
fn bilinear_taps(n_in: usize, n_out: usize) -> Vec<(usize, usize, f32, f32)> {
    let scale = n_in as f64 / n_out as f64;
    (0..n_out)
        .map(|o| {
            let src = ((o as f64 + 0.5) * scale - 0.5).max(0.0);
            let i0 = (src.floor() as usize).min(n_in - 1);
            let i1 = (i0 + 1).min(n_in - 1);
            let l = (src - i0 as f64) as f32;
            if i0 == i1 { (i0, i1, 1.0 - l + l, 0.0) } else { (i0, i1, 1.0 - l, l) }
        })
        .collect()
}

/// `x += resize_bilinear(small)` on the logical channels, where `small` is f32 NHWC
/// `[b, sh, sw, c]` (the fused tokens of one stage).
pub fn add_upsampled<T: Elem>(x: &mut Act<T>, small: &[f32], sh: usize, sw: usize) {
    let (h, w, c, cs, wp) = (x.h(), x.w(), x.c(), x.cs(), x.wp());
    assert_eq!(small.len(), x.b() * sh * sw * c, "add_upsampled: small map size");
    let ty = bilinear_taps(sh, h);
    let tx = bilinear_taps(sw, w);
    x.par_row_chunks(|bi, y0, y1, rows| {
        let mut line = vec![0f32; w * c];
        let s = &small[bi * sh * sw * c..(bi + 1) * sh * sw * c];
        for (y, &(r0, r1, wy0, wy1)) in ty.iter().enumerate().take(y1).skip(y0) {
            // Interpolate along x on the two source rows, then blend them (the same two
            // products per axis as the separable matrices of the NCHW path).
            for (xo, &(c0, c1, wx0, wx1)) in tx.iter().enumerate() {
                let l = &mut line[xo * c..(xo + 1) * c];
                let (a0, a1) = (&s[(r0 * sw + c0) * c..][..c], &s[(r0 * sw + c1) * c..][..c]);
                let (b0, b1) = (&s[(r1 * sw + c0) * c..][..c], &s[(r1 * sw + c1) * c..][..c]);
                for j in 0..c {
                    let top = a0[j] * wx0 + a1[j] * wx1;
                    let bot = b0[j] * wx0 + b1[j] * wx1;
                    l[j] = wy0 * top + wy1 * bot;
                }
            }
            for xo in 0..w {
                let o = ((y - y0) * wp + xo + 1) * cs;
                for (d, v) in rows[o..o + c].iter_mut().zip(&line[xo * c..(xo + 1) * c]) {
                    *d = T::from_f32(d.to_f32() + v);
                }
            }
        }
    });
}
