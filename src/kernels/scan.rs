//! The selective-state-space recurrence of Mamba-2, for inference on the CPU.
//!
//! The chunked SSD algorithm exists to keep a GPU's matrix units busy; on a CPU the recurrence
//! itself is the cheaper form (per token and head, `4·P·N` flops and no `Q × Q` decay matrices).
//!
//! The recurrence runs on blocks of [`LANES`] consecutive channels of `x` (a channel is one
//! `(head, p)` pair) whose heads share one group's `B` and `C`. The state is laid out
//! `[n][lane]`, so that the update `S ← exp(dt·A)·S + dt·x ⊗ B` and the readout `y = S·C` are
//! lane-wise multiply-adds with `B[n]` and `C[n]` broadcast: no horizontal sums, whatever the
//! head size (DRAMA's fusion heads have P = 8, its decoder's 16).

/// Channels per block: one 512-bit vector of f32.
pub const LANES: usize = 16;

/// Independent readout sums per step, so that the `y` multiply-adds do not wait on each other.
const PARTIAL_SUMS: usize = 4;

/// One block's operands: row `t` of the (conv'd) `[x | B | C]` lives in `xbc` at `t·stride`,
/// with this block's `x` channels at `x_off..x_off + width` and its group's `B` and `C` at
/// `b_off` and `c_off`; `dt` (after softplus) and the decay `exp(dt·A)` at
/// `t·dt_stride + dt_cols[lane]`. The decays are computed once per head and token (see
/// [`crate::kernels::math::dt_decay`]), not once per channel.
#[derive(Clone, Copy, Debug)]
pub struct ScanBlock<'a> {
    /// Rows of `[x | B | C]` after the causal conv and SiLU.
    pub xbc: &'a [f32],
    /// Row length of `xbc`.
    pub stride: usize,
    /// Column of the block's first `x` channel.
    pub x_off: usize,
    /// Channels in this block (≤ [`LANES`]; the rest of the lanes compute zeros).
    pub width: usize,
    /// Column of the group's `B` (N values).
    pub b_off: usize,
    /// Column of the group's `C` (N values).
    pub c_off: usize,
    /// Step sizes after softplus, `[t][head]`.
    pub dt: &'a [f32],
    /// Row length of `dt`.
    pub dt_stride: usize,
    /// `exp(dt·A)`, laid out as `dt`.
    pub decay: &'a [f32],
    /// The head (column of `dt`) of each lane.
    pub dt_cols: [usize; LANES],
    /// The skip weight `D` of each lane's head.
    pub d: [f32; LANES],
    /// State size N.
    pub n: usize,
}

/// Runs the recurrence over `l` steps from a zero state: `S ← exp(dt·A)·S + dt·x ⊗ B`,
/// `y = S·C + D·x`, writing `y` as `[l][LANES]` into `out`. `state` is scratch of
/// `n·LANES` values.
#[inline(always)]
pub(super) fn scan_block_body(h: &ScanBlock<'_>, l: usize, state: &mut [f32], out: &mut [f32]) {
    let n = h.n;
    let state = &mut state[..n * LANES];
    state.fill(0.0);
    let full = n / PARTIAL_SUMS * PARTIAL_SUMS;
    for t in 0..l {
        let row = &h.xbc[t * h.stride..(t + 1) * h.stride];
        let drow = &h.dt[t * h.dt_stride..(t + 1) * h.dt_stride];
        let arow = &h.decay[t * h.dt_stride..(t + 1) * h.dt_stride];
        let mut x = [0f32; LANES];
        x[..h.width].copy_from_slice(&row[h.x_off..h.x_off + h.width]);
        let (mut decay, mut xs) = ([0f32; LANES], [0f32; LANES]);
        let mut y = [[0f32; LANES]; PARTIAL_SUMS];
        for j in 0..LANES {
            let col = h.dt_cols[j];
            decay[j] = arow[col];
            xs[j] = drow[col] * x[j];
            y[0][j] = h.d[j] * x[j];
        }
        let (bv, cv) = (&row[h.b_off..h.b_off + n], &row[h.c_off..h.c_off + n]);
        let (s_full, s_tail) = state.split_at_mut(full * LANES);
        for ((s, b), c) in s_full
            .chunks_exact_mut(PARTIAL_SUMS * LANES)
            .zip(bv.chunks_exact(PARTIAL_SUMS))
            .zip(cv.chunks_exact(PARTIAL_SUMS))
        {
            for (q, yq) in y.iter_mut().enumerate() {
                let sq = &mut s[q * LANES..(q + 1) * LANES];
                for j in 0..LANES {
                    sq[j] = decay[j] * sq[j] + xs[j] * b[q];
                    yq[j] += sq[j] * c[q];
                }
            }
        }
        for ((s, &b), &c) in s_tail.chunks_exact_mut(LANES).zip(&bv[full..]).zip(&cv[full..]) {
            for j in 0..LANES {
                s[j] = decay[j] * s[j] + xs[j] * b;
                y[0][j] += s[j] * c;
            }
        }
        let o = &mut out[t * LANES..(t + 1) * LANES];
        for j in 0..LANES {
            o[j] = (y[0][j] + y[1][j]) + (y[2][j] + y[3][j]);
        }
    }
}

/// [`scan_block_body`], in the AVX-512 build where the CPU has it.
pub fn scan_block(h: &ScanBlock<'_>, l: usize, state: &mut [f32], out: &mut [f32]) {
    assert!(h.width <= LANES, "scan block wider than {LANES}");
    assert!(state.len() >= h.n * LANES && out.len() >= l * LANES, "scan buffers too short");
    #[cfg(target_arch = "x86_64")]
    if super::caps().avx512 {
        return super::avx512::scan_block(h, l, state, out);
    }
    #[cfg(target_arch = "x86_64")]
    if super::caps().avx2 {
        return super::avx2::scan_block(h, l, state, out);
    }
    scan_block_body(h, l, state, out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The block against a direct f64 recurrence per channel, in both builds, with P = 8 (two heads
    /// per block), a partial block and a state size that is not a multiple of the partial sums.
    #[test]
    fn scan_block_matches_the_recurrence() {
        let (l, n, p, width) = (37usize, 10usize, 8usize, 13usize);
        let heads = 2;
        let stride = LANES + 2 * n + 3;
        let mut seed = 7u64;
        let mut rnd = || {
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((seed >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        };
        let xbc: Vec<f32> = (0..l * stride).map(|_| rnd()).collect();
        let dt: Vec<f32> = (0..l * heads).map(|_| 0.05 + 0.5 * (rnd() + 1.0)).collect();
        let (a_h, d_h) = ([-0.7f32, -1.9], [0.3f32, -1.1]);
        let decay: Vec<f32> = dt.iter().enumerate().map(|(i, &v)| (v * a_h[i % heads]).exp()).collect();
        let mut blk = ScanBlock {
            xbc: &xbc,
            stride,
            x_off: 1,
            width,
            b_off: LANES + 1,
            c_off: LANES + 1 + n,
            dt: &dt,
            dt_stride: heads,
            decay: &decay,
            dt_cols: [0; LANES],
            d: [0.0; LANES],
            n,
        };
        for j in 0..LANES {
            let hd = (j / p).min(heads - 1);
            (blk.dt_cols[j], blk.d[j]) = (hd, d_h[hd]);
        }
        let mut state = vec![0f32; n * LANES];
        let mut got = vec![0f32; l * LANES];
        let mut plain = vec![0f32; l * LANES];
        scan_block(&blk, l, &mut state, &mut got);
        scan_block_body(&blk, l, &mut state, &mut plain);
        for j in 0..width {
            let hd = blk.dt_cols[j];
            let mut s = vec![0f64; n];
            for t in 0..l {
                let row = &xbc[t * stride..];
                let dtt = dt[t * heads + hd] as f64;
                let x = row[1 + j] as f64;
                let decay = decay[t * heads + hd] as f64;
                let mut y = d_h[hd] as f64 * x;
                for k in 0..n {
                    s[k] = decay * s[k] + dtt * x * row[LANES + 1 + k] as f64;
                    y += s[k] * row[LANES + 1 + n + k] as f64;
                }
                for (name, v) in [("vector build", got[t * LANES + j]), ("plain build", plain[t * LANES + j])] {
                    assert!((v as f64 - y).abs() <= 1e-5 * y.abs().max(1.0), "{name} lane {j} t {t}: {v} vs {y}");
                }
            }
        }
        // Lanes past the width compute zeros.
        assert!((0..l).all(|t| got[t * LANES + width..(t + 1) * LANES].iter().all(|&v| v == 0.0)));
    }
}
