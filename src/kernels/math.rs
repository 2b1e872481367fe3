//! Elementwise maths that the compiler can vectorise: an `exp` without a libm call (so a loop of
//! it becomes SIMD code), and the SiLU gates of Mamba-2 built on it.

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
    silu_inplace_body(v)
}

/// `y ← y · silu(z)` (Mamba-2's gate).
pub fn mul_silu(y: &mut [f32], z: &[f32]) {
    assert_eq!(y.len(), z.len(), "mul_silu lengths");
    #[cfg(target_arch = "x86_64")]
    if super::caps().avx512 {
        return super::avx512::mul_silu(y, z);
    }
    mul_silu_body(y, z)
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
}
