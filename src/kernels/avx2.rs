//! AVX2 + FMA kernels, for x86-64 CPUs without AVX-512 (AMD Zen 1-3, Intel before Skylake-SP and
//! the client cores since Alder Lake): the f32 block GEMM and the Mamba-2 scan in intrinsics, and
//! AVX2 builds of the plain-Rust loops (epilogues, Mamba-2's elementwise maths, the max-pool step,
//! the JPEG planes' finishing).
//!
//! Safety: every function here is only reached through the safe entry points of `super`, which
//! run it only when `caps().avx2` reports AVX2 and FMA and, for the block, after `BlockA::check`
//! proved that every row the block reads, `base[h] + taps[t] + i·lda + [0, k)` for `i < 16`, lies
//! inside `a.a`, and that the panel holds `taps·k·32` values. The builds of the plain loops are
//! safe, bounds-checked Rust compiled with the features enabled: they compute exactly what the
//! plain build computes (Rust does not contract or reorder float operations), which the tests check;
//! the scan fuses its multiply-adds, so it is checked against the plain build to rounding.

use std::arch::x86_64::*;

use super::{Bf16, BlockA, HALF, MB, NB, portable};

/// Columns of one register tile: two ymm of 8 lanes.
const NR: usize = 16;

/// Reduction steps per pass over the block's register tiles: the panel slice they share
/// (`KC × 32` f32 = 8 KiB) and the 32 A rows' slices (8 KiB) stay in L1 while every tile uses them.
const KC: usize = 64;

pub(super) fn f32_block(a: &BlockA<'_, f32>, panel: &[f32], acc: &mut [f32; MB * NB]) {
    // SAFETY: see the module comment (features detected, reads bounds-checked by the caller).
    unsafe { f32_block_avx2(a, panel, acc) }
}

/// One register tile: `R` rows × 16 columns of the accumulator (`2R` ymm; with R = 6 that is 12
/// accumulators, 2 panel vectors and 1 broadcast, 15 of the 16 registers), over reduction steps
/// `k0..k1`.
///
/// Safety: AVX2 and FMA are available; `arow.add(i·lda + kk)` is readable for `i < R`,
/// `kk ∈ k0..k1`; `bt.add(kk·32 + [0, 16))` is readable for those `kk`; `c.add(i·32 + [0, 16))` is
/// readable and writable for `i < R`.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn tile<const R: usize>(arow: *const f32, lda: usize, bt: *const f32, k0: usize, k1: usize, c: *mut f32) {
    // SAFETY: every pointer offset below is one of those the caller vouches for.
    unsafe {
        let mut v = [[_mm256_setzero_ps(); 2]; R];
        for (i, vi) in v.iter_mut().enumerate() {
            vi[0] = _mm256_loadu_ps(c.add(i * NB));
            vi[1] = _mm256_loadu_ps(c.add(i * NB + 8));
        }
        for kk in k0..k1 {
            let b0 = _mm256_loadu_ps(bt.add(kk * NB));
            let b1 = _mm256_loadu_ps(bt.add(kk * NB + 8));
            for (i, vi) in v.iter_mut().enumerate() {
                let av = _mm256_broadcast_ss(&*arow.add(i * lda + kk));
                vi[0] = _mm256_fmadd_ps(av, b0, vi[0]);
                vi[1] = _mm256_fmadd_ps(av, b1, vi[1]);
            }
        }
        for (i, vi) in v.iter().enumerate() {
            _mm256_storeu_ps(c.add(i * NB), vi[0]);
            _mm256_storeu_ps(c.add(i * NB + 8), vi[1]);
        }
    }
}

#[target_feature(enable = "avx2,fma")]
unsafe fn f32_block_avx2(a: &BlockA<'_, f32>, panel: &[f32], acc: &mut [f32; MB * NB]) {
    let ap = a.a.as_ptr();
    let bp = panel.as_ptr();
    let cp = acc.as_mut_ptr();
    let (k, lda) = (a.k, a.lda);
    acc.fill(0.0);
    for (t, &off) in a.taps.iter().enumerate() {
        for k0 in (0..k).step_by(KC) {
            let k1 = (k0 + KC).min(k);
            for h in 0..2 {
                // A half's 16 rows as tiles of 6, 6 and 4 rows.
                for (r0, rows) in [(0, 6), (6, 6), (12, 4)] {
                    for c0 in (0..NB).step_by(NR) {
                        // SAFETY: rows r0..r0+rows < 16 of half h for tap t, columns k0..k1 < k, are in
                        // bounds (checked by the caller); the panel of tap t spans [t·k·32, (t+1)·k·32)
                        // and the tile reads columns c0..c0+16 ≤ 32 of it; the accumulator rows
                        // h·16 + r0 .. + rows < 32, columns c0..c0+16, lie inside `acc`.
                        unsafe {
                            let arow = ap.add(a.base[h] + off + r0 * lda);
                            let bt = bp.add(t * k * NB + c0);
                            let c = cp.add((h * HALF + r0) * NB + c0);
                            if rows == 6 {
                                tile::<6>(arow, lda, bt, k0, k1, c);
                            } else {
                                tile::<4>(arow, lda, bt, k0, k1, c);
                            }
                        }
                    }
                }
            }
        }
    }
}

/// An AVX2 + FMA build of a safe plain-Rust body: `name(args)` runs `body(args)` compiled with the
/// features on.
macro_rules! avx2_build {
    ($($name:ident => $body:path, ($($arg:ident: $ty:ty),*);)*) => {$(
        pub(super) fn $name($($arg: $ty),*) {
            #[target_feature(enable = "avx2,fma")]
            fn build($($arg: $ty),*) {
                $body($($arg),*)
            }
            // SAFETY: only the CPU features are required (`caps().avx2`, checked by every caller);
            // the body is safe, bounds-checked Rust.
            unsafe { build($($arg),*) }
        }
    )*};
}

avx2_build! {
    epilogue_f32 => portable::epilogue_f32_body,
        (acc: &[f32], bias: &[f32], res: Option<&[f32]>, relu: bool, out: &mut [f32]);
    epilogue_bf16 => portable::epilogue_bf16_body,
        (acc: &[f32], bias: &[f32], res: Option<&[Bf16]>, relu: bool, out: &mut [Bf16]);
    silu_inplace => super::math::silu_inplace_body, (v: &mut [f32]);
    mul_silu => super::math::mul_silu_body, (y: &mut [f32], z: &[f32]);
    dt_decay => super::math::dt_decay_body,
        (raw: &[f32], bias: &[f32], a: &[f32], dt: &mut [f32], decay: &mut [f32]);
    mul_acc => super::math::mul_acc_body, (out: &mut [f32], x: &[f32], w: &[f32]);
    gate_rms_norm => super::math::gate_rms_norm_body, (y: &mut [f32], z: &[f32], w: &[f32], eps: f32);
    layer_norm => super::math::layer_norm_body, (x: &mut [f32], w: &[f32], b: &[f32], eps: f32);
    max_assign_f32 => super::math::max_assign_f32_body, (dst: &mut [f32], src: &[f32]);
    max_assign_bf16 => super::math::max_assign_bf16_body, (dst: &mut [Bf16], src: &[Bf16]);
    ycc_quarter => super::math::ycc_quarter_body,
        (rows: super::math::YccRows<'_>, x: usize, r: &mut [f32], g: &mut [f32], b: &mut [f32]);
    softmax_scaled => super::math::softmax_scaled_body, (v: &mut [f32], scale: f32);
    winograd_input_tile => super::winograd::input_tile_body,
        (rows: [&[f32]; 4], c: usize, out: &mut [f32], stride: usize);
    winograd_output_tile => super::winograd::output_tile_body,
        (m: &[[f32; MB * NB]], i: usize, y: &mut [[f32; NB]; 4]);
}

/// The recurrence of [`super::scan::scan_block_body`] with two ymm registers per 16-lane state row
/// and FMAs (the compiler does not fuse the plain loop's multiply-adds by itself), two partial
/// readout sums per half.
#[target_feature(enable = "avx2,fma")]
fn scan_block_avx2(h: &super::scan::ScanBlock<'_>, l: usize, state: &mut [f32], out: &mut [f32]) {
    use super::scan::LANES;
    const Q: usize = 2;
    let n = h.n;
    let state = &mut state[..n * LANES];
    state.fill(0.0);
    let full = n / Q * Q;
    for (t, o) in out[..l * LANES].chunks_exact_mut(LANES).enumerate() {
        let row = &h.xbc[t * h.stride..(t + 1) * h.stride];
        let mut x = [0f32; LANES];
        x[..h.width].copy_from_slice(&row[h.x_off..h.x_off + h.width]);
        let (bv, cv) = (&row[h.b_off..h.b_off + n], &row[h.c_off..h.c_off + n]);
        let (drow, arow) =
            (&h.dt[t * h.dt_stride..(t + 1) * h.dt_stride], &h.decay[t * h.dt_stride..(t + 1) * h.dt_stride]);
        let (mut dt, mut dec) = ([0f32; LANES], [0f32; LANES]);
        for j in 0..LANES {
            (dt[j], dec[j]) = (drow[h.dt_cols[j]], arow[h.dt_cols[j]]);
        }
        // SAFETY: every load and store below reads or writes the 8 floats at offset 0 or 8 of a
        // 16-element array or chunk.
        unsafe {
            let half = |v: &[f32; LANES], i: usize| _mm256_loadu_ps(v.as_ptr().add(8 * i));
            let xv = [half(&x, 0), half(&x, 1)];
            let xs = [_mm256_mul_ps(half(&dt, 0), xv[0]), _mm256_mul_ps(half(&dt, 1), xv[1])];
            let decay = [half(&dec, 0), half(&dec, 1)];
            let mut y =
                [[_mm256_mul_ps(half(&h.d, 0), xv[0]), _mm256_mul_ps(half(&h.d, 1), xv[1])], [_mm256_setzero_ps(); 2]];
            let (s_full, s_tail) = state.split_at_mut(full * LANES);
            let step = |s: &mut [f32], b: f32, c: f32, yq: &mut [__m256; 2]| {
                let (bb, cc) = (_mm256_set1_ps(b), _mm256_set1_ps(c));
                for i in 0..2 {
                    let p = s.as_mut_ptr().add(8 * i);
                    let sv = _mm256_fmadd_ps(decay[i], _mm256_loadu_ps(p), _mm256_mul_ps(xs[i], bb));
                    _mm256_storeu_ps(p, sv);
                    yq[i] = _mm256_fmadd_ps(sv, cc, yq[i]);
                }
            };
            for ((s, b), c) in s_full.chunks_exact_mut(Q * LANES).zip(bv.chunks_exact(Q)).zip(cv.chunks_exact(Q)) {
                for (q, (yq, sq)) in y.iter_mut().zip(s.chunks_exact_mut(LANES)).enumerate() {
                    step(sq, b[q], c[q], yq);
                }
            }
            for ((sq, &b), &c) in s_tail.chunks_exact_mut(LANES).zip(&bv[full..]).zip(&cv[full..]) {
                step(sq, b, c, &mut y[0]);
            }
            for (i, (&a, &b)) in y[0].iter().zip(&y[1]).enumerate() {
                _mm256_storeu_ps(o.as_mut_ptr().add(8 * i), _mm256_add_ps(a, b));
            }
        }
    }
}

pub(super) fn scan_block(h: &super::scan::ScanBlock<'_>, l: usize, state: &mut [f32], out: &mut [f32]) {
    // SAFETY: only the CPU features are required (`caps().avx2`, checked by the caller); every
    // access is to a 16-float chunk the function itself sliced.
    unsafe { scan_block_avx2(h, l, state, out) }
}
