//! The training path's max-pool (3×3, stride 2, padding 1: the ResNet stem's) as one op with its own
//! backward pass. Composed from candle's ops (pad, nine strided narrows, `maximum`) its backward pass was
//! nine full-size concatenations of zeros per tap and a comparison mask per `maximum`; here the backward
//! pass sends each output's gradient to the input that won its window.

use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor, bail};
use rayon::prelude::*;

/// `nn.MaxPool2d(3, stride=2, padding=1)` on `[B, C, H, W]` (padding never wins, as in torch), with its
/// gradient; f32 only.
pub fn max_pool_3x3_s2(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(MaxPool)
}

/// The op.
struct MaxPool;

/// Output size of a 3-wide, stride-2, padding-1 window over `n`.
fn out_len(n: usize) -> usize {
    (n + 2 - 3) / 2 + 1
}

/// Index (within the plane) of the first largest input of output `(oy, ox)`'s window, scanning rows then
/// columns as torch does.
#[inline]
fn argmax(plane: &[f32], w: usize, h: usize, oy: usize, ox: usize) -> usize {
    let (y0, x0) = ((2 * oy).saturating_sub(1), (2 * ox).saturating_sub(1));
    let (y1, x1) = ((2 * oy + 2).min(h), (2 * ox + 2).min(w));
    let (mut best, mut at) = (f32::NEG_INFINITY, y0 * w + x0);
    for y in y0..y1 {
        for x in x0..x1 {
            let v = plane[y * w + x];
            if v > best || v.is_nan() {
                best = v;
                at = y * w + x;
                if v.is_nan() {
                    return at;
                }
            }
        }
    }
    at
}

fn dims(l: &Layout) -> Result<(usize, usize, usize, usize)> {
    match l.dims() {
        &[b, c, h, w] if h > 0 && w > 0 => Ok((b, c, h, w)),
        d => bail!("max-pool (training): expected a non-empty [B, C, H, W], got {d:?}"),
    }
}

impl CustomOp1 for MaxPool {
    fn name(&self) -> &'static str {
        "max-pool-3x3-s2"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let CpuStorage::F32(v) = s else { bail!("max-pool (training): f32 tensors only") };
        let Some((a, e)) = l.contiguous_offsets() else { bail!("max-pool (training): contiguous input only") };
        let (b, c, h, w) = dims(l)?;
        let (ho, wo) = (out_len(h), out_len(w));
        let x = &v[a..e];
        let mut y = vec![0f32; b * c * ho * wo];
        y.par_chunks_mut(ho * wo).enumerate().for_each(|(p, out)| {
            let plane = &x[p * h * w..][..h * w];
            for oy in 0..ho {
                for ox in 0..wo {
                    out[oy * wo + ox] = plane[argmax(plane, w, h, oy, ox)];
                }
            }
        });
        Ok((CpuStorage::F32(y), Shape::from((b, c, ho, wo))))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let (b, c, h, w) = x.dims4()?;
        let (ho, wo) = (out_len(h), out_len(w));
        let xv: Vec<f32> = x.flatten_all()?.to_vec1()?;
        let g: Vec<f32> = grad.flatten_all()?.to_vec1()?;
        let mut dx = vec![0f32; xv.len()];
        dx.par_chunks_mut(h * w).enumerate().for_each(|(p, out)| {
            let plane = &xv[p * h * w..][..h * w];
            let gp = &g[p * ho * wo..][..ho * wo];
            for oy in 0..ho {
                for ox in 0..wo {
                    out[argmax(plane, w, h, oy, ox)] += gp[oy * wo + ox];
                }
            }
        });
        Ok(Some(Tensor::from_vec(dx, (b, c, h, w), x.device())?))
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Var};

    use super::*;
    use crate::model::weights::Prng;

    /// Values equal candle's max-pool over a −∞-padded input; each output's gradient lands on its window's
    /// first maximum (checked against a direct scan, ties included), on odd and even sizes.
    #[test]
    fn values_and_gradient_route_to_the_window_maximum() {
        let mut rng = Prng::new(9);
        for &(b, c, h, w) in &[(2, 3, 7, 9), (1, 2, 8, 8), (1, 1, 1, 5), (2, 2, 6, 3)] {
            let n = b * c * h * w;
            // Coarse values so that windows tie often.
            let v: Vec<f32> = (0..n).map(|_| (rng.normal() * 2.0).round() as f32).collect();
            let x = Var::from_tensor(&Tensor::from_vec(v.clone(), (b, c, h, w), &Device::Cpu).unwrap()).unwrap();
            let y = max_pool_3x3_s2(x.as_tensor()).unwrap();
            let (ho, wo) = (out_len(h), out_len(w));
            assert_eq!(y.dims(), &[b, c, ho, wo]);
            let padded = x
                .as_tensor()
                .pad_with_same(2, 1, 1)
                .unwrap()
                .pad_with_same(3, 1, 1)
                .unwrap()
                .max_pool2d_with_stride(3, 2)
                .unwrap();
            let diff = (&y - &padded).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap();
            assert_eq!(diff.to_scalar::<f32>().unwrap(), 0.0, "{:?}", (b, c, h, w));
            let wts: Vec<f32> = (0..b * c * ho * wo).map(|_| rng.normal() as f32).collect();
            let wt = Tensor::from_vec(wts.clone(), (b, c, ho, wo), &Device::Cpu).unwrap();
            let grads = (&y * &wt).unwrap().sum_all().unwrap().backward().unwrap();
            let got: Vec<f32> = grads.get(x.as_tensor()).unwrap().flatten_all().unwrap().to_vec1().unwrap();
            let mut want = vec![0f32; n];
            for p in 0..b * c {
                for oy in 0..ho {
                    for ox in 0..wo {
                        let mut best: Option<(usize, f32)> = None;
                        for iy in (2 * oy).saturating_sub(1)..(2 * oy + 2).min(h) {
                            for ix in (2 * ox).saturating_sub(1)..(2 * ox + 2).min(w) {
                                let k = p * h * w + iy * w + ix;
                                if best.is_none_or(|(_, bv)| v[k] > bv) {
                                    best = Some((k, v[k]));
                                }
                            }
                        }
                        want[best.unwrap().0] += wts[(p * ho + oy) * wo + ox];
                    }
                }
            }
            for (k, (a, e)) in got.iter().zip(&want).enumerate() {
                assert!((a - e).abs() < 1e-6, "{:?} element {k}: {a} vs {e}", (b, c, h, w));
            }
        }
    }
}
