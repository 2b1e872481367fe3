//! The training path's 2-D convolution, forward and backward, built from matrix products over chunks of
//! output rows. Candle's CPU convolution converts the whole input to NHWC on one thread and multiplies
//! 512-pixel tiles; it differentiates `conv2d` through `conv_transpose2d`, a scalar loop parallel only over
//! the input channels (three for the camera stem), and computes the kernel gradient as a convolution whose
//! "kernel" is the whole output map. Here, per chunk of output rows, the input's patches are gathered once
//! (im2col, a few MB) and multiplied by the kernel (forward) or by the output gradient (kernel gradient);
//! the input gradient is the same forward convolution of the zero-dilated (for strides above one), padded
//! output gradient with the flipped kernel whose input and output channels are swapped.

use std::borrow::Cow;

use candle_core::{CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};

/// `conv2d(x, k)` with square padding and stride, differentiable through [`Conv2dOp`]'s backward.
pub fn conv2d(x: &Tensor, k: &Tensor, padding: usize, stride: usize) -> Result<Tensor> {
    x.apply_op2(k, Conv2dOp { padding, stride })
}

/// The op (f32 only, as the training path is).
struct Conv2dOp {
    padding: usize,
    stride: usize,
}

/// The values of a storage in the layout's logical order (borrowed when contiguous).
fn values<'a>(s: &'a CpuStorage, l: &Layout) -> Result<Cow<'a, [f32]>> {
    let CpuStorage::F32(v) = s else { candle_core::bail!("conv2d (training): f32 tensors only") };
    if let Some((a, b)) = l.contiguous_offsets() {
        return Ok(Cow::Borrowed(&v[a..b]));
    }
    let (d, st, o) = (l.dims(), l.stride(), l.start_offset());
    if d.len() != 4 {
        candle_core::bail!("conv2d (training): 4-D tensors only");
    }
    let mut out = Vec::with_capacity(l.shape().elem_count());
    for a in 0..d[0] {
        for b in 0..d[1] {
            for c in 0..d[2] {
                for e in 0..d[3] {
                    out.push(v[o + a * st[0] + b * st[1] + c * st[2] + e * st[3]]);
                }
            }
        }
    }
    Ok(Cow::Owned(out))
}

/// The sizes of one convolution: input `[b, ci, h, w]`, kernel `[co, ci, kh, kw]`, padding, stride and
/// the output's rows and columns.
#[derive(Clone, Copy, Debug)]
struct Geom {
    b: usize,
    ci: usize,
    h: usize,
    w: usize,
    co: usize,
    kh: usize,
    kw: usize,
    p: usize,
    s: usize,
    oh: usize,
    ow: usize,
}

impl Geom {
    fn new(
        (b, ci, h, w): (usize, usize, usize, usize),
        (co, kh, kw): (usize, usize, usize),
        p: usize,
        s: usize,
    ) -> Result<Self> {
        if h + 2 * p < kh || w + 2 * p < kw || s == 0 {
            candle_core::bail!("conv2d (training): a {kh}×{kw} kernel does not fit a {h}×{w} input padded by {p}");
        }
        let (oh, ow) = ((h + 2 * p - kh) / s + 1, (w + 2 * p - kw) / s + 1);
        Ok(Self { b, ci, h, w, co, kh, kw, p, s, oh, ow })
    }

    /// Output rows per chunk: the patch matrix of a chunk holds about 2^20 values (4 MB).
    fn chunk_rows(&self) -> usize {
        ((1usize << 20) / (self.ci * self.kh * self.kw * self.ow).max(1)).clamp(1, self.oh)
    }
}

/// The convolution of `x` (`[b, ci, h, w]` values) with `k` `[co, ci·kh·kw]`: per chunk of output rows,
/// the chunk's patches (im2col) times the kernel, written into the `[b, co, oh, ow]` output.
fn conv_forward(x: &[f32], k: &Tensor, g: Geom) -> Result<Vec<f32>> {
    let rows = g.chunk_rows();
    let mut y = vec![0f32; g.b * g.co * g.oh * g.ow];
    for bi in 0..g.b {
        for oy0 in (0..g.oh).step_by(rows) {
            let n = rows.min(g.oh - oy0);
            let cols = im2col(x, g, (bi, oy0, n))?;
            let part: Vec<f32> = k.matmul(&cols)?.flatten_all()?.to_vec1()?;
            let len = n * g.ow;
            for c in 0..g.co {
                let at = ((bi * g.co + c) * g.oh + oy0) * g.ow;
                y[at..at + len].copy_from_slice(&part[c * len..(c + 1) * len]);
            }
        }
    }
    Ok(y)
}

impl CustomOp2 for Conv2dOp {
    fn name(&self) -> &'static str {
        "conv2d-train"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (x, k) = (values(s1, l1)?, values(s2, l2)?);
        let (Ok(xd), Ok((co, ci, kh, kw))) = (l1.shape().dims4(), l2.shape().dims4()) else {
            candle_core::bail!("conv2d (training): 4-D input and kernel only");
        };
        if xd.1 != ci {
            candle_core::bail!("conv2d (training): the input has {} channels, the kernel {ci}", xd.1);
        }
        let g = Geom::new(xd, (co, kh, kw), self.padding, self.stride)?;
        let km = Tensor::from_slice(&k, (co, ci * kh * kw), &candle_core::Device::Cpu)?;
        let y = conv_forward(&x, &km, g)?;
        Ok((CpuStorage::F32(y), Shape::from((g.b, co, g.oh, g.ow))))
    }

    fn bwd(&self, x: &Tensor, k: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        // The camera and LiDAR rasters need no gradient: skip the input gradient where nothing upstream
        // is trained (candle computes it regardless).
        let wants_x = x.track_op();
        let (k, gt) = (k.detach().contiguous()?, grad.detach().contiguous()?);
        let g = Geom::new(x.dims4()?, (k.dim(0)?, k.dim(2)?, k.dim(3)?), self.padding, self.stride)?;
        let gv: Vec<f32> = gt.flatten_all()?.to_vec1()?;

        let gx = if wants_x { Some(input_grad(&gv, &k, g)?) } else { None };

        // Kernel gradient: Σ [Co, n] × [n, Ci·K·K] over chunks of n output pixels (rows of one image), with
        // the input's patches gathered per chunk (im2col), so that the patch matrix stays a few MB: for the
        // camera stem at batch 8 the whole batch's would be 300 MB.
        let xv: Vec<f32> = x.detach().flatten_all()?.to_vec1()?;
        let rows = g.chunk_rows();
        let mut gk: Option<Tensor> = None;
        for bi in 0..g.b {
            for oy0 in (0..g.oh).step_by(rows) {
                let n = rows.min(g.oh - oy0);
                let cols = im2col(&xv, g, (bi, oy0, n))?;
                let gm = gt.get(bi)?.narrow(1, oy0, n)?.contiguous()?.reshape((g.co, n * g.ow))?;
                let part = gm.matmul(&cols.t()?)?;
                gk = Some(match gk {
                    None => part,
                    Some(acc) => (acc + part)?,
                });
            }
        }
        let gk = gk.ok_or_else(|| candle_core::Error::Msg("conv2d (training): empty batch".into()))?;
        Ok((gx, Some(gk.reshape((g.co, g.ci, g.kh, g.kw))?)))
    }
}

/// The input gradient: the output gradient dilated by the stride and zero-padded, then a full correlation
/// with the flipped kernel whose input and output channels are swapped.
fn input_grad(gv: &[f32], k: &Tensor, g: Geom) -> Result<Tensor> {
    use rayon::prelude::*;
    let Geom { b, ci, h, w, co, kh, kw, p, s, oh, ow } = g;
    if kh - 1 < p || kw - 1 < p {
        candle_core::bail!("conv2d (training): padding {p} larger than kernel − 1 is not supported");
    }
    // Input rows past the dilated map's reach (when (H + 2p − K) is not a multiple of the stride) still feed
    // the last window: extend the map by that many zero rows (torch's `output_padding`).
    let (rh, rw) = (h + 2 * p - ((oh - 1) * s + kh), w + 2 * p - ((ow - 1) * s + kw));
    let (ph, pw) = (kh - 1 - p, kw - 1 - p);
    let (fh, fw) = ((oh - 1) * s + 1 + 2 * ph + rh, (ow - 1) * s + 1 + 2 * pw + rw);
    let mut full = vec![0f32; b * co * fh * fw];
    full.par_chunks_mut(fh * fw).enumerate().for_each(|(plane, out)| {
        let src = &gv[plane * oh * ow..(plane + 1) * oh * ow];
        for oy in 0..oh {
            let row = &mut out[(ph + oy * s) * fw..(ph + oy * s + 1) * fw];
            for ox in 0..ow {
                row[pw + ox * s] = src[oy * ow + ox];
            }
        }
    });
    let rev = |n: usize| Tensor::from_vec((0..n as u32).rev().collect::<Vec<u32>>(), n, &candle_core::Device::Cpu);
    let kf = k.index_select(&rev(kh)?, 2)?.index_select(&rev(kw)?, 3)?.transpose(0, 1)?.contiguous()?;
    let kf = kf.reshape((ci, co * kh * kw))?;
    let gf = Geom::new((b, co, fh, fw), (ci, kh, kw), 0, 1)?;
    let dx = conv_forward(&full, &kf, gf)?;
    Tensor::from_vec(dx, (b, ci, h, w), &candle_core::Device::Cpu)
}

/// The patches of image `bi` of `xv` (`[b, ci, h, w]` values) under output rows `oy0..oy0 + n`, one row
/// per kernel element: `[ci·kh·kw, n·ow]` in the kernel's element order (channel, row, column); zero
/// outside the input (the padding). For stride 1 each row is a copy of shifted input rows.
fn im2col(xv: &[f32], g: Geom, (bi, oy0, n): (usize, usize, usize)) -> Result<Tensor> {
    use rayon::prelude::*;
    let Geom { ci, h, w, kh, kw, p, s, ow, .. } = g;
    let len = n * ow;
    let mut cols = vec![0f32; ci * kh * kw * len];
    cols.par_chunks_mut(len).enumerate().for_each(|(e, out)| {
        let (c, ky, kx) = (e / (kh * kw), (e / kw) % kh, e % kw);
        let plane = &xv[(bi * ci + c) * h * w..(bi * ci + c + 1) * h * w];
        // Output columns whose input column ox·s + kx − p lies inside the row.
        let first = p.saturating_sub(kx).div_ceil(s);
        let last = if w + p > kx { ((w + p - kx - 1) / s + 1).min(ow) } else { 0 };
        for r in 0..n {
            let iy = ((oy0 + r) * s + ky) as isize - p as isize;
            if iy < 0 || iy >= h as isize || first >= last {
                continue;
            }
            let src = &plane[iy as usize * w..(iy as usize + 1) * w];
            let dst = &mut out[r * ow..(r + 1) * ow];
            let x0 = first * s + kx - p;
            if s == 1 {
                dst[first..last].copy_from_slice(&src[x0..x0 + (last - first)]);
            } else {
                for (k, d) in dst[first..last].iter_mut().enumerate() {
                    *d = src[x0 + k * s];
                }
            }
        }
    });
    Tensor::from_vec(cols, (ci * kh * kw, len), &candle_core::Device::Cpu)
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Var};

    use super::*;
    use crate::model::weights::Prng;

    fn rand(rng: &mut Prng, dims: &[usize]) -> Tensor {
        let n: usize = dims.iter().product();
        Tensor::from_vec((0..n).map(|_| rng.normal() as f32).collect::<Vec<f32>>(), dims, &Device::Cpu).unwrap()
    }

    /// Values and both gradients equal candle's own conv2d and its backward, for the shapes the network
    /// uses (1×1, 3×3 with stride 1 and 2, the 7×7 stride-2 stem) and odd sizes.
    #[test]
    fn equals_candles_conv2d_and_its_gradients() {
        let mut rng = Prng::new(3);
        for &(b, ci, co, h, w, k, p, s) in &[
            (2, 3, 4, 9, 11, 3, 1, 1),
            (2, 3, 4, 9, 11, 3, 1, 2),
            (1, 3, 5, 16, 20, 7, 3, 2),
            (2, 4, 6, 8, 8, 1, 0, 1),
            (2, 4, 6, 9, 7, 1, 0, 2),
            (1, 2, 3, 10, 13, 5, 2, 1),
            // Wide enough that the kernel gradient sums two chunks of rows within the image.
            (2, 3, 2, 16, 2000, 7, 3, 2),
        ] {
            let x = Var::from_tensor(&rand(&mut rng, &[b, ci, h, w])).unwrap();
            let kv = Var::from_tensor(&rand(&mut rng, &[co, ci, k, k])).unwrap();
            let ours = conv2d(x.as_tensor(), kv.as_tensor(), p, s).unwrap();
            let theirs = x.as_tensor().conv2d(kv.as_tensor(), p, s, 1, 1).unwrap();
            assert_eq!(ours.dims(), theirs.dims());
            let wts = rand(&mut rng, ours.dims());
            let d = |a: &Tensor, b: &Tensor| {
                a.sub(b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap()
            };
            assert!(d(&ours, &theirs) < 1e-4);
            let g1 = (ours * &wts).unwrap().sum_all().unwrap().backward().unwrap();
            let g2 = (theirs * &wts).unwrap().sum_all().unwrap().backward().unwrap();
            for v in [&x, &kv] {
                let (a, c) = (g1.get(v.as_tensor()).unwrap(), g2.get(v.as_tensor()).unwrap());
                assert_eq!(a.dims(), c.dims());
                assert!(d(a, c) < 1e-3, "case {:?}: {}", (b, ci, co, h, w, k, p, s), d(a, c));
            }
            // An input that is not trained gets no gradient; the kernel's is the same.
            let plain = x.as_tensor().detach();
            let g3 =
                (conv2d(&plain, kv.as_tensor(), p, s).unwrap() * &wts).unwrap().sum_all().unwrap().backward().unwrap();
            assert!(g3.get(&plain).is_none());
            assert!(d(g3.get(kv.as_tensor()).unwrap(), g2.get(kv.as_tensor()).unwrap()) < 1e-3);
        }
    }
}
