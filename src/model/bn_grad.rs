//! The training path's BatchNorm: batch statistics, normalisation and affine, then optionally a residual
//! add and the ReLU, as one op with its own backward pass. Composed from candle's ops the same layer makes
//! about twenty passes over the activation forward and backward (three strided mean reductions, broadcasts
//! whose gradients are strided sums, a zero-initialised gradient for every intermediate), and those
//! passes were a large share of a training step's time. Here the forward pass reads the input twice (statistics,
//! output) and the backward pass reads it twice (per-channel sums, input gradient).

use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Storage, Tensor, bail};
use rayon::prelude::*;

/// Per-channel statistics of one batch: the mean and the biased variance (what the normalisation uses).
#[derive(Debug, Clone)]
pub struct BatchStats {
    /// Mean over batch, rows and columns.
    pub mean: Vec<f32>,
    /// Biased variance over batch, rows and columns.
    pub var: Vec<f32>,
    /// Values per channel (`B·H·W`).
    pub count: usize,
}

/// Training-mode BatchNorm of `x` `[B, C, H, W]` with the affine `weight` and `bias` `[C]`, then
/// `+ residual` (same shape as `x`) when given, then ReLU when `relu`. Differentiable in `x`, `weight`,
/// `bias` and `residual`. Returns the output and the batch statistics (for the running ones). f32 only.
pub fn batch_norm_train(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    eps: f64,
    residual: Option<&Tensor>,
    relu: bool,
) -> Result<(Tensor, BatchStats)> {
    let x = x.contiguous()?;
    let (b, c, h, w) = x.dims4()?;
    if weight.dims() != [c] || bias.dims() != [c] {
        bail!("batch norm (training): weight and bias must be [{c}]");
    }
    let hw = h * w;
    let (mean, var) = with_f32(&x, |v| Ok(channel_stats(v, b, c, hw)))?;
    let invstd: Vec<f32> = var.iter().map(|&v| (1.0 / (v + eps).sqrt()) as f32).collect();
    let stats = BatchStats {
        mean: mean.iter().map(|&m| m as f32).collect(),
        var: var.iter().map(|&v| v as f32).collect(),
        count: b * hw,
    };
    let op = BnOp { mean: stats.mean.clone(), invstd, relu, c, hw };
    // Weight and bias travel as one [2C] argument, so that the residual fits in a three-argument op.
    let wb = Tensor::cat(&[weight, bias], 0)?;
    let y = match residual {
        None => x.apply_op2(&wb, op)?,
        Some(r) => {
            if r.dims() != x.dims() {
                bail!("batch norm (training): the residual is {:?}, the input {:?}", r.dims(), x.dims());
            }
            x.apply_op3(&wb, &r.contiguous()?, op)?
        }
    };
    Ok((y, stats))
}

/// Runs `f` on the tensor's f32 values (the tensor must be contiguous).
fn with_f32<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> Result<R>) -> Result<R> {
    let (s, l) = t.storage_and_layout();
    let Storage::Cpu(CpuStorage::F32(v)) = &*s else { bail!("batch norm (training): f32 CPU tensors only") };
    slice(v, l).and_then(f)
}

/// The contiguous values a layout covers.
fn slice<'a>(v: &'a [f32], l: &Layout) -> Result<&'a [f32]> {
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => bail!("batch norm (training): contiguous tensors only"),
    }
}

/// The f32 values of a CPU storage.
fn f32s(s: &CpuStorage) -> Result<&[f32]> {
    match s {
        CpuStorage::F32(v) => Ok(v),
        _ => bail!("batch norm (training): f32 tensors only"),
    }
}

/// Per-channel mean and biased variance, accumulated in f64 (one pass: sum and sum of squares).
fn channel_stats(x: &[f32], b: usize, c: usize, hw: usize) -> (Vec<f64>, Vec<f64>) {
    let n = (b * hw).max(1) as f64;
    (0..c)
        .into_par_iter()
        .map(|ch| {
            let (mut s, mut q) = (0f64, 0f64);
            for bi in 0..b {
                let (ps, pq) = sums(&x[(bi * c + ch) * hw..][..hw]);
                s += ps;
                q += pq;
            }
            let mean = s / n;
            (mean, (q / n - mean * mean).max(0.0))
        })
        .unzip()
}

/// Σx and Σx² of a run, in f64 over four lanes.
fn sums(run: &[f32]) -> (f64, f64) {
    let (mut s, mut q) = ([0f64; 4], [0f64; 4]);
    let mut chunks = run.chunks_exact(4);
    for ch in &mut chunks {
        for k in 0..4 {
            let v = f64::from(ch[k]);
            s[k] += v;
            q[k] += v * v;
        }
    }
    for &v in chunks.remainder() {
        let v = f64::from(v);
        s[0] += v;
        q[0] += v * v;
    }
    (s.iter().sum(), q.iter().sum())
}

/// The op: its statistics are computed before it runs, so the backward pass has them.
struct BnOp {
    mean: Vec<f32>,
    invstd: Vec<f32>,
    relu: bool,
    c: usize,
    hw: usize,
}

impl BnOp {
    /// `y = x·γ·σ⁻¹ + (β − μ·γ·σ⁻¹) [+ r]`, then ReLU, plane by plane.
    fn forward(&self, x: &[f32], wb: &[f32], r: Option<&[f32]>) -> Vec<f32> {
        let (c, hw) = (self.c, self.hw);
        let mut y = vec![0f32; x.len()];
        y.par_chunks_mut(hw).enumerate().for_each(|(plane, out)| {
            let ch = plane % c;
            let scale = wb[ch] * self.invstd[ch];
            let shift = wb[c + ch] - self.mean[ch] * scale;
            let src = &x[plane * hw..][..hw];
            match r {
                Some(r) => {
                    let r = &r[plane * hw..][..hw];
                    for ((o, &v), &a) in out.iter_mut().zip(src).zip(r) {
                        *o = v * scale + shift + a;
                    }
                }
                None => {
                    for (o, &v) in out.iter_mut().zip(src) {
                        *o = v * scale + shift;
                    }
                }
            }
            if self.relu {
                for o in out.iter_mut() {
                    *o = o.max(0.0);
                }
            }
        });
        y
    }

    /// The gradients of `x`, of `[γ, β]` and of the residual (the gradient that reaches the sum).
    fn backward(&self, x: &Tensor, wb: &Tensor, y: &Tensor, grad: &Tensor) -> Result<(Tensor, Tensor, Tensor)> {
        let (c, hw) = (self.c, self.hw);
        let grad = grad.contiguous()?;
        let wb: Vec<f32> = wb.to_vec1()?;
        // The gradient at the sum: ReLU passes it where the output is positive.
        let g: Vec<f32> = with_f32(&grad, |gv| {
            if !self.relu {
                return Ok(gv.to_vec());
            }
            with_f32(y, |yv| {
                Ok(gv.par_iter().zip(yv.par_iter()).map(|(&g, &o)| if o > 0.0 { g } else { 0.0 }).collect())
            })
        })?;
        let planes = g.len() / hw.max(1);
        let b = planes / c.max(1);
        let n = (b * hw).max(1) as f64;
        let (dx, sg, sgx) = with_f32(x, |xv| {
            // Per channel: Σg and Σg·(x − μ).
            let (sg, sgx): (Vec<f64>, Vec<f64>) = (0..c)
                .into_par_iter()
                .map(|ch| {
                    let m = self.mean[ch];
                    let (mut s, mut sx) = (0f64, 0f64);
                    for bi in 0..b {
                        let o = (bi * c + ch) * hw;
                        let (gr, xr) = (&g[o..o + hw], &xv[o..o + hw]);
                        // Eight f32 lanes per run (so the loop vectorises), summed into f64 per run.
                        let (mut ps, mut px) = ([0f32; 8], [0f32; 8]);
                        let (gc, xc) = (gr.chunks_exact(8), xr.chunks_exact(8));
                        let (gt, xt) = (gc.remainder(), xc.remainder());
                        for (g8, x8) in gc.zip(xc) {
                            for k in 0..8 {
                                ps[k] += g8[k];
                                px[k] += g8[k] * (x8[k] - m);
                            }
                        }
                        for (&gi, &xi) in gt.iter().zip(xt) {
                            ps[0] += gi;
                            px[0] += gi * (xi - m);
                        }
                        s += ps.iter().map(|&v| f64::from(v)).sum::<f64>();
                        sx += px.iter().map(|&v| f64::from(v)).sum::<f64>();
                    }
                    (s, sx)
                })
                .unzip();
            // dx = γσ⁻¹ · (g − Σg/N − (x − μ)·σ⁻²·Σg(x − μ)/N).
            let mut dx = vec![0f32; xv.len()];
            dx.par_chunks_mut(hw).enumerate().for_each(|(plane, out)| {
                let ch = plane % c;
                let is = self.invstd[ch];
                let k = wb[ch] * is;
                let mg = (sg[ch] / n) as f32;
                let mgx = (f64::from(is * is) * sgx[ch] / n) as f32;
                let m = self.mean[ch];
                let o = plane * hw;
                for ((d, &gi), &xi) in out.iter_mut().zip(&g[o..o + hw]).zip(&xv[o..o + hw]) {
                    *d = k * (gi - mg - (xi - m) * mgx);
                }
            });
            Ok((dx, sg, sgx))
        })?;
        let mut dwb = vec![0f32; 2 * c];
        for ch in 0..c {
            dwb[ch] = (f64::from(self.invstd[ch]) * sgx[ch]) as f32;
            dwb[c + ch] = sg[ch] as f32;
        }
        let dev = x.device();
        Ok((
            Tensor::from_vec(dx, x.dims(), dev)?,
            Tensor::from_vec(dwb, 2 * c, dev)?,
            Tensor::from_vec(g, x.dims(), dev)?,
        ))
    }
}

impl CustomOp2 for BnOp {
    fn name(&self) -> &'static str {
        "batch-norm-train"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (x, wb) = (slice(f32s(s1)?, l1)?, slice(f32s(s2)?, l2)?);
        Ok((CpuStorage::F32(self.forward(x, wb, None)), l1.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, wb: &Tensor, res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (dx, dwb, _) = self.backward(x, wb, res, grad)?;
        Ok((Some(dx), Some(dwb)))
    }
}

impl CustomOp3 for BnOp {
    fn name(&self) -> &'static str {
        "batch-norm-add-train"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (x, wb, r) = (slice(f32s(s1)?, l1)?, slice(f32s(s2)?, l2)?, slice(f32s(s3)?, l3)?);
        Ok((CpuStorage::F32(self.forward(x, wb, Some(r))), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        wb: &Tensor,
        _r: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (dx, dwb, dr) = self.backward(x, wb, res, grad)?;
        Ok((Some(dx), Some(dwb), Some(dr)))
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Var};

    use super::*;
    use crate::model::tests::{max_rel, normal_tensor};
    use crate::model::weights::Prng;

    /// BatchNorm in training mode from candle's ops: the definition the fused op must equal.
    fn composed(x: &Tensor, w: &Tensor, b: &Tensor, eps: f64, r: Option<&Tensor>, relu: bool) -> Tensor {
        let c = x.dim(1).unwrap();
        let mean = x.mean_keepdim(0).unwrap().mean_keepdim(2).unwrap().mean_keepdim(3).unwrap();
        let xc = x.broadcast_sub(&mean).unwrap();
        let var = xc.sqr().unwrap().mean_keepdim(0).unwrap().mean_keepdim(2).unwrap().mean_keepdim(3).unwrap();
        let xn = xc.broadcast_div(&(var + eps).unwrap().sqrt().unwrap()).unwrap();
        let mut y = xn
            .broadcast_mul(&w.reshape((1, c, 1, 1)).unwrap())
            .unwrap()
            .broadcast_add(&b.reshape((1, c, 1, 1)).unwrap())
            .unwrap();
        if let Some(r) = r {
            y = (y + r).unwrap();
        }
        if relu { y.relu().unwrap() } else { y }
    }

    /// Values, statistics and the gradients of input, weight, bias and residual equal the composed layer,
    /// with and without the residual and the ReLU, on odd sizes and on inputs with a large mean.
    #[test]
    fn equals_the_composed_layer_and_its_gradients() {
        let mut rng = Prng::new(11);
        for &(b, c, h, w, offset) in &[(2, 3, 5, 7, 0.0), (3, 4, 1, 9, 3.0), (1, 5, 6, 6, -2.0), (4, 2, 3, 1, 0.5)] {
            for (residual, relu) in [(false, false), (false, true), (true, true), (true, false)] {
                let x = Var::from_tensor(&normal_tensor(&mut rng, &[b, c, h, w], 1.5, offset)).unwrap();
                let wt = Var::from_tensor(&normal_tensor(&mut rng, &[c], 0.5, 1.0)).unwrap();
                let bs = Var::from_tensor(&normal_tensor(&mut rng, &[c], 0.5, 0.0)).unwrap();
                let r = Var::from_tensor(&normal_tensor(&mut rng, &[b, c, h, w], 1.0, 0.0)).unwrap();
                let rr = residual.then(|| r.as_tensor());
                let (ours, stats) =
                    batch_norm_train(x.as_tensor(), wt.as_tensor(), bs.as_tensor(), 1e-5, rr, relu).unwrap();
                let theirs = composed(x.as_tensor(), wt.as_tensor(), bs.as_tensor(), 1e-5, rr, relu);
                let case = (b, c, h, w, offset, residual, relu);
                assert!(max_rel(&ours, &theirs) < 1e-5, "{case:?}: {}", max_rel(&ours, &theirs));
                let mean: Vec<f32> = x
                    .as_tensor()
                    .mean_keepdim(0)
                    .unwrap()
                    .mean_keepdim(2)
                    .unwrap()
                    .mean_keepdim(3)
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1()
                    .unwrap();
                for (a, e) in stats.mean.iter().zip(&mean) {
                    assert!((a - e).abs() < 1e-5, "{case:?}: mean {a} vs {e}");
                }
                assert_eq!(stats.count, b * h * w);
                let wts = normal_tensor(&mut rng, ours.dims(), 1.0, 0.0);
                let g1 = (ours * &wts).unwrap().sum_all().unwrap().backward().unwrap();
                let g2 = (theirs * &wts).unwrap().sum_all().unwrap().backward().unwrap();
                let mut vars = vec![&x, &wt, &bs];
                if residual {
                    vars.push(&r);
                }
                for v in vars {
                    let (a, e) = (g1.get(v.as_tensor()).unwrap(), g2.get(v.as_tensor()).unwrap());
                    assert_eq!(a.dims(), e.dims());
                    assert!(max_rel(a, e) < 1e-4, "{case:?}: gradient {}", max_rel(a, e));
                }
                if !residual {
                    assert!(g1.get(r.as_tensor()).is_none());
                }
            }
        }
    }

    /// The input gradient against central finite differences of a float64 evaluation of the layer, so the
    /// test does not lean on candle's backward either.
    #[test]
    fn input_gradient_matches_finite_differences() {
        let (b, c, h, w) = (2, 2, 3, 4);
        let mut rng = Prng::new(5);
        let xs: Vec<f64> = (0..b * c * h * w).map(|_| rng.normal()).collect();
        let wts: Vec<f64> = (0..xs.len()).map(|_| rng.normal()).collect();
        let (gamma, beta) = ([1.3, -0.7], [0.2, -0.1]);
        let eps = 1e-5;
        // Σ wts·ReLU(BN(x)) in f64.
        let f = |x: &[f64]| -> f64 {
            let hw = h * w;
            let mut total = 0.0;
            for ch in 0..c {
                let vals: Vec<(usize, f64)> =
                    (0..b).flat_map(|bi| (0..hw).map(move |i| (bi * c + ch) * hw + i)).map(|k| (k, x[k])).collect();
                let n = vals.len() as f64;
                let m = vals.iter().map(|v| v.1).sum::<f64>() / n;
                let var = vals.iter().map(|v| (v.1 - m).powi(2)).sum::<f64>() / n;
                for (k, v) in vals {
                    total += wts[k] * ((v - m) / (var + eps).sqrt() * gamma[ch] + beta[ch]).max(0.0);
                }
            }
            total
        };
        let dev = Device::Cpu;
        let x = Var::from_tensor(
            &Tensor::from_vec(xs.iter().map(|&v| v as f32).collect::<Vec<f32>>(), (b, c, h, w), &dev).unwrap(),
        )
        .unwrap();
        let gt = Tensor::from_vec(gamma.map(|v| v as f32).to_vec(), c, &dev).unwrap();
        let bt = Tensor::from_vec(beta.map(|v| v as f32).to_vec(), c, &dev).unwrap();
        let wt = Tensor::from_vec(wts.iter().map(|&v| v as f32).collect::<Vec<f32>>(), (b, c, h, w), &dev).unwrap();
        let (y, _) = batch_norm_train(x.as_tensor(), &gt, &bt, eps, None, true).unwrap();
        let grads = (y * wt).unwrap().sum_all().unwrap().backward().unwrap();
        let g: Vec<f32> = grads.get(x.as_tensor()).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        for k in 0..xs.len() {
            let step = 1e-6;
            let (mut p, mut m) = (xs.clone(), xs.clone());
            p[k] += step;
            m[k] -= step;
            let fd = (f(&p) - f(&m)) / (2.0 * step);
            assert!((f64::from(g[k]) - fd).abs() < 1e-3 * (1.0 + fd.abs()), "element {k}: {} vs {fd}", g[k]);
        }
    }
}
