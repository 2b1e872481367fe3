//! The selective-state-space recurrence of one Mamba-2 head, for inference on the CPU.
//!
//! The chunked SSD algorithm exists to keep a GPU's matrix units busy; on a CPU the recurrence
//! itself is the cheaper form (per token and head, `4·P·N` flops and no `Q × Q` decay matrices).

/// One head's operands: row `t` of the (conv'd) `x`, `B`, `C` columns lives in `xbc` at
/// `t·stride + {x_off, b_off, c_off}`; `dt` (after softplus) at `t·dt_stride + dt_off`.
#[derive(Clone, Copy, Debug)]
pub struct ScanHead<'a> {
    /// Rows of `[x | B | C]` after the causal conv and SiLU.
    pub xbc: &'a [f32],
    /// Row length of `xbc`.
    pub stride: usize,
    /// Column of this head's `x` (P values).
    pub x_off: usize,
    /// Column of its group's `B` (N values).
    pub b_off: usize,
    /// Column of its group's `C` (N values).
    pub c_off: usize,
    /// Step sizes after softplus.
    pub dt: &'a [f32],
    /// Row length of `dt`.
    pub dt_stride: usize,
    /// This head's column of `dt`.
    pub dt_off: usize,
    /// `A = −exp(A_log)` of this head.
    pub a: f32,
    /// The skip weight `D` of this head.
    pub d: f32,
    /// Head dim P.
    pub p: usize,
    /// State size N.
    pub n: usize,
}

/// Runs the recurrence over `l` steps from a zero state: `S ← exp(dt·A)·S + dt·x ⊗ B`,
/// `y = S·C + D·x`, writing `y` as `[l][p]` into `out`. `state` is scratch of `p·n` values.
#[inline(always)]
pub(super) fn scan_head_body(h: &ScanHead<'_>, l: usize, state: &mut [f32], out: &mut [f32]) {
    const LANES: usize = 16;
    let (p, n) = (h.p, h.n);
    let state = &mut state[..p * n];
    state.fill(0.0);
    let full = n / LANES * LANES;
    for t in 0..l {
        let row = &h.xbc[t * h.stride..(t + 1) * h.stride];
        let dtt = h.dt[t * h.dt_stride + h.dt_off];
        let decay = (dtt * h.a).exp();
        let bv = &row[h.b_off..h.b_off + n];
        let cv = &row[h.c_off..h.c_off + n];
        for pi in 0..p {
            let xv = row[h.x_off + pi];
            let xs = dtt * xv;
            let s = &mut state[pi * n..(pi + 1) * n];
            // Lane-wise partial sums over fixed-size chunks, so that the loop vectorises.
            let mut acc = [0f32; LANES];
            let (s_full, s_tail) = s.split_at_mut(full);
            for ((sc, bc), cc) in s_full.chunks_exact_mut(LANES).zip(bv.chunks_exact(LANES)).zip(cv.chunks_exact(LANES))
            {
                for j in 0..LANES {
                    sc[j] = decay * sc[j] + xs * bc[j];
                    acc[j] += sc[j] * cc[j];
                }
            }
            let mut sum = 0f32;
            for ((sk, bk), ck) in s_tail.iter_mut().zip(&bv[full..]).zip(&cv[full..]) {
                *sk = decay * *sk + xs * bk;
                sum += *sk * ck;
            }
            out[t * p + pi] = acc.iter().sum::<f32>() + sum + h.d * xv;
        }
    }
}

/// [`scan_head_body`], in the AVX-512 build where the CPU has it.
pub fn scan_head(h: &ScanHead<'_>, l: usize, state: &mut [f32], out: &mut [f32]) {
    assert!(state.len() >= h.p * h.n && out.len() >= l * h.p, "scan buffers too short");
    #[cfg(target_arch = "x86_64")]
    if super::caps().avx512 {
        return super::avx512::scan_head(h, l, state, out);
    }
    scan_head_body(h, l, state, out)
}
