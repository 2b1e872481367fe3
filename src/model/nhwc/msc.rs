//! The (reconstructed) multi-scale convolution block on the NHWC path:
//! `x + MLP(dw(x) + b)`, the depthwise `K × K` 'same' convolution per channel, the MLP as two
//! packed 1×1 convolutions (the second one's epilogue adds the residual).

use std::sync::Arc;

use candle_core::Result;

use super::{Act, ActPool, Elem, PackedConv, padded_channels};
use crate::kernels::Isa;
use crate::model::msc::Msc;

/// One MSC block with packed weights.
#[derive(Debug)]
pub struct FastMsc<T> {
    k: usize,
    c: usize,
    cs: usize,
    /// `[k·k][cs]` depthwise taps (zeros in the padded channels).
    taps: Vec<f32>,
    /// `[cs]`.
    bias: Vec<f32>,
    mlp1: PackedConv<T>,
    mlp2: PackedConv<T>,
}

impl<T: Elem> FastMsc<T> {
    /// Packs `m` for kernel `isa`.
    pub fn from_msc(m: &Msc, isa: Isa) -> Result<Self> {
        let (kernel, bias, k, (mlp1, mlp2)) = m.parts();
        let (c, _, _) = kernel.dims3()?;
        let cs = padded_channels(c);
        let kv = kernel.flatten_all()?.to_vec1::<f32>()?; // [c][k][k]
        let mut taps = vec![0f32; k * k * cs];
        for ch in 0..c {
            for t in 0..k * k {
                taps[t * cs + ch] = kv[ch * k * k + t];
            }
        }
        let mut b = vec![0f32; cs];
        b[..c].copy_from_slice(&bias.to_vec1::<f32>()?);
        let pack = |conv: &crate::model::layers::Conv2d| -> Result<PackedConv<T>> {
            let (w, bias) = conv.parts();
            let (cout, cin, kk, _) = w.dims4()?;
            let bias = match bias {
                Some(b) => b.to_vec1::<f32>()?,
                None => vec![0.0; cout],
            };
            Ok(PackedConv::new(&w.flatten_all()?.to_vec1::<f32>()?, &bias, (cout, cin, kk), 1, 0, false, isa))
        };
        Ok(Self { k, c, cs, taps, bias: b, mlp1: pack(mlp1)?, mlp2: pack(mlp2)? })
    }

    /// `x + MLP(dw(x) + b)`, same shape as `x`.
    pub fn forward(&self, isa: Isa, x: &Act<T>, pool: Option<&Arc<ActPool<T>>>) -> Act<T> {
        assert!(x.c() == self.c && x.cs() == self.cs && x.pad() == 1, "MSC input layout");
        let (h, w, cs, k) = (x.h(), x.w(), self.cs, self.k);
        let p = k / 2;
        let mut y = Act::zeros(pool, x.b(), h, w, self.c, cs, 1);
        let wp = y.wp();
        y.par_row_chunks(|bi, y0, y1, rows| {
            let mut acc = vec![0f32; cs];
            for yy in y0..y1 {
                for xx in 0..w {
                    acc.copy_from_slice(&self.bias);
                    // Taps that fall outside the image read zeros: they are skipped.
                    for dy in 0..k {
                        let Some(iy) = (yy + dy).checked_sub(p).filter(|&iy| iy < h) else { continue };
                        for dx in 0..k {
                            let Some(ix) = (xx + dx).checked_sub(p).filter(|&ix| ix < w) else { continue };
                            let px = x.pixel(bi, iy, ix);
                            let src = &x.data()[px..px + cs];
                            let tap = &self.taps[(dy * k + dx) * cs..(dy * k + dx + 1) * cs];
                            for ((a, v), t) in acc.iter_mut().zip(src).zip(tap) {
                                *a += v.to_f32() * t;
                            }
                        }
                    }
                    let o = ((yy - y0) * wp + xx + 1) * cs;
                    for (d, a) in rows[o..o + cs].iter_mut().zip(&acc) {
                        *d = T::from_f32(*a);
                    }
                }
            }
        });
        let hidden = self.mlp1.forward(isa, &y, None, true, pool);
        self.mlp2.forward(isa, &hidden, Some(x), false, pool)
    }
}
