//! Dense layers on the block kernels, for the projections of the fusion (Mamba-2 or GPT) and of
//! the decoder at inference.

use rayon::prelude::*;

use super::{Elem, Precision, padded_channels};
use crate::kernels::{self, Bf16, BlockA, HALF, Isa, MB, NB};

/// `y = x·Wᵀ + b` with `W` packed once, at one element type.
#[derive(Debug)]
pub struct PackedT<T> {
    k: usize,
    kp: usize,
    n: usize,
    np: usize,
    isa: Isa,
    panels: Vec<T>,
    /// Split panels instead of `panels` when fp32 runs on [`Isa::AmxBf16x3`].
    split: Vec<Bf16>,
    bias: Vec<f32>,
}

impl<T: Elem> PackedT<T> {
    fn new(w: &[f32], (n, k): (usize, usize), bias: Option<&[f32]>, isa: Isa) -> Self {
        assert_eq!(w.len(), n * k, "linear weight size");
        let (kp, np) = (padded_channels(k), padded_channels(n));
        let mut wt = vec![0f32; kp * np];
        for j in 0..n {
            for kk in 0..k {
                wt[kk * np + j] = w[j * k + kk];
            }
        }
        let mut b = vec![0f32; np];
        if let Some(bias) = bias {
            b[..n].copy_from_slice(bias);
        }
        let split = T::PRECISION == Precision::Fp32 && isa == Isa::AmxBf16x3;
        let (panels, split) = if split {
            (Vec::new(), kernels::pack_split(&wt, 1, kp, np))
        } else {
            (T::pack(&wt, 1, kp, np), Vec::new())
        };
        Self { k, kp, n, np, isa, panels, split, bias: b }
    }

    fn forward(&self, x: &[f32], m: usize) -> Vec<f32> {
        let (k, kp, n) = (self.k, self.kp, self.n);
        assert_eq!(x.len(), m * k, "linear input size");
        // The rows, rounded to the kernel's element type, padded to whole blocks and to `kp`.
        // Only the operand the panels read is built: the split kernel's rows are each row's `kp` high parts,
        // then its `kp` low parts, split straight from the f32 input.
        let mp = m.div_ceil(MB) * MB;
        let split = !self.split.is_empty();
        let mut a = vec![T::default(); if split { 0 } else { mp * kp }];
        a.par_chunks_mut(kp).zip(x.par_chunks(k)).for_each(|(dst, src)| {
            for (d, s) in dst.iter_mut().zip(src) {
                *d = T::from_f32(*s);
            }
        });
        let mut sa = vec![Bf16::default(); if split { 2 * mp * kp } else { 0 }];
        sa.par_chunks_mut(2 * kp).zip(x.par_chunks(k)).for_each(|(dst, src)| {
            let (hi, lo) = dst.split_at_mut(kp);
            for ((h, l), &v) in hi.iter_mut().zip(lo.iter_mut()).zip(src) {
                (*h, *l) = kernels::split_one(v);
            }
        });
        // One task per 32 × 32 output block (rows × columns), so that a short input (the
        // decoder's 31 queries: one row block) still spreads over every thread.
        let nbs = self.np / NB;
        let mut tiles = vec![0f32; mp / MB * nbs * MB * NB];
        tiles.par_chunks_mut(MB * NB).enumerate().for_each(|(i, tile)| {
            let (blk, nb) = (i / nbs, i % nbs);
            let acc: &mut [f32; MB * NB] = tile.try_into().expect("tiles are MB × NB");
            let base = blk * MB * kp;
            if !split {
                let a = BlockA { a: &a, base: [base, base + HALF * kp], lda: kp, taps: &[0], k: kp };
                let plen = kernels::panel_len(1, kp);
                T::block(self.isa, &a, &self.panels[nb * plen..(nb + 1) * plen], acc);
            } else {
                let a = BlockA { a: &sa, base: [2 * base, 2 * (base + HALF * kp)], lda: 2 * kp, taps: &[0], k: kp };
                let plen = kernels::split_panel_len(1, kp);
                kernels::split_block(self.isa, &a, &self.split[nb * plen..(nb + 1) * plen], acc);
            }
        });
        let mut y = vec![0f32; m * n];
        y.par_chunks_mut(n).enumerate().for_each(|(r, row)| {
            let (blk, i) = (r / MB, r % MB);
            for (nb, dst) in row.chunks_mut(NB).enumerate() {
                let tile = &tiles[((blk * nbs + nb) * MB + i) * NB..][..dst.len()];
                for ((d, &v), &b) in dst.iter_mut().zip(tile).zip(&self.bias[nb * NB..]) {
                    *d = v + b;
                }
            }
        });
        y
    }
}

/// A dense layer packed for the block kernels at one precision.
#[derive(Debug)]
pub enum PackedLinear {
    /// f32 (AMX on split pairs, AVX-512 or portable).
    F32(Box<PackedT<f32>>),
    /// bf16 on AMX tiles.
    Bf16(Box<PackedT<Bf16>>),
}

impl PackedLinear {
    /// Packs `w` (`[n, k]`, PyTorch layout) and the optional bias for `precision` (bf16 where a
    /// bf16 kernel runs, else f32).
    pub fn new(w: &[f32], shape: (usize, usize), bias: Option<&[f32]>, precision: Precision) -> Self {
        match (precision, kernels::bf16_isa()) {
            (Precision::Bf16, Some(isa)) => Self::Bf16(Box::new(PackedT::new(w, shape, bias, isa))),
            _ => Self::F32(Box::new(PackedT::new(w, shape, bias, kernels::f32_isa()))),
        }
    }

    /// `x` is `[m, k]` row-major; returns `[m, n]`.
    pub fn forward(&self, x: &[f32], m: usize) -> Vec<f32> {
        match self {
            Self::F32(p) => p.forward(x, m),
            Self::Bf16(p) => p.forward(x, m),
        }
    }

    /// Packs a candle [`Linear`](crate::model::layers::Linear) (weight and bias).
    pub fn from_linear(l: &crate::model::layers::Linear, precision: Precision) -> candle_core::Result<Self> {
        let (n, k) = l.weight().dims2()?;
        let w = l.weight().flatten_all()?.to_vec1::<f32>()?;
        let b = l.bias().map(|b| b.to_vec1::<f32>()).transpose()?;
        Ok(Self::new(&w, (n, k), b.as_deref(), precision))
    }

    /// The layer on a tensor `[..., k]` → `[..., n]` (f32).
    pub fn forward_tensor(&self, x: &candle_core::Tensor) -> candle_core::Result<candle_core::Tensor> {
        let mut dims = x.dims().to_vec();
        let k = dims.pop().unwrap_or(1);
        let m: usize = dims.iter().product();
        let y = self.forward(&x.flatten_all()?.to_vec1::<f32>()?, m);
        debug_assert_eq!(y.len(), m * self.out_dim(), "{k} -> {}", self.out_dim());
        dims.push(self.out_dim());
        candle_core::Tensor::from_vec(y, dims, x.device())
    }

    /// Output width.
    pub fn out_dim(&self) -> usize {
        match self {
            Self::F32(p) => p.n,
            Self::Bf16(p) => p.n,
        }
    }
}
