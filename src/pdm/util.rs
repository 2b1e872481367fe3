//! Small numeric helpers with numpy/nuPlan semantics.

use std::f64::consts::PI;

/// `normalize_angle` (PDM): atan2(sin a, cos a), to [−π, π].
#[inline]
pub fn normalize_angle(a: f64) -> f64 {
    a.sin().atan2(a.cos())
}

/// nuPlan `principal_value(angle, min_=-π)`: `(angle - min_) % 2π + min_` with Python's modulo.
#[inline]
pub fn principal_value(a: f64) -> f64 {
    let two_pi = 2.0 * PI;
    let r = (a + PI) % two_pi;
    let r = if r < 0.0 { r + two_pi } else { r };
    r - PI
}

/// `numpy.unwrap` with the default discontinuity π.
pub fn unwrap(p: &[f64]) -> Vec<f64> {
    let mut out = p.to_vec();
    let mut corr = 0.0;
    for i in 1..p.len() {
        let dd = p[i] - p[i - 1];
        let two_pi = 2.0 * PI;
        let mut ddmod = (dd + PI) % two_pi;
        if ddmod < 0.0 {
            ddmod += two_pi;
        }
        ddmod -= PI;
        if ddmod == -PI && dd > 0.0 {
            ddmod = PI;
        }
        let mut ph = ddmod - dd;
        if dd.abs() < PI {
            ph = 0.0;
        }
        corr += ph;
        out[i] = p[i] + corr;
    }
    out
}

/// scipy `interp1d` (linear) of `ys` over sorted `xs` at `x` (caller keeps `x` inside the range).
#[inline]
pub fn interp1d(xs: &[f64], ys: &[f64], x: f64) -> f64 {
    let n = xs.len();
    if n == 1 {
        return ys[0];
    }
    let i = xs.partition_point(|&v| v < x).clamp(1, n - 1);
    let (lo, hi) = (i - 1, i);
    let slope = (ys[hi] - ys[lo]) / (xs[hi] - xs[lo]);
    slope * (x - xs[lo]) + ys[lo]
}

/// `numpy.round(x, 8)`: scale, round half to even, unscale.
#[inline]
pub fn round8(x: f64) -> f64 {
    (x * 1e8).round_ties_even() / 1e8
}

/// Solves `M x = b` in place by Gaussian elimination with partial pivoting (M is n×n row-major).
/// Returns `None` when M is singular.
pub fn solve(mut m: Vec<f64>, mut b: Vec<f64>, n: usize) -> Option<Vec<f64>> {
    for col in 0..n {
        let mut piv = col;
        let mut best = m[col * n + col].abs();
        for r in col + 1..n {
            let v = m[r * n + col].abs();
            if v > best {
                best = v;
                piv = r;
            }
        }
        if best == 0.0 || !best.is_finite() {
            return None;
        }
        if piv != col {
            for c in 0..n {
                m.swap(col * n + c, piv * n + c);
            }
            b.swap(col, piv);
        }
        let d = m[col * n + col];
        for r in col + 1..n {
            let f = m[r * n + col] / d;
            if f != 0.0 {
                for c in col..n {
                    m[r * n + c] -= f * m[col * n + c];
                }
                b[r] -= f * b[col];
            }
        }
    }
    let mut x = vec![0.0; n];
    for r in (0..n).rev() {
        let mut s = b[r];
        for c in r + 1..n {
            s -= m[r * n + c] * x[c];
        }
        x[r] = s / m[r * n + r];
    }
    Some(x)
}

/// Least squares `min ||A x − b||` by Householder QR (A is m×k row-major, m ≥ k, full column rank).
pub fn lstsq(a: &[f64], b: &[f64], m: usize, k: usize) -> Vec<f64> {
    let mut a = a.to_vec();
    let mut b = b.to_vec();
    for j in 0..k {
        let mut norm = 0.0;
        for i in j..m {
            norm += a[i * k + j] * a[i * k + j];
        }
        let norm = norm.sqrt();
        if norm == 0.0 {
            continue;
        }
        let alpha = if a[j * k + j] > 0.0 { -norm } else { norm };
        let mut v: Vec<f64> = (j..m).map(|i| a[i * k + j]).collect();
        v[0] -= alpha;
        let vn: f64 = v.iter().map(|x| x * x).sum();
        if vn == 0.0 {
            continue;
        }
        for c in j..k {
            let s: f64 = (j..m).map(|i| v[i - j] * a[i * k + c]).sum::<f64>() * 2.0 / vn;
            for i in j..m {
                a[i * k + c] -= s * v[i - j];
            }
        }
        let s: f64 = (j..m).map(|i| v[i - j] * b[i]).sum::<f64>() * 2.0 / vn;
        for i in j..m {
            b[i] -= s * v[i - j];
        }
    }
    let mut x = vec![0.0; k];
    for r in (0..k).rev() {
        let mut s = b[r];
        for c in r + 1..k {
            s -= a[r * k + c] * x[c];
        }
        let d = a[r * k + r];
        x[r] = if d != 0.0 { s / d } else { 0.0 };
    }
    x
}
