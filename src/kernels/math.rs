//! Elementwise maths that the compiler can vectorise: `exp` and `ln` without a libm call (so a loop
//! of them becomes SIMD code), and the pieces of Mamba-2 built on them (SiLU gates, softplus step
//! sizes, the gated RMSNorm, the depthwise-conv tap).

/// `eˣ` to about 2 ulp over the f32 range (Cephes' `expf`: `x = n·ln2 + r`, a degree-6
/// polynomial in `r`, then `2ⁿ` from the exponent bits). Below −87.3 it returns 0·`2^-126`-ish
/// tiny values, above 88.3 about 2e38 (inputs are clamped there), NaN stays NaN.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    let xc = x.clamp(-87.3, 88.3);
    let n = (xc * LOG2E + 0.5).floor();
    let r = xc - n * LN2_HI - n * LN2_LO;
    let mut p = 1.987_569_1e-4_f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 0.166_666_65;
    p = p * r + 0.5;
    let y = p * r * r + r + 1.0;
    let scale = f32::from_bits(((n as i32 + 127) as u32) << 23);
    let v = y * scale;
    if x.is_nan() { x } else { v }
}

/// `x·sigmoid(x)`.
#[inline(always)]
pub fn silu(x: f32) -> f32 {
    x / (1.0 + exp(-x))
}

#[inline(always)]
pub(super) fn silu_inplace_body(v: &mut [f32]) {
    for x in v.iter_mut() {
        *x = silu(*x);
    }
}

#[inline(always)]
pub(super) fn mul_silu_body(y: &mut [f32], z: &[f32]) {
    for (a, &b) in y.iter_mut().zip(z) {
        *a *= silu(b);
    }
}

/// `v ← silu(v)`.
pub fn silu_inplace(v: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if super::caps().avx512 {
        return super::avx512::silu_inplace(v);
    }
    #[cfg(target_arch = "x86_64")]
    if super::caps().avx2 {
        return super::avx2::silu_inplace(v);
    }
    silu_inplace_body(v)
}

/// `y ← y · silu(z)` (Mamba-2's gate).
pub fn mul_silu(y: &mut [f32], z: &[f32]) {
    assert_eq!(y.len(), z.len(), "mul_silu lengths");
    #[cfg(target_arch = "x86_64")]
    if super::caps().avx512 {
        return super::avx512::mul_silu(y, z);
    }
    #[cfg(target_arch = "x86_64")]
    if super::caps().avx2 {
        return super::avx2::mul_silu(y, z);
    }
    mul_silu_body(y, z)
}

/// `ln x` for positive normal `x`, to about 2 ulp (Cephes' `logf`: `x = m·2ᵉ` with `m` in
/// `[√½, √2)`, a degree-8 polynomial in `m − 1`). Branch-free, so a loop of it vectorises.
#[inline(always)]
pub fn ln(x: f32) -> f32 {
    const SQRT_HALF: f32 = std::f32::consts::FRAC_1_SQRT_2;
    let bits = x.to_bits();
    // m in [0.5, 1), x = m·2^e.
    let e = ((bits >> 23) & 0xff) as i32 - 126;
    let m = f32::from_bits((bits & 0x807f_ffff) | 0x3f00_0000);
    let small = m < SQRT_HALF;
    let e = (if small { e - 1 } else { e }) as f32;
    let m = if small { m + m - 1.0 } else { m - 1.0 };
    let z = m * m;
    let mut y = 7.037_683_6e-2_f32;
    y = y * m - 1.151_461_1e-1;
    y = y * m + 1.167_699_9e-1;
    y = y * m - 1.242_014_1e-1;
    y = y * m + 1.424_932_3e-1;
    y = y * m - 1.666_805_8e-1;
    y = y * m + 2.000_071_5e-1;
    y = y * m - 2.499_999_4e-1;
    y = y * m + 3.333_333e-1;
    let y = y * m * z - 2.121_944_4e-4 * e - 0.5 * z;
    m + y + 0.693_359_4 * e
}

/// `ln(1 + eˣ)` as `F.softplus` computes it (`x` itself above 20), without a libm call. Below
/// −87 (where `eˣ` is subnormal) it returns a tiny normal value, at most 1.3e-38.
/// `ln(1 + u)` uses Kahan's correction `ln(w)·u / (w − 1)` with `w = 1 + u`, so that the rounding
/// of `w` does not cost the small values (large negative `x`) their precision.
#[inline(always)]
pub fn softplus(x: f32) -> f32 {
    let u = exp(x);
    let w = 1.0 + u;
    let l = if w == 1.0 { u } else { ln(w) * (u / (w - 1.0)) };
    if x > 20.0 { x } else { l }
}

#[inline(always)]
pub(super) fn dt_decay_body(raw: &[f32], bias: &[f32], a: &[f32], dt: &mut [f32], decay: &mut [f32]) {
    for ((((d, e), &r), &b), &a) in dt.iter_mut().zip(decay.iter_mut()).zip(raw).zip(bias).zip(a) {
        let v = softplus(r + b);
        *d = v;
        *e = exp(v * a);
    }
}

/// Mamba-2's step sizes and decays for one token: `dt[h] = softplus(raw[h] + bias[h])` and
/// `decay[h] = exp(dt[h]·a[h])` for every head `h`.
pub fn dt_decay(raw: &[f32], bias: &[f32], a: &[f32], dt: &mut [f32], decay: &mut [f32]) {
    let n = raw.len();
    assert!(bias.len() == n && a.len() == n && dt.len() == n && decay.len() == n, "dt_decay lengths");
    #[cfg(target_arch = "x86_64")]
    if super::caps().avx512 {
        return super::avx512::dt_decay(raw, bias, a, dt, decay);
    }
    #[cfg(target_arch = "x86_64")]
    if super::caps().avx2 {
        return super::avx2::dt_decay(raw, bias, a, dt, decay);
    }
    dt_decay_body(raw, bias, a, dt, decay)
}

#[inline(always)]
pub(super) fn mul_acc_body(out: &mut [f32], x: &[f32], w: &[f32]) {
    for ((o, &x), &w) in out.iter_mut().zip(x).zip(w) {
        *o += x * w;
    }
}

/// `out ← out + x ⊙ w` (one tap of a depthwise convolution).
pub fn mul_acc(out: &mut [f32], x: &[f32], w: &[f32]) {
    assert!(x.len() == out.len() && w.len() == out.len(), "mul_acc lengths");
    #[cfg(target_arch = "x86_64")]
    if super::caps().avx512 {
        return super::avx512::mul_acc(out, x, w);
    }
    #[cfg(target_arch = "x86_64")]
    if super::caps().avx2 {
        return super::avx2::mul_acc(out, x, w);
    }
    mul_acc_body(out, x, w)
}

#[inline(always)]
pub(super) fn gate_rms_norm_body(y: &mut [f32], z: &[f32], w: &[f32], eps: f32) {
    const L: usize = 16;
    // Sixteen partial sums of squares, so that the sum vectorises.
    let mut acc = [0f32; L];
    let split = y.len() / L * L;
    let (yh, yt) = y.split_at_mut(split);
    let (zh, zt) = z.split_at(split);
    for (yc, zc) in yh.chunks_exact_mut(L).zip(zh.chunks_exact(L)) {
        for j in 0..L {
            let v = yc[j] * silu(zc[j]);
            yc[j] = v;
            acc[j] += v * v;
        }
    }
    for (j, (v, &zv)) in yt.iter_mut().zip(zt).enumerate() {
        *v *= silu(zv);
        acc[j] += *v * *v;
    }
    let ms = acc.iter().sum::<f32>() / y.len() as f32;
    let r = 1.0 / (ms + eps).sqrt();
    for (v, &w) in y.iter_mut().zip(w) {
        *v *= r * w;
    }
}

/// Mamba-2's gated RMSNorm on one group (`norm_before_gate = False`): `y ← y·silu(z)`, then
/// `y ← y / √(mean(y²) + eps) · w`.
pub fn gate_rms_norm(y: &mut [f32], z: &[f32], w: &[f32], eps: f32) {
    assert!(z.len() == y.len() && w.len() == y.len() && !y.is_empty(), "gate_rms_norm lengths");
    #[cfg(target_arch = "x86_64")]
    if super::caps().avx512 {
        return super::avx512::gate_rms_norm(y, z, w, eps);
    }
    #[cfg(target_arch = "x86_64")]
    if super::caps().avx2 {
        return super::avx2::gate_rms_norm(y, z, w, eps);
    }
    gate_rms_norm_body(y, z, w, eps)
}

/// `Σ f(xᵢ)` over sixteen partial sums (so that the sum vectorises), then the partials in order.
#[inline(always)]
fn sum16(x: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    const L: usize = 16;
    let mut acc = [0f32; L];
    let split = x.len() / L * L;
    for c in x[..split].chunks_exact(L) {
        for j in 0..L {
            acc[j] += f(c[j]);
        }
    }
    for (j, &v) in x[split..].iter().enumerate() {
        acc[j] += f(v);
    }
    acc.iter().sum::<f32>()
}

#[inline(always)]
pub(super) fn layer_norm_body(x: &mut [f32], w: &[f32], b: &[f32], eps: f32) {
    let n = x.len() as f32;
    // Two passes (mean, then the centred variance), each over sixteen partial sums.
    let mean = sum16(x, |v| v) / n;
    let var = sum16(x, |v| (v - mean) * (v - mean)) / n;
    let r = 1.0 / (var + eps).sqrt();
    for ((v, &w), &b) in x.iter_mut().zip(w).zip(b) {
        *v = (*v - mean) * r * w + b;
    }
}

/// `nn.LayerNorm` on one row: `x ← (x − mean) / √(var + eps) · w + b` (biased variance).
pub fn layer_norm(x: &mut [f32], w: &[f32], b: &[f32], eps: f32) {
    assert!(w.len() == x.len() && b.len() == x.len() && !x.is_empty(), "layer_norm lengths");
    #[cfg(target_arch = "x86_64")]
    if super::caps().avx512 {
        return super::avx512::layer_norm(x, w, b, eps);
    }
    #[cfg(target_arch = "x86_64")]
    if super::caps().avx2 {
        return super::avx2::layer_norm(x, w, b, eps);
    }
    layer_norm_body(x, w, b, eps)
}

#[inline(always)]
pub(super) fn softmax_scaled_body(v: &mut [f32], scale: f32) {
    const L: usize = 16;
    // Sixteen partial maxima and sums, so that the reductions vectorise.
    let split = v.len() / L * L;
    let mut m = [f32::NEG_INFINITY; L];
    for c in v[..split].chunks_exact_mut(L) {
        for j in 0..L {
            c[j] *= scale;
            m[j] = if c[j] > m[j] { c[j] } else { m[j] };
        }
    }
    for (j, x) in v[split..].iter_mut().enumerate() {
        *x *= scale;
        m[j] = if *x > m[j] { *x } else { m[j] };
    }
    let mx = m.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut s = [0f32; L];
    for c in v[..split].chunks_exact_mut(L) {
        for j in 0..L {
            c[j] = exp(c[j] - mx);
            s[j] += c[j];
        }
    }
    for (j, x) in v[split..].iter_mut().enumerate() {
        *x = exp(*x - mx);
        s[j] += *x;
    }
    let inv = 1.0 / s.iter().sum::<f32>();
    for x in v.iter_mut() {
        *x *= inv;
    }
}

/// `v ← softmax(scale · v)` over one row of attention logits (max subtracted first, as torch does).
pub fn softmax_scaled(v: &mut [f32], scale: f32) {
    assert!(!v.is_empty(), "softmax of an empty row");
    #[cfg(target_arch = "x86_64")]
    if super::caps().avx512 {
        return super::avx512::softmax_scaled(v, scale);
    }
    #[cfg(target_arch = "x86_64")]
    if super::caps().avx2 {
        return super::avx2::softmax_scaled(v, scale);
    }
    softmax_scaled_body(v, scale)
}

#[inline(always)]
pub(super) fn max_assign_f32_body(dst: &mut [f32], src: &[f32]) {
    for (d, &s) in dst.iter_mut().zip(src) {
        *d = if s > *d { s } else { *d };
    }
}

#[inline(always)]
pub(super) fn max_assign_bf16_body(dst: &mut [super::Bf16], src: &[super::Bf16]) {
    for (d, &s) in dst.iter_mut().zip(src) {
        *d = if s.to_f32() > d.to_f32() { s } else { *d };
    }
}

/// `dst[i] ← src[i]` where `src[i] > dst[i]`, in f32 (a max-pool step: a NaN in `src` never
/// replaces a value, a NaN in `dst` stays).
pub fn max_assign_f32(dst: &mut [f32], src: &[f32]) {
    assert_eq!(dst.len(), src.len(), "max_assign lengths");
    #[cfg(target_arch = "x86_64")]
    if super::caps().avx512 {
        return super::avx512::max_assign_f32(dst, src);
    }
    #[cfg(target_arch = "x86_64")]
    if super::caps().avx2 {
        return super::avx2::max_assign_f32(dst, src);
    }
    max_assign_f32_body(dst, src)
}

/// [`max_assign_f32`] on bf16 values (compared as the f32 values they are).
pub fn max_assign_bf16(dst: &mut [super::Bf16], src: &[super::Bf16]) {
    assert_eq!(dst.len(), src.len(), "max_assign lengths");
    #[cfg(target_arch = "x86_64")]
    if super::caps().avx512 {
        return super::avx512::max_assign_bf16(dst, src);
    }
    #[cfg(target_arch = "x86_64")]
    if super::caps().avx2 {
        return super::avx2::max_assign_bf16(dst, src);
    }
    max_assign_bf16_body(dst, src)
}

/// The rows of one output row of the camera feature in a 4:2:0 JPEG's planes (see [`ycc_quarter`]).
#[derive(Clone, Copy)]
pub struct YccRows<'a> {
    /// The two luma rows of the 2×2 means, top and bottom.
    pub y: [&'a [u8]; 2],
    /// The chroma rows nearest to the top and to the bottom luma row, Cb.
    pub cb: [&'a [u8]; 2],
    /// The same for Cr.
    pub cr: [&'a [u8]; 2],
}

/// libjpeg's `ycc_rgb_convert` on one pixel: its tables written out (`FIX`, `ONE_HALF`), `range_limit` as a
/// clamp; its SIMD builds give the same bytes.
#[inline(always)]
fn ycc_pixel(y: i32, cb: i32, cr: i32) -> [i32; 3] {
    const fn fix(x: f64) -> i32 {
        (x * 65536.0 + 0.5) as i32
    }
    const HALF: i32 = 1 << 15;
    let (cb, cr) = (cb - 128, cr - 128);
    let r = y + ((fix(1.40200) * cr + HALF) >> 16);
    let g = y + ((-fix(0.34414) * cb + HALF - fix(0.71414) * cr) >> 16);
    let b = y + ((fix(1.77200) * cb + HALF) >> 16);
    [r.clamp(0, 255), g.clamp(0, 255), b.clamp(0, 255)]
}

/// h2v2_fancy_upsample's interior arithmetic for the 2×2 cell over chroma columns `h`, `h + 1`: column sums
/// `3·nearest + other` down, then `(3·this + next + 7) >> 4` for the odd (left) output column and
/// `(3·this + last + 8) >> 4` for the even (right) one. Top-left, top-right, bottom-left, bottom-right.
#[inline(always)]
fn fancy_cell(near: [u8; 2], far: [u8; 2]) -> [i32; 4] {
    let (n0, n1, f0, f1) = (near[0] as i32, near[1] as i32, far[0] as i32, far[1] as i32);
    let (t0, t1) = (3 * n0 + f0, 3 * n1 + f1);
    let (b0, b1) = (3 * f0 + n0, 3 * f1 + n1);
    [(3 * t0 + t1 + 7) >> 4, (3 * t1 + t0 + 8) >> 4, (3 * b0 + b1 + 7) >> 4, (3 * b1 + b0 + 8) >> 4]
}

#[inline(always)]
pub(super) fn ycc_quarter_body(rows: YccRows<'_>, x: usize, r: &mut [f32], g: &mut [f32], b: &mut [f32]) {
    let n = r.len();
    let h = x / 2;
    // Exact lengths, so that the loop's indices are provably in bounds.
    let [y0, y1] = rows.y.map(|row| &row[x..x + 4 * n - 2]);
    let [cb0, cb1] = rows.cb.map(|row| &row[h..h + 2 * n]);
    let [cr0, cr1] = rows.cr.map(|row| &row[h..h + 2 * n]);
    let (g, b) = (&mut g[..n], &mut b[..n]);
    for j in 0..n {
        let (q, c) = (4 * j, 2 * j);
        let luma = [y0[q], y0[q + 1], y1[q], y1[q + 1]];
        let cb = fancy_cell([cb0[c], cb0[c + 1]], [cb1[c], cb1[c + 1]]);
        let cr = fancy_cell([cr0[c], cr0[c + 1]], [cr1[c], cr1[c + 1]]);
        let mut sum = [0i32; 3];
        for i in 0..4 {
            let px = ycc_pixel(luma[i] as i32, cb[i], cr[i]);
            sum[0] += px[0];
            sum[1] += px[1];
            sum[2] += px[2];
        }
        // ToTensor's `/ 255` of the rounded mean.
        r[j] = ((sum[0] + 2) >> 2) as f32 / 255.0;
        g[j] = ((sum[1] + 2) >> 2) as f32 / 255.0;
        b[j] = ((sum[2] + 2) >> 2) as f32 / 255.0;
    }
}

/// The camera feature's output columns of one row straight from a 1920×1080 4:2:0 JPEG's planes (issue #9's
/// features stage): for output column `j`, the rounded mean of the four pixels at luma columns
/// `x + 4j`, `x + 4j + 1` (`x` odd) of `rows.y`, each finished as libjpeg finishes it (fancy upsampling from
/// the chroma columns `x / 2 + 2j`, `+ 1`, then YCbCr→RGB), as `v / 255` into `r`, `g`, `b` (one length).
/// Requires `x + 4·len − 2` luma and `x / 2 + 2·len` chroma bytes per row.
pub fn ycc_quarter(rows: YccRows<'_>, x: usize, r: &mut [f32], g: &mut [f32], b: &mut [f32]) {
    assert!(x % 2 == 1 && g.len() == r.len() && b.len() == r.len() && !r.is_empty(), "ycc_quarter shape");
    #[cfg(target_arch = "x86_64")]
    if super::caps().avx512 {
        return super::avx512::ycc_quarter(rows, x, r, g, b);
    }
    #[cfg(target_arch = "x86_64")]
    if super::caps().avx2 {
        return super::avx2::ycc_quarter(rows, x, r, g, b);
    }
    ycc_quarter_body(rows, x, r, g, b)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_is_accurate_over_the_range() {
        let mut worst = 0f64;
        let mut x = -87.0f32;
        while x < 88.0 {
            let want = (x as f64).exp();
            let got = exp(x) as f64;
            worst = worst.max(((got - want) / want).abs());
            x += 0.0137;
        }
        assert!(worst < 3e-7, "worst relative error {worst}");
        assert_eq!(exp(0.0), 1.0);
        assert!(exp(f32::NAN).is_nan());
        assert!(exp(-1000.0) < 1e-37 && exp(-1000.0) >= 0.0);
        assert!(exp(1000.0).is_finite());
    }

    #[test]
    fn silu_matches_its_definition_in_every_build() {
        let xs: Vec<f32> = (0..1000).map(|i| (i as f32 - 500.0) * 0.031).collect();
        let mut a = xs.clone();
        silu_inplace(&mut a);
        let mut b = vec![1.0f32; xs.len()];
        mul_silu(&mut b, &xs);
        for ((x, a), b) in xs.iter().zip(&a).zip(&b) {
            let want = (*x as f64) / (1.0 + (-*x as f64).exp());
            assert!((*a as f64 - want).abs() <= 1e-6 * want.abs().max(1e-3), "silu({x}) = {a}, want {want}");
            assert_eq!(a, b);
        }
    }

    #[test]
    fn ln_is_accurate_over_the_range() {
        let mut worst = 0f64;
        let mut x = 1e-30f32;
        while x < 1e30 {
            let want = (x as f64).ln();
            let got = ln(x) as f64;
            worst = worst.max((got - want).abs() / want.abs().max(1.0));
            x *= 1.0137;
        }
        assert!(worst < 3e-7, "worst error {worst}");
        assert_eq!(ln(1.0), 0.0);
    }

    /// Softplus against float64 over the values Mamba-2's step sizes take and beyond, including
    /// the threshold at 20 and large negative inputs (where `1 + eˣ` rounds to 1).
    #[test]
    fn softplus_matches_float64_in_every_build() {
        let xs: Vec<f32> =
            (0..4000).map(|i| (i as f32 - 2500.0) * 0.013).chain([-90.0, -30.0, 19.99, 20.0, 20.01, 40.0]).collect();
        let bias = vec![0f32; xs.len()];
        let a: Vec<f32> = (0..xs.len()).map(|i| -0.05 - (i % 7) as f32).collect();
        let (mut dt, mut decay) = (vec![0f32; xs.len()], vec![0f32; xs.len()]);
        dt_decay(&xs, &bias, &a, &mut dt, &mut decay);
        let (mut dt_plain, mut decay_plain) = (vec![0f32; xs.len()], vec![0f32; xs.len()]);
        dt_decay_body(&xs, &bias, &a, &mut dt_plain, &mut decay_plain);
        for (i, &x) in xs.iter().enumerate() {
            let x64 = x as f64;
            let want = if x64 > 20.0 { x64 } else { x64.exp().ln_1p() };
            for (name, got) in [("dispatched", dt[i]), ("plain", dt_plain[i]), ("scalar", softplus(x))] {
                if x < -87.0 {
                    // `exp` clamps there: a tiny normal value instead of a subnormal one.
                    assert!((0.0..=1.3e-38).contains(&got), "{name} softplus({x}) = {got}");
                    continue;
                }
                assert!((got as f64 - want).abs() <= 1e-6 * want.abs(), "{name} softplus({x}) = {got}, want {want}");
            }
            // The product is rounded to f32 first, as the kernel rounds it.
            let want_decay = ((dt[i] * a[i]) as f64).exp();
            assert!((decay[i] as f64 - want_decay).abs() <= 1e-6 * want_decay.max(1e-30), "decay {i}");
            assert_eq!(decay[i].to_bits(), decay_plain[i].to_bits(), "decay {i} differs between builds");
        }
    }

    /// Both builds of both element types keep the larger value, and a NaN never replaces one.
    #[test]
    fn max_assign_keeps_the_larger_value_in_every_build() {
        use super::super::Bf16;
        let a: Vec<f32> = (0..71).map(|i| ((i * 13) % 29) as f32 * 0.25 - 2.0).collect();
        let mut b: Vec<f32> = (0..71).map(|i| ((i * 7) % 31) as f32 * 0.25 - 2.5).collect();
        b[5] = f32::NAN;
        let want: Vec<f32> = a.iter().zip(&b).map(|(&x, &y)| if y > x { y } else { x }).collect();
        let (mut d, mut p) = (a.clone(), a.clone());
        max_assign_f32(&mut d, &b);
        max_assign_f32_body(&mut p, &b);
        assert_eq!(d, want);
        assert_eq!(p, want);
        let to = |v: &[f32]| v.iter().map(|&x| Bf16::from_f32(x)).collect::<Vec<_>>();
        let (mut d, mut p, bb) = (to(&a), to(&a), to(&b));
        max_assign_bf16(&mut d, &bb);
        max_assign_bf16_body(&mut p, &bb);
        assert_eq!(d, to(&want));
        assert_eq!(p, to(&want));
    }

    #[test]
    fn layer_norm_matches_float64_in_every_build() {
        let n = 131;
        let x0: Vec<f32> = (0..n).map(|i| 3.0 + ((i * 29) % 17) as f32 * 0.37).collect();
        let w: Vec<f32> = (0..n).map(|i| 0.5 + (i % 3) as f32 * 0.5).collect();
        let b: Vec<f32> = (0..n).map(|i| (i % 4) as f32 * 0.1 - 0.2).collect();
        let (mut x, mut plain) = (x0.clone(), x0.clone());
        layer_norm(&mut x, &w, &b, 1e-5);
        layer_norm_body(&mut plain, &w, &b, 1e-5);
        let mean = x0.iter().map(|&v| v as f64).sum::<f64>() / n as f64;
        let var = x0.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n as f64;
        for i in 0..n {
            let want = (x0[i] as f64 - mean) / (var + 1e-5).sqrt() * w[i] as f64 + b[i] as f64;
            assert!((x[i] as f64 - want).abs() <= 2e-6 * want.abs().max(1.0), "{i}: {} vs {want}", x[i]);
            assert!((plain[i] as f64 - want).abs() <= 2e-6 * want.abs().max(1.0), "plain {i}");
        }
    }

    #[test]
    fn mul_acc_and_gate_rms_norm_match_their_definitions() {
        let n = 77;
        let y0: Vec<f32> = (0..n).map(|i| ((i * 37) % 23) as f32 * 0.1 - 1.1).collect();
        let z: Vec<f32> = (0..n).map(|i| ((i * 11) % 19) as f32 * 0.3 - 2.7).collect();
        let w: Vec<f32> = (0..n).map(|i| 0.5 + (i % 5) as f32 * 0.25).collect();
        let mut acc = y0.clone();
        mul_acc(&mut acc, &z, &w);
        for i in 0..n {
            assert_eq!(acc[i], y0[i] + z[i] * w[i]);
        }
        let mut y = y0.clone();
        gate_rms_norm(&mut y, &z, &w, 1e-5);
        let g: Vec<f64> = (0..n).map(|i| y0[i] as f64 * (z[i] as f64 / (1.0 + (-z[i] as f64).exp()))).collect();
        let r = 1.0 / (g.iter().map(|v| v * v).sum::<f64>() / n as f64 + 1e-5).sqrt();
        for i in 0..n {
            let want = g[i] * r * w[i] as f64;
            assert!((y[i] as f64 - want).abs() <= 1e-5 * want.abs().max(1e-3), "{i}: {} vs {want}", y[i]);
        }
    }

    /// The dispatched build of the camera-feature kernel equals the plain body on random planes, including
    /// the clamps (noise reaches RGB values below 0 and above 255 before the clamp).
    #[test]
    fn ycc_quarter_builds_agree() {
        let mut rng = crate::prng::Prng::new(11);
        let mut row = |n: usize| (0..n).map(|_| (rng.next_u64() >> 56) as u8).collect::<Vec<u8>>();
        let (y0, y1, cb0, cb1, cr0, cr1) = (row(1920), row(1920), row(960), row(960), row(960), row(960));
        let rows = YccRows { y: [&y0, &y1], cb: [&cb0, &cb1], cr: [&cr0, &cr1] };
        for (x, n) in [(1usize, 480usize), (417, 272), (5, 3)] {
            let (mut ar, mut ag, mut ab) = (vec![0f32; n], vec![0f32; n], vec![0f32; n]);
            ycc_quarter(rows, x, &mut ar, &mut ag, &mut ab);
            let (mut br, mut bg, mut bb) = (vec![0f32; n], vec![0f32; n], vec![0f32; n]);
            ycc_quarter_body(rows, x, &mut br, &mut bg, &mut bb);
            assert_eq!((&ar, &ag, &ab), (&br, &bg, &bb), "x {x}");
            // The first output by hand: the rounded mean of four converted pixels.
            let (h, q) = (x / 2, x);
            let cb = fancy_cell([cb0[h], cb0[h + 1]], [cb1[h], cb1[h + 1]]);
            let cr = fancy_cell([cr0[h], cr0[h + 1]], [cr1[h], cr1[h + 1]]);
            let luma = [y0[q], y0[q + 1], y1[q], y1[q + 1]];
            let s: i32 = (0..4).map(|i| ycc_pixel(luma[i] as i32, cb[i], cr[i])[0]).sum();
            assert_eq!(ar[0], ((s + 2) >> 2) as f32 / 255.0);
        }
    }
}
