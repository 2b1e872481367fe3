//! Self-attention over a long token sequence (TransFuser's GPT fusion: 320 tokens) at inference, on
//! the block kernels: per batch and head, the logits `q·kᵀ` and the weighted values `p·v` are dense
//! layers whose "weights" are that head's keys and values, packed per call (`t × hd` values, cheap
//! beside the `t² · hd` products), and the softmax runs row by row in between.

use rayon::prelude::*;

use super::{PackedLinear, Precision};

/// `softmax(q·kᵀ / √hd)·v` per batch and head for rows `qkv` `[b·t, 3d]` holding the queries at
/// columns `0..d`, the keys at `d..2d` and the values at `2d..3d` (head `h` at `h·hd..(h + 1)·hd` of
/// each); returns `[b·t, d]`. On the fp32 kernel (FMAs, or the split AMX kernel where the CPU has AMX)
/// whatever the projections ran at: the attention decides which tokens mix, and it is a small share
/// of the work.
pub fn self_attention(qkv: &[f32], b: usize, t: usize, d: usize, n_head: usize) -> Vec<f32> {
    assert!(n_head > 0 && d.is_multiple_of(n_head), "attention: {d} channels over {n_head} heads");
    assert_eq!(qkv.len(), b * t * 3 * d, "attention: qkv rows");
    let hd = d / n_head;
    let scale = 1.0 / (hd as f32).sqrt();
    let mut y = vec![0f32; b * t * d];
    for bi in 0..b {
        let rows = &qkv[bi * t * 3 * d..(bi + 1) * t * 3 * d];
        for h in 0..n_head {
            // This head's queries, keys and values, each [t, hd].
            let part = |off: usize| -> Vec<f32> {
                rows.chunks_exact(3 * d).flat_map(|r| r[off + h * hd..off + (h + 1) * hd].iter().copied()).collect()
            };
            let (q, k, v) = (part(0), part(d), part(2 * d));
            let mut p = PackedLinear::new(&k, (t, hd), None, Precision::Fp32).forward(&q, t);
            p.par_chunks_mut(t).for_each(|row| crate::kernels::math::softmax_scaled(row, scale));
            // p·v as a dense layer of weight vᵀ ([hd, t]).
            let mut vt = vec![0f32; hd * t];
            for (i, vr) in v.chunks_exact(hd).enumerate() {
                for (j, &x) in vr.iter().enumerate() {
                    vt[j * t + i] = x;
                }
            }
            let o = PackedLinear::new(&vt, (hd, t), None, Precision::Fp32).forward(&p, t);
            for (yr, or) in y[bi * t * d..(bi + 1) * t * d].chunks_exact_mut(d).zip(o.chunks_exact(hd)) {
                yr[h * hd..(h + 1) * hd].copy_from_slice(or);
            }
        }
    }
    y
}
