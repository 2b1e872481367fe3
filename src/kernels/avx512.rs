//! AVX-512 kernels: the f32 block GEMM, the bf16 block GEMM on AVX-512 BF16, and the AVX-512
//! builds of plain-Rust loops (epilogues, the f32 → bf16-pair split, the SSM scan, SiLU).
//!
//! Safety: every function here is only reached through the safe entry points of `super`, which
//! run it only when `caps()` reports the features it is compiled for (AVX-512F/BW/VL, and
//! AVX-512 BF16 for `bf16_block`) and, for the blocks, after `BlockA::check` proved that every
//! row the block reads, `base[h] + taps[t] + i·lda + [0, k)` for `i < 16`, lies inside `a.a`, and
//! that the panel holds `taps·k·32` values.

use std::arch::x86_64::*;

use super::{Bf16, BlockA, HALF, MB, NB, portable};

/// Rows of one register tile: 8 rows × 32 columns = 16 zmm accumulators.
const MR: usize = 8;

pub(super) fn f32_block(a: &BlockA<'_, f32>, panel: &[f32], acc: &mut [f32; MB * NB]) {
    // SAFETY: see the module comment (feature detected, reads bounds-checked by the caller).
    unsafe { f32_block_avx512(a, panel, acc) }
}

/// Loads the accumulator rows `sub·8 .. sub·8 + 8` of a block into registers.
///
/// Safety: `cp` points at a 32 × 32 f32 block and `sub < 4`.
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn load_tile(cp: *const f32, sub: usize) -> [[__m512; 2]; MR] {
    let mut c = [[_mm512_setzero_ps(); 2]; MR];
    for (i, ci) in c.iter_mut().enumerate() {
        // SAFETY: row sub·8 + i < 32 of the block (caller's contract).
        unsafe {
            let row = cp.add((sub * MR + i) * NB);
            ci[0] = _mm512_loadu_ps(row);
            ci[1] = _mm512_loadu_ps(row.add(16));
        }
    }
    c
}

/// Stores register rows back (the inverse of [`load_tile`]).
///
/// Safety: as [`load_tile`], with `cp` writable.
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn store_tile(cp: *mut f32, sub: usize, c: &[[__m512; 2]; MR]) {
    for (i, ci) in c.iter().enumerate() {
        // SAFETY: row sub·8 + i < 32 of the block (caller's contract).
        unsafe {
            let row = cp.add((sub * MR + i) * NB);
            _mm512_storeu_ps(row, ci[0]);
            _mm512_storeu_ps(row.add(16), ci[1]);
        }
    }
}

/// Reduction steps per pass over the four register tiles: the panel slice they share
/// (`KC × 32` f32 = 16 KiB) stays in L1 while all 32 rows use it.
const KC: usize = 128;

#[target_feature(enable = "avx512f")]
unsafe fn f32_block_avx512(a: &BlockA<'_, f32>, panel: &[f32], acc: &mut [f32; MB * NB]) {
    let ap = a.a.as_ptr();
    let bp = panel.as_ptr();
    let cp = acc.as_mut_ptr();
    let (k, lda) = (a.k, a.lda);
    acc.fill(0.0);
    for (t, &off) in a.taps.iter().enumerate() {
        for k0 in (0..k).step_by(KC) {
            let k1 = (k0 + KC).min(k);
            for sub in 0..MB / MR {
                let h = sub * MR / HALF;
                let r0 = (sub * MR) % HALF;
                // SAFETY: rows r0..r0+8 of half h for tap t, columns k0..k1 < k, are in bounds
                // (checked by the caller); the panel of tap t spans [t·k·32, (t+1)·k·32); the
                // accumulator rows sub·8..sub·8+8 lie inside `acc` (32 × 32).
                unsafe {
                    let mut c = load_tile(cp, sub);
                    let arow = ap.add(a.base[h] + off + r0 * lda);
                    let bt = bp.add(t * k * NB);
                    for kk in k0..k1 {
                        let b0 = _mm512_loadu_ps(bt.add(kk * NB));
                        let b1 = _mm512_loadu_ps(bt.add(kk * NB + 16));
                        for (i, ci) in c.iter_mut().enumerate() {
                            let av = _mm512_set1_ps(*arow.add(i * lda + kk));
                            ci[0] = _mm512_fmadd_ps(av, b0, ci[0]);
                            ci[1] = _mm512_fmadd_ps(av, b1, ci[1]);
                        }
                    }
                    store_tile(cp, sub, &c);
                }
            }
        }
    }
}

pub(super) fn bf16_block(a: &BlockA<'_, Bf16>, panel: &[Bf16], acc: &mut [f32; MB * NB]) {
    // SAFETY: see the module comment (features detected, reads bounds-checked by the caller).
    unsafe { bf16_block_avx512bf16(a, panel, acc) }
}

/// 32-long reduction chunks per pass over the four register tiles (the 8 KiB of panel they share
/// stay in L1 while all 32 rows use them).
const KC_CHUNKS: usize = 4;

/// The bf16 block on `vdpbf16ps`: for each pair of reduction steps `(2r, 2r + 1)`, one row of a
/// packed tile (16 columns × 2) is exactly one zmm of bf16 pairs, and each A row contributes one
/// broadcast pair; 8 rows × 32 columns per register tile, as in the f32 kernel.
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn bf16_block_avx512bf16(a: &BlockA<'_, Bf16>, panel: &[Bf16], acc: &mut [f32; MB * NB]) {
    let ap = a.a.as_ptr();
    let bp = panel.as_ptr();
    let cp = acc.as_mut_ptr();
    let (kc_n, lda) = (a.k / super::K_ALIGN, a.lda);
    acc.fill(0.0);
    for (t, &off) in a.taps.iter().enumerate() {
        for kc0 in (0..kc_n).step_by(KC_CHUNKS) {
            let kc1 = (kc0 + KC_CHUNKS).min(kc_n);
            for sub in 0..MB / MR {
                let h = sub * MR / HALF;
                let r0 = (sub * MR) % HALF;
                // SAFETY: rows r0..r0+8 of half h for tap t, columns < k, are in bounds (checked
                // by the caller); tile (t, kc, half) of the panel spans 512 values at
                // ((t·kc_n + kc)·2 + half)·512, inside the checked panel; the accumulator rows
                // sub·8..sub·8+8 lie inside `acc`.
                unsafe {
                    let mut c = load_tile(cp, sub);
                    let arow = ap.add(a.base[h] + off + r0 * lda);
                    for kc in kc0..kc1 {
                        let tile0 = bp.add((t * kc_n + kc) * 2 * 512);
                        let tile1 = tile0.add(512);
                        let acol = arow.add(kc * super::K_ALIGN);
                        for r in 0..super::K_ALIGN / 2 {
                            let b0: __m512bh = std::mem::transmute(_mm512_loadu_si512(tile0.add(r * 32).cast()));
                            let b1: __m512bh = std::mem::transmute(_mm512_loadu_si512(tile1.add(r * 32).cast()));
                            for (i, ci) in c.iter_mut().enumerate() {
                                let pair = acol.add(i * lda + 2 * r).cast::<i32>().read_unaligned();
                                let av: __m512bh = std::mem::transmute(_mm512_set1_epi32(pair));
                                ci[0] = _mm512_dpbf16_ps(ci[0], av, b0);
                                ci[1] = _mm512_dpbf16_ps(ci[1], av, b1);
                            }
                        }
                    }
                    store_tile(cp, sub, &c);
                }
            }
        }
    }
}

#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
fn epilogue_f32_avx512(acc: &[f32], bias: &[f32], res: Option<&[f32]>, relu: bool, out: &mut [f32]) {
    portable::epilogue_f32_body(acc, bias, res, relu, out)
}

#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
fn epilogue_bf16_avx512(acc: &[f32], bias: &[f32], res: Option<&[Bf16]>, relu: bool, out: &mut [Bf16]) {
    portable::epilogue_bf16_body(acc, bias, res, relu, out)
}

#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
fn split_f32_avx512(src: &[f32], run: usize, dst: &mut [Bf16]) {
    portable::split_f32_body(src, run, dst)
}

pub(super) fn split_f32(src: &[f32], run: usize, dst: &mut [Bf16]) {
    // SAFETY: only the CPU feature is required (the body is safe, bounds-checked Rust).
    unsafe { split_f32_avx512(src, run, dst) }
}

pub(super) fn epilogue_f32(acc: &[f32], bias: &[f32], res: Option<&[f32]>, relu: bool, out: &mut [f32]) {
    // SAFETY: only the CPU feature is required (the body is safe, bounds-checked Rust).
    unsafe { epilogue_f32_avx512(acc, bias, res, relu, out) }
}

pub(super) fn epilogue_bf16(acc: &[f32], bias: &[f32], res: Option<&[Bf16]>, relu: bool, out: &mut [Bf16]) {
    let full_row = out.len() == NB && acc.len() >= NB && bias.len() >= NB && res.is_none_or(|r| r.len() >= NB);
    if full_row && super::caps().avx512_bf16 {
        // SAFETY: AVX-512 BF16 detected; every slice holds at least the 32 values read or written.
        return unsafe { epilogue_bf16_row32(acc, bias, res, relu, out) };
    }
    // SAFETY: only the CPU feature is required (the body is safe, bounds-checked Rust).
    unsafe { epilogue_bf16_avx512(acc, bias, res, relu, out) }
}

/// A block's 32-channel output row in bf16 with the conversion instruction (`vcvtne2ps2bf16`,
/// round to nearest even like `Bf16::from_f32`; it flushes f32 denormals to zero, which the
/// plain build keeps as bf16 denormals, a difference below 1.2e-38).
///
/// Safety: AVX-512F/BW and AVX-512 BF16 are available; `acc`, `bias` (and `res`) hold at least
/// 32 values and `out` exactly 32.
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
unsafe fn epilogue_bf16_row32(acc: &[f32], bias: &[f32], res: Option<&[Bf16]>, relu: bool, out: &mut [Bf16]) {
    // SAFETY: the lengths are the caller's contract; the loads and the store are unaligned forms.
    unsafe {
        let mut v0 = _mm512_add_ps(_mm512_loadu_ps(acc.as_ptr()), _mm512_loadu_ps(bias.as_ptr()));
        let mut v1 = _mm512_add_ps(_mm512_loadu_ps(acc.as_ptr().add(16)), _mm512_loadu_ps(bias.as_ptr().add(16)));
        if let Some(r) = res {
            // 32 bf16 → two vectors of f32: widen each 16-bit value into the top half of a lane.
            let raw = _mm512_loadu_si512(r.as_ptr().cast());
            let lo = _mm512_slli_epi32::<16>(_mm512_cvtepu16_epi32(_mm512_castsi512_si256(raw)));
            let hi = _mm512_slli_epi32::<16>(_mm512_cvtepu16_epi32(_mm512_extracti64x4_epi64::<1>(raw)));
            v0 = _mm512_add_ps(v0, _mm512_castsi512_ps(lo));
            v1 = _mm512_add_ps(v1, _mm512_castsi512_ps(hi));
        }
        if relu {
            v0 = _mm512_max_ps(v0, _mm512_setzero_ps());
            v1 = _mm512_max_ps(v1, _mm512_setzero_ps());
        }
        // Lanes 0-15 of the result come from the second operand.
        let packed: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(v1, v0));
        _mm512_storeu_si512(out.as_mut_ptr().cast(), packed);
    }
}

/// The recurrence of [`super::scan::scan_block_body`] with one zmm register per 16-lane state
/// row and FMAs (the compiler does not vectorise the fused form of the plain loop by itself).
#[target_feature(enable = "avx512f,avx512bw,avx512vl,fma")]
fn scan_block_avx512(h: &super::scan::ScanBlock<'_>, l: usize, state: &mut [f32], out: &mut [f32]) {
    use super::scan::LANES;
    const Q: usize = 4;
    let n = h.n;
    let state = &mut state[..n * LANES];
    state.fill(0.0);
    let mask: __mmask16 = if h.width >= LANES { !0 } else { (1u16 << h.width) - 1 };
    let full = n / Q * Q;
    // SAFETY: `h.d` holds 16 floats.
    let dvec = unsafe { _mm512_loadu_ps(h.d.as_ptr()) };
    for (t, o) in out[..l * LANES].chunks_exact_mut(LANES).enumerate() {
        let row = &h.xbc[t * h.stride..(t + 1) * h.stride];
        let xsrc = &row[h.x_off..h.x_off + h.width];
        let (bv, cv) = (&row[h.b_off..h.b_off + n], &row[h.c_off..h.c_off + n]);
        let (drow, arow) =
            (&h.dt[t * h.dt_stride..(t + 1) * h.dt_stride], &h.decay[t * h.dt_stride..(t + 1) * h.dt_stride]);
        let (mut dt, mut dec) = ([0f32; LANES], [0f32; LANES]);
        for j in 0..LANES {
            (dt[j], dec[j]) = (drow[h.dt_cols[j]], arow[h.dt_cols[j]]);
        }
        // SAFETY: the masked load reads only the `width` lanes that `xsrc` holds (masked-off
        // lanes are neither read nor faulted on); every other load and store below reads or writes
        // exactly the 16 floats of a 16-element array or chunk.
        unsafe {
            let x = _mm512_maskz_loadu_ps(mask, xsrc.as_ptr());
            let xs = _mm512_mul_ps(_mm512_loadu_ps(dt.as_ptr()), x);
            let decay = _mm512_loadu_ps(dec.as_ptr());
            let mut y = [_mm512_mul_ps(dvec, x), _mm512_setzero_ps(), _mm512_setzero_ps(), _mm512_setzero_ps()];
            let (s_full, s_tail) = state.split_at_mut(full * LANES);
            for ((s, b), c) in s_full.chunks_exact_mut(Q * LANES).zip(bv.chunks_exact(Q)).zip(cv.chunks_exact(Q)) {
                for (q, (yq, sq)) in y.iter_mut().zip(s.chunks_exact_mut(LANES)).enumerate() {
                    let upd = _mm512_mul_ps(xs, _mm512_set1_ps(b[q]));
                    let sv = _mm512_fmadd_ps(decay, _mm512_loadu_ps(sq.as_ptr()), upd);
                    _mm512_storeu_ps(sq.as_mut_ptr(), sv);
                    *yq = _mm512_fmadd_ps(sv, _mm512_set1_ps(c[q]), *yq);
                }
            }
            for ((sq, &b), &c) in s_tail.chunks_exact_mut(LANES).zip(&bv[full..]).zip(&cv[full..]) {
                let upd = _mm512_mul_ps(xs, _mm512_set1_ps(b));
                let sv = _mm512_fmadd_ps(decay, _mm512_loadu_ps(sq.as_ptr()), upd);
                _mm512_storeu_ps(sq.as_mut_ptr(), sv);
                y[0] = _mm512_fmadd_ps(sv, _mm512_set1_ps(c), y[0]);
            }
            let sum = _mm512_add_ps(_mm512_add_ps(y[0], y[1]), _mm512_add_ps(y[2], y[3]));
            _mm512_storeu_ps(o.as_mut_ptr(), sum);
        }
    }
}

pub(super) fn scan_block(h: &super::scan::ScanBlock<'_>, l: usize, state: &mut [f32], out: &mut [f32]) {
    // SAFETY: only the CPU feature is required (the body is safe, bounds-checked Rust).
    unsafe { scan_block_avx512(h, l, state, out) }
}

#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
fn silu_inplace_avx512(v: &mut [f32]) {
    super::math::silu_inplace_body(v)
}

#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
fn mul_silu_avx512(y: &mut [f32], z: &[f32]) {
    super::math::mul_silu_body(y, z)
}

pub(super) fn silu_inplace(v: &mut [f32]) {
    // SAFETY: only the CPU feature is required (the body is safe, bounds-checked Rust).
    unsafe { silu_inplace_avx512(v) }
}

pub(super) fn mul_silu(y: &mut [f32], z: &[f32]) {
    // SAFETY: only the CPU feature is required (the body is safe, bounds-checked Rust).
    unsafe { mul_silu_avx512(y, z) }
}

#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
fn dt_decay_avx512(raw: &[f32], bias: &[f32], a: &[f32], dt: &mut [f32], decay: &mut [f32]) {
    super::math::dt_decay_body(raw, bias, a, dt, decay)
}

#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
fn mul_acc_avx512(out: &mut [f32], x: &[f32], w: &[f32]) {
    super::math::mul_acc_body(out, x, w)
}

#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
fn gate_rms_norm_avx512(y: &mut [f32], z: &[f32], w: &[f32], eps: f32) {
    super::math::gate_rms_norm_body(y, z, w, eps)
}

pub(super) fn dt_decay(raw: &[f32], bias: &[f32], a: &[f32], dt: &mut [f32], decay: &mut [f32]) {
    // SAFETY: only the CPU feature is required (the body is safe, bounds-checked Rust).
    unsafe { dt_decay_avx512(raw, bias, a, dt, decay) }
}

pub(super) fn mul_acc(out: &mut [f32], x: &[f32], w: &[f32]) {
    // SAFETY: only the CPU feature is required (the body is safe, bounds-checked Rust).
    unsafe { mul_acc_avx512(out, x, w) }
}

pub(super) fn gate_rms_norm(y: &mut [f32], z: &[f32], w: &[f32], eps: f32) {
    // SAFETY: only the CPU feature is required (the body is safe, bounds-checked Rust).
    unsafe { gate_rms_norm_avx512(y, z, w, eps) }
}

#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
fn layer_norm_avx512(x: &mut [f32], w: &[f32], b: &[f32], eps: f32) {
    super::math::layer_norm_body(x, w, b, eps)
}

pub(super) fn layer_norm(x: &mut [f32], w: &[f32], b: &[f32], eps: f32) {
    // SAFETY: only the CPU feature is required (the body is safe, bounds-checked Rust).
    unsafe { layer_norm_avx512(x, w, b, eps) }
}

#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
fn max_assign_f32_avx512(dst: &mut [f32], src: &[f32]) {
    super::math::max_assign_f32_body(dst, src)
}

#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
fn max_assign_bf16_avx512(dst: &mut [Bf16], src: &[Bf16]) {
    super::math::max_assign_bf16_body(dst, src)
}

pub(super) fn max_assign_f32(dst: &mut [f32], src: &[f32]) {
    // SAFETY: only the CPU feature is required (the body is safe, bounds-checked Rust).
    unsafe { max_assign_f32_avx512(dst, src) }
}

pub(super) fn max_assign_bf16(dst: &mut [Bf16], src: &[Bf16]) {
    // SAFETY: only the CPU feature is required (the body is safe, bounds-checked Rust).
    unsafe { max_assign_bf16_avx512(dst, src) }
}

#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
fn ycc_quarter_avx512(rows: super::math::YccRows<'_>, x: usize, r: &mut [f32], g: &mut [f32], b: &mut [f32]) {
    super::math::ycc_quarter_body(rows, x, r, g, b)
}

pub(super) fn ycc_quarter(rows: super::math::YccRows<'_>, x: usize, r: &mut [f32], g: &mut [f32], b: &mut [f32]) {
    // SAFETY: only the CPU feature is required (the body is safe, bounds-checked Rust).
    unsafe { ycc_quarter_avx512(rows, x, r, g, b) }
}

#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
fn winograd_input_tile_avx512(rows: [&[f32]; 4], c: usize, out: &mut [f32], stride: usize) {
    super::winograd::input_tile_body(rows, c, out, stride)
}

pub(super) fn winograd_input_tile(rows: [&[f32]; 4], c: usize, out: &mut [f32], stride: usize) {
    // SAFETY: only the CPU feature is required (the body is safe, bounds-checked Rust).
    unsafe { winograd_input_tile_avx512(rows, c, out, stride) }
}

#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
fn winograd_output_tile_avx512(m: &[[f32; MB * NB]], i: usize, y: &mut [[f32; NB]; 4]) {
    super::winograd::output_tile_body(m, i, y)
}

pub(super) fn winograd_output_tile(m: &[[f32; MB * NB]], i: usize, y: &mut [[f32; NB]; 4]) {
    // SAFETY: only the CPU feature is required (the body is safe, bounds-checked Rust).
    unsafe { winograd_output_tile_avx512(m, i, y) }
}

#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
fn softmax_scaled_avx512(v: &mut [f32], scale: f32) {
    super::math::softmax_scaled_body(v, scale)
}

pub(super) fn softmax_scaled(v: &mut [f32], scale: f32) {
    // SAFETY: only the CPU feature is required (the body is safe, bounds-checked Rust).
    unsafe { softmax_scaled_avx512(v, scale) }
}
