//! The training path's 2-D convolution: candle's forward, with a backward pass built from convolutions and
//! matrix products. Candle differentiates `conv2d` through `conv_transpose2d`, which on the CPU is a scalar loop
//! parallel only over the input channels (three for the camera stem), and computes the kernel gradient as a
//! convolution whose "kernel" is the whole output map. Here the input gradient is a plain convolution of
//! the (zero-dilated, for strides above one) output gradient with the flipped, transposed kernel, and the
//! kernel gradient is one matrix product per kernel tap over the batch's pixels.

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

/// A storage and layout as an owned tensor (a copy; the op's forward runs on tensors).
fn to_tensor(s: &CpuStorage, l: &Layout) -> Result<Tensor> {
    let CpuStorage::F32(v) = s else { candle_core::bail!("conv2d (training): f32 tensors only") };
    let data: Vec<f32> = match l.contiguous_offsets() {
        Some((a, b)) => v[a..b].to_vec(),
        None => {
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
            out
        }
    };
    Tensor::from_vec(data, l.shape().clone(), &candle_core::Device::Cpu)
}

impl CustomOp2 for Conv2dOp {
    fn name(&self) -> &'static str {
        "conv2d-train"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = to_tensor(s1, l1)?;
        let k = to_tensor(s2, l2)?;
        let y = x.conv2d(&k, self.padding, self.stride, 1, 1)?;
        let shape = y.shape().clone();
        Ok((CpuStorage::F32(y.flatten_all()?.to_vec1::<f32>()?), shape))
    }

    fn bwd(&self, x: &Tensor, k: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        // The camera and LiDAR rasters need no gradient: skip the input gradient where nothing upstream
        // is trained (candle computes it regardless).
        let wants_x = x.track_op();
        let (x, k, g) = (x.detach(), k.detach(), grad.detach().contiguous()?);
        let (b, ci, h, w) = x.dims4()?;
        let (co, _, kh, kw) = k.dims4()?;
        let (_, _, oh, ow) = g.dims4()?;
        let (p, s) = (self.padding, self.stride);

        let gx = if wants_x { Some(input_grad(&g, &k, (h, w), p, s)?) } else { None };

        // Kernel gradient: one product [Co, N] × [N, Ci·K·K] over the N = B·OH·OW output pixels, with the
        // input's patches gathered once (im2col).
        let cols = im2col(&x, kh, kw, p, s, oh, ow)?;
        let gm = g.permute((1, 0, 2, 3))?.reshape((co, b * oh * ow))?;
        let gk = gm.matmul(&cols)?.reshape((co, ci, kh, kw))?;
        Ok((gx, Some(gk)))
    }
}

/// The input gradient: the output gradient dilated by the stride, then a full correlation with the flipped
/// kernel whose input and output channels are swapped.
fn input_grad(g: &Tensor, k: &Tensor, (h, w): (usize, usize), p: usize, s: usize) -> Result<Tensor> {
    let (b, co, oh, ow) = g.dims4()?;
    let (_, _, kh, kw) = k.dims4()?;
    let gd = if s == 1 {
        g.clone()
    } else {
        g.reshape((b, co, oh, 1, ow, 1))?
            .pad_with_zeros(3, 0, s - 1)?
            .pad_with_zeros(5, 0, s - 1)?
            .reshape((b, co, oh * s, ow * s))?
            .narrow(2, 0, (oh - 1) * s + 1)?
            .narrow(3, 0, (ow - 1) * s + 1)?
    };
    let rev = |n: usize| Tensor::from_vec((0..n as u32).rev().collect::<Vec<u32>>(), n, &candle_core::Device::Cpu);
    let kf = k.index_select(&rev(kh)?, 2)?.index_select(&rev(kw)?, 3)?.transpose(0, 1)?.contiguous()?;
    if kh - 1 < p || kw - 1 < p {
        candle_core::bail!("conv2d (training): padding {p} larger than kernel − 1 is not supported");
    }
    // Input rows past the dilated map's reach (when (H + 2p − K) is not a multiple of the stride) still feed
    // the last window: extend the map by that many zero rows (torch's `output_padding`).
    let (rh, rw) = (h + 2 * p - ((oh - 1) * s + kh), w + 2 * p - ((ow - 1) * s + kw));
    let full = gd.pad_with_zeros(2, kh - 1 - p, kh - 1 - p + rh)?.pad_with_zeros(3, kw - 1 - p, kw - 1 - p + rw)?;
    full.conv2d(&kf, 0, 1, 1, 1)
}

/// The patches of `x` `[B, Ci, H, W]` under every output pixel: `[B·OH·OW, Ci·KH·KW]`, columns ordered
/// (channel, row, column) as the kernel's elements are; zero outside the input (the padding).
fn im2col(x: &Tensor, kh: usize, kw: usize, p: usize, s: usize, oh: usize, ow: usize) -> Result<Tensor> {
    use rayon::prelude::*;
    let (b, ci, h, w) = x.dims4()?;
    let xv: Vec<f32> = x.flatten_all()?.to_vec1()?;
    let width = ci * kh * kw;
    let mut cols = vec![0f32; b * oh * ow * width];
    cols.par_chunks_mut(ow * width).enumerate().for_each(|(row, out)| {
        let (bi, oy) = (row / oh, row % oh);
        for ox in 0..ow {
            let dst = &mut out[ox * width..(ox + 1) * width];
            for c in 0..ci {
                let plane = &xv[(bi * ci + c) * h * w..(bi * ci + c + 1) * h * w];
                for ky in 0..kh {
                    let iy = (oy * s + ky) as isize - p as isize;
                    if iy < 0 || iy >= h as isize {
                        continue;
                    }
                    let src = &plane[iy as usize * w..(iy as usize + 1) * w];
                    for kx in 0..kw {
                        let ix = (ox * s + kx) as isize - p as isize;
                        if ix >= 0 && ix < w as isize {
                            dst[(c * kh + ky) * kw + kx] = src[ix as usize];
                        }
                    }
                }
            }
        }
    });
    Tensor::from_vec(cols, (b * oh * ow, width), x.device())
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
