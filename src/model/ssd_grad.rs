//! The training path's Mamba-2 scan, forward and backward, as the recurrence itself. The chunked SSD
//! ([`crate::model::mamba2::ssd_chunked`]) trades the sequential scan for `[chunk × chunk]` decay and
//! score matrices per head, which pays on a GPU; on the CPU, with the small states of the configurations
//! trained here (N = 8 or 16, head dims of 4 or 16), those matrices are many times the scan's own work,
//! and candle's backward pass through their broadcasts was a large share of a training step. The scan is
//! `S_t = e_t·S_{t−1} + dt_t·x_t ⊗ B_t`, `y_t = S_t·C_t` with `e_t = exp(dt_t·A)`; its gradient is the
//! same recurrence run backwards over the stored states.

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor, bail};
use rayon::prelude::*;

/// The scan's sizes.
#[derive(Clone, Copy, Debug)]
struct Dims {
    b: usize,
    l: usize,
    h: usize,
    p: usize,
    g: usize,
    n: usize,
}

impl Dims {
    /// Width of a row of the packed input: x (`h·p`), then B (`g·n`), then C (`g·n`).
    fn row(&self) -> usize {
        self.h * self.p + 2 * self.g * self.n
    }
}

/// `y = SSM(x, dt, A, B, C)` (no D skip), differentiable in all five. `xbc` `[b, L, h·p + 2·g·n]` holds
/// x, B and C side by side (Mamba-2's conv output), `dt` `[b, L, h]` (after softplus), `a` `[h]`
/// (negative). Returns `y` `[b, L, h, p]`. f32 only.
pub fn ssd_scan(xbc: &Tensor, dt: &Tensor, a: &Tensor, headdim: usize, ngroups: usize) -> Result<Tensor> {
    let (b, l, width) = xbc.dims3()?;
    let (_, _, h) = dt.dims3()?;
    let (p, g) = (headdim, ngroups);
    if g == 0 || h % g != 0 || width < h * p || (width - h * p) % (2 * g) != 0 || a.dims() != [h] {
        bail!(
            "ssd scan (training): xbc {:?}, dt {:?}, a {:?} do not fit {h} heads of {p}",
            xbc.dims(),
            dt.dims(),
            a.dims()
        );
    }
    let n = (width - h * p) / (2 * g);
    let op = Scan(Dims { b, l, h, p, g, n });
    xbc.contiguous()?.apply_op3(&dt.contiguous()?, &a.contiguous()?, op)
}

/// The op.
struct Scan(Dims);

fn f32s<'a>(s: &'a CpuStorage, l: &Layout) -> Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else { bail!("ssd scan (training): f32 tensors only") };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => bail!("ssd scan (training): contiguous tensors only"),
    }
}

impl Scan {
    /// Runs head `hi` of batch `bi` forward; `y` gets `[L, p]` outputs (row stride `h·p`), and `states`,
    /// when given, the state after every step (`[L, p, n]`).
    fn forward_head(
        &self,
        xbc: &[f32],
        dt: &[f32],
        a: f32,
        (bi, hi): (usize, usize),
        mut sink: impl FnMut(usize, &[f32]),
    ) {
        let Dims { l, h, p, g, n, .. } = self.0;
        let (row, gi) = (self.0.row(), hi / (h / g));
        let mut s = vec![0f32; p * n];
        for t in 0..l {
            let r = &xbc[(bi * l + t) * row..][..row];
            let (x, bm) = (&r[hi * p..][..p], &r[h * p + gi * n..][..n]);
            let dtt = dt[(bi * l + t) * h + hi];
            let e = (dtt * a).exp();
            for pi in 0..p {
                let xs = dtt * x[pi];
                for (sv, &bv) in s[pi * n..(pi + 1) * n].iter_mut().zip(bm) {
                    *sv = e * *sv + xs * bv;
                }
            }
            sink(t, &s);
        }
    }
}

impl CustomOp3 for Scan {
    fn name(&self) -> &'static str {
        "ssd-scan-train"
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
        let (xbc, dt, a) = (f32s(s1, l1)?, f32s(s2, l2)?, f32s(s3, l3)?);
        let Dims { b, l, h, p, g, n } = self.0;
        let row = self.0.row();
        // One task per (batch, head), each writing its own [L, p] outputs; gathered into [b, L, h, p].
        let per: Vec<Vec<f32>> = (0..b * h)
            .into_par_iter()
            .map(|k| {
                let (bi, hi) = (k / h, k % h);
                let gi = hi / (h / g);
                let mut y = vec![0f32; l * p];
                self.forward_head(xbc, dt, a[hi], (bi, hi), |t, s| {
                    let c = &xbc[(bi * l + t) * row + h * p + g * n + gi * n..][..n];
                    for pi in 0..p {
                        y[t * p + pi] = s[pi * n..(pi + 1) * n].iter().zip(c).map(|(sv, cv)| sv * cv).sum();
                    }
                });
                y
            })
            .collect();
        let mut y = vec![0f32; b * l * h * p];
        for (k, yk) in per.iter().enumerate() {
            let (bi, hi) = (k / h, k % h);
            for t in 0..l {
                y[((bi * l + t) * h + hi) * p..][..p].copy_from_slice(&yk[t * p..(t + 1) * p]);
            }
        }
        Ok((CpuStorage::F32(y), Shape::from((b, l, h, p))))
    }

    fn bwd(
        &self,
        xbc: &Tensor,
        dt: &Tensor,
        a: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let Dims { b, l, h, p, g, n } = self.0;
        let row = self.0.row();
        let hg = h / g;
        let xv: Vec<f32> = xbc.flatten_all()?.to_vec1()?;
        let dtv: Vec<f32> = dt.flatten_all()?.to_vec1()?;
        let av: Vec<f32> = a.to_vec1()?;
        let dy: Vec<f32> = grad.contiguous()?.flatten_all()?.to_vec1()?;
        // One task per (batch, group): B and C are shared by the group's heads, so their gradients sum
        // over those heads inside one task. Each task returns its rows' gradients and its share of dA.
        struct Part {
            dxbc: Vec<f32>, // [L, row] of this batch, only this group's columns written
            ddt: Vec<f32>,  // [L, h], only this group's heads written
            da: Vec<f32>,   // [h]
        }
        let parts: Vec<Part> = (0..b * g)
            .into_par_iter()
            .map(|k| {
                let (bi, gi) = (k / g, k % g);
                let mut part = Part { dxbc: vec![0f32; l * row], ddt: vec![0f32; l * h], da: vec![0f32; h] };
                let mut states = vec![0f32; l * p * n];
                for hi in gi * hg..(gi + 1) * hg {
                    self.forward_head(&xv, &dtv, av[hi], (bi, hi), |t, s| {
                        states[t * p * n..(t + 1) * p * n].copy_from_slice(s);
                    });
                    let mut ds = vec![0f32; p * n];
                    let mut da = 0f64;
                    for t in (0..l).rev() {
                        let r = &xv[(bi * l + t) * row..][..row];
                        let (xo, bo, co) = (hi * p, h * p + gi * n, h * p + g * n + gi * n);
                        let (x, bm, c) = (&r[xo..xo + p], &r[bo..bo + n], &r[co..co + n]);
                        let dyt = &dy[((bi * l + t) * h + hi) * p..][..p];
                        let dtt = dtv[(bi * l + t) * h + hi];
                        let e = (dtt * av[hi]).exp();
                        let st = &states[t * p * n..(t + 1) * p * n];
                        let drow = &mut part.dxbc[t * row..(t + 1) * row];
                        // y_t = S_t·C_t.
                        for pi in 0..p {
                            for ni in 0..n {
                                ds[pi * n + ni] += dyt[pi] * c[ni];
                                drow[co + ni] += dyt[pi] * st[pi * n + ni];
                            }
                        }
                        // S_t = e·S_{t−1} + dt·x ⊗ B.
                        let (mut de, mut dxb) = (0f32, 0f32);
                        for pi in 0..p {
                            let mut dxp = 0f32;
                            for ni in 0..n {
                                let d = ds[pi * n + ni];
                                if t > 0 {
                                    de += d * states[(t - 1) * p * n + pi * n + ni];
                                }
                                dxb += d * x[pi] * bm[ni];
                                dxp += d * bm[ni];
                                drow[bo + ni] += dtt * d * x[pi];
                            }
                            drow[xo + pi] += dtt * dxp;
                        }
                        part.ddt[t * h + hi] = dxb + de * e * av[hi];
                        da += f64::from(de * e * dtt);
                        for d in ds.iter_mut() {
                            *d *= e;
                        }
                    }
                    part.da[hi] = da as f32;
                }
                part
            })
            .collect();
        let mut dxbc = vec![0f32; b * l * row];
        let mut ddt = vec![0f32; b * l * h];
        let mut da = vec![0f32; h];
        for (k, part) in parts.iter().enumerate() {
            let (bi, gi) = (k / g, k % g);
            for t in 0..l {
                let dst = &mut dxbc[(bi * l + t) * row..][..row];
                let src = &part.dxbc[t * row..(t + 1) * row];
                for (lo, len) in [(gi * hg * p, hg * p), (h * p + gi * n, n), (h * p + g * n + gi * n, n)] {
                    dst[lo..lo + len].copy_from_slice(&src[lo..lo + len]);
                }
                for hi in gi * hg..(gi + 1) * hg {
                    ddt[(bi * l + t) * h + hi] = part.ddt[t * h + hi];
                }
            }
            let heads = gi * hg..(gi + 1) * hg;
            for (d, pd) in da[heads.clone()].iter_mut().zip(&part.da[heads]) {
                *d += pd;
            }
        }
        let dev = xbc.device();
        Ok((
            Some(Tensor::from_vec(dxbc, (b, l, row), dev)?),
            Some(Tensor::from_vec(ddt, (b, l, h), dev)?),
            Some(Tensor::from_vec(da, h, dev)?),
        ))
    }
}

#[cfg(test)]
mod tests {
    use candle_core::Var;

    use super::*;
    use crate::model::mamba2::ssd_chunked;
    use crate::model::tests::{max_rel, normal_tensor};
    use crate::model::weights::Prng;

    /// Output and the gradients of x, B, C (through the packed input), dt and A equal the chunked SSD's
    /// under candle's backward, for one and two groups and sequences shorter and longer than a chunk.
    #[test]
    fn equals_the_chunked_ssd_and_its_gradients() {
        let mut rng = Prng::new(17);
        for &(b, l, h, p, g, n, q) in &[(2, 7, 4, 3, 1, 5, 4), (1, 19, 6, 2, 2, 4, 8), (2, 5, 2, 4, 1, 3, 16)] {
            let row = h * p + 2 * g * n;
            let xbc = Var::from_tensor(&normal_tensor(&mut rng, &[b, l, row], 0.8, 0.0)).unwrap();
            // dt > 0 and A < 0, as softplus and −exp give them.
            let dt = Var::from_tensor(&normal_tensor(&mut rng, &[b, l, h], 0.2, 0.6).abs().unwrap()).unwrap();
            let a = Var::from_tensor(&normal_tensor(&mut rng, &[h], 0.5, -1.0).abs().unwrap().neg().unwrap()).unwrap();
            let ours = ssd_scan(xbc.as_tensor(), dt.as_tensor(), a.as_tensor(), p, g).unwrap();
            let xt = xbc.as_tensor();
            let x = xt.narrow(2, 0, h * p).unwrap().reshape((b, l, h, p)).unwrap();
            let bm = xt.narrow(2, h * p, g * n).unwrap().reshape((b, l, g, n)).unwrap();
            let cm = xt.narrow(2, h * p + g * n, g * n).unwrap().reshape((b, l, g, n)).unwrap();
            let (theirs, _) = ssd_chunked(&x, dt.as_tensor(), a.as_tensor(), &bm, &cm, q).unwrap();
            let case = (b, l, h, p, g, n, q);
            assert!(max_rel(&ours, &theirs) < 1e-5, "{case:?}: {}", max_rel(&ours, &theirs));
            let wts = normal_tensor(&mut rng, ours.dims(), 1.0, 0.0);
            let g1 = (ours * &wts).unwrap().sum_all().unwrap().backward().unwrap();
            let g2 = (theirs * &wts).unwrap().sum_all().unwrap().backward().unwrap();
            for (name, v) in [("xbc", &xbc), ("dt", &dt), ("a", &a)] {
                let (o, e) = (g1.get(v.as_tensor()).unwrap(), g2.get(v.as_tensor()).unwrap());
                assert_eq!(o.dims(), e.dims());
                assert!(max_rel(o, e) < 1e-4, "{case:?} {name}: {}", max_rel(o, e));
            }
        }
    }
}
