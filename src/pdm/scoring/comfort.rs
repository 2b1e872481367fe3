//! Comfort checks (`pdm_planner/scoring/pdm_comfort_metrics.py: ego_is_comfortable`) with scipy's
//! `savgol_filter` reproduced exactly: `savgol_coeffs` (even windows evaluated half a sample off centre),
//! `convolve1d`, and `mode='interp'` edges (`np.polyfit` on the first/last window, `np.polyval`).

use crate::pdm::util::{lstsq, round8, solve};
use crate::pdm::{StateArray, si};

/// Bounds of the six checks (NAVSIM's constants).
const MAX_ABS_YAW_ACCEL: f64 = 1.93;
const MAX_ABS_YAW_RATE: f64 = 0.95;
const MAX_ABS_LAT_ACCEL: f64 = 4.89;
const MAX_LON_ACCEL: f64 = 2.40;
const MIN_LON_ACCEL: f64 = -4.05;
const MAX_ABS_MAG_JERK: f64 = 8.37;
const MAX_ABS_LON_JERK: f64 = 4.13;

/// The six checks, in NAVSIM's order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct ComfortChecks {
    /// Longitudinal acceleration within (−4.05, 2.40).
    pub lon_accel: bool,
    /// |lateral acceleration| < 4.89.
    pub lat_accel: bool,
    /// |jerk magnitude| < 8.37.
    pub jerk_magnitude: bool,
    /// |longitudinal jerk| < 4.13.
    pub lon_jerk: bool,
    /// |yaw acceleration| < 1.93.
    pub yaw_accel: bool,
    /// |yaw rate| < 0.95.
    pub yaw_rate: bool,
}

impl ComfortChecks {
    /// All six pass.
    pub fn all(&self) -> bool {
        self.lon_accel && self.lat_accel && self.jerk_magnitude && self.lon_jerk && self.yaw_accel && self.yaw_rate
    }
}

fn factorial(n: usize) -> f64 {
    (1..=n).map(|v| v as f64).product()
}

/// scipy `savgol_coeffs(window, polyorder, deriv, delta, use='conv')`: minimum-norm solution of A c = y.
fn savgol_coeffs(window: usize, poly: usize, deriv: usize, delta: f64) -> Vec<f64> {
    let half = window / 2;
    let pos = if window.is_multiple_of(2) { half as f64 - 0.5 } else { half as f64 };
    // x = arange(-pos, window - pos)[::-1]
    let xs: Vec<f64> = (0..window).map(|i| -pos + i as f64).rev().collect();
    let k = poly + 1;
    let a: Vec<Vec<f64>> = (0..k).map(|o| xs.iter().map(|x| x.powi(o as i32)).collect()).collect();
    let mut y = vec![0.0; k];
    if deriv < k {
        y[deriv] = factorial(deriv) / delta.powi(deriv as i32);
    }
    // c = Aᵀ (A Aᵀ)⁻¹ y
    let mut aat = vec![0.0; k * k];
    for i in 0..k {
        for j in 0..k {
            aat[i * k + j] = a[i].iter().zip(&a[j]).map(|(p, q)| p * q).sum();
        }
    }
    let z = solve(aat, y, k).unwrap_or_else(|| vec![0.0; k]);
    (0..window).map(|w| (0..k).map(|i| a[i][w] * z[i]).sum()).collect()
}

/// `np.polyfit(arange(n), y, deg)` (highest power first), via QR on the column-scaled Vandermonde.
fn polyfit(y: &[f64], deg: usize) -> Vec<f64> {
    let n = y.len();
    let k = deg + 1;
    let mut a = vec![0.0; n * k];
    for i in 0..n {
        for j in 0..k {
            a[i * k + j] = (i as f64).powi((deg - j) as i32);
        }
    }
    let mut scale = vec![0.0; k];
    for j in 0..k {
        scale[j] = (0..n).map(|i| a[i * k + j] * a[i * k + j]).sum::<f64>().sqrt();
        if scale[j] == 0.0 {
            scale[j] = 1.0;
        }
        for i in 0..n {
            a[i * k + j] /= scale[j];
        }
    }
    let c = lstsq(&a, y, n, k);
    c.iter().zip(&scale).map(|(c, s)| c / s).collect()
}

fn polyder(c: &[f64], m: usize) -> Vec<f64> {
    let mut c = c.to_vec();
    for _ in 0..m {
        let n = c.len();
        if n <= 1 {
            return vec![0.0];
        }
        c = (0..n - 1).map(|i| c[i] * (n - 1 - i) as f64).collect();
    }
    c
}

fn polyval(c: &[f64], x: f64) -> f64 {
    c.iter().fold(0.0, |acc, &v| acc * x + v)
}

/// scipy `savgol_filter(x, window, polyorder, deriv, delta, mode='interp')`.
pub fn savgol_filter(x: &[f64], window: usize, poly: usize, deriv: usize, delta: f64) -> Vec<f64> {
    let n = x.len();
    if window > n || poly >= window || n == 0 {
        return x.to_vec();
    }
    let coeffs = savgol_coeffs(window, poly, deriv, delta);
    // convolve1d(mode='constant'): weights reversed; even sizes shift the origin by one.
    let w: Vec<f64> = coeffs.iter().rev().copied().collect();
    let center = if window % 2 == 1 { window / 2 } else { window / 2 - 1 };
    let mut out = vec![0.0; n];
    for (i, o) in out.iter_mut().enumerate() {
        let mut s = 0.0;
        for (j, wj) in w.iter().enumerate() {
            let idx = i as isize + j as isize - center as isize;
            if idx >= 0 && (idx as usize) < n {
                s += wj * x[idx as usize];
            }
        }
        *o = s;
    }
    // _fit_edges_polyfit
    let half = window / 2;
    let scale = delta.powi(deriv as i32);
    let fit_edge = |ws: usize, is: usize, ie: usize, out: &mut Vec<f64>| {
        let mut c = polyfit(&x[ws..ws + window], poly);
        if deriv > 0 {
            c = polyder(&c, deriv);
        }
        for (i, o) in out.iter_mut().enumerate().take(ie).skip(is) {
            *o = polyval(&c, (i - ws) as f64) / scale;
        }
    };
    fit_edge(0, 0, half, &mut out);
    fit_edge(n - window, n - half, n, &mut out);
    out
}

/// `_phase_unwrap`: `h − 2π·cumsum(round(diff(h) / 2π))` (half to even).
fn phase_unwrap(h: &[f64]) -> Vec<f64> {
    let two_pi = 2.0 * std::f64::consts::PI;
    let mut out = Vec::with_capacity(h.len());
    let mut adj = 0.0;
    for i in 0..h.len() {
        if i > 0 {
            adj += ((h[i] - h[i - 1]) / two_pi).round_ties_even();
        }
        out.push(h[i] - two_pi * adj);
    }
    out
}

/// numpy's pairwise summation (`pairwise_sum` for n ≤ 128: eight running sums, combined as a tree), so
/// `dx.mean()` rounds as NAVSIM's does.
fn numpy_sum(a: &[f64]) -> f64 {
    let n = a.len();
    if n < 8 {
        return a.iter().fold(0.0, |s, x| s + x);
    }
    if n > 128 {
        let half = (n / 2) - (n / 2) % 8;
        return numpy_sum(&a[..half]) + numpy_sum(&a[half..]);
    }
    let mut r = [0.0f64; 8];
    r.copy_from_slice(&a[..8]);
    let mut i = 8;
    while i < n - n % 8 {
        for j in 0..8 {
            r[j] += a[i + j];
        }
        i += 8;
    }
    let mut res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
    while i < n {
        res += a[i];
        i += 1;
    }
    res
}

fn within(v: &[f64], lo: f64, hi: f64) -> bool {
    v.iter().all(|&x| x > lo && x < hi)
}

/// `ego_is_comfortable` for one proposal's simulated states (time axis 0.1·k).
pub fn comfort_checks(states: &[StateArray]) -> ComfortChecks {
    let n = states.len();
    let times: Vec<f64> = (0..n).map(|k| k as f64 * 0.1).collect();
    let diffs: Vec<f64> = times.windows(2).map(|w| w[1] - w[0]).collect();
    let delta = if diffs.is_empty() { 0.1 } else { numpy_sum(&diffs) / diffs.len() as f64 };
    let ax: Vec<f64> = states.iter().map(|s| s[si::AX]).collect();
    let ay: Vec<f64> = states.iter().map(|s| s[si::AY]).collect();
    let mag: Vec<f64> = ax.iter().zip(&ay).map(|(a, b)| a.hypot(*b)).collect();
    let heading = phase_unwrap(&states.iter().map(|s| s[si::HEADING]).collect::<Vec<_>>());

    let acc = |sig: &[f64], window: usize| -> Vec<f64> {
        savgol_filter(sig, window.min(n), 2, 0, 1.0).into_iter().map(round8).collect()
    };
    let jerk = |sig: &[f64]| -> Vec<f64> {
        let a = acc(sig, 8);
        savgol_filter(&a, n.min(n), 2, 1, delta).into_iter().map(round8).collect()
    };
    let yaw = |deriv: usize, poly: usize| -> Vec<f64> {
        savgol_filter(&heading, 5.min(n), poly, deriv, delta).into_iter().map(round8).collect()
    };
    ComfortChecks {
        lon_accel: within(&acc(&ax, n), MIN_LON_ACCEL, MAX_LON_ACCEL),
        lat_accel: within(&acc(&ay, n), -MAX_ABS_LAT_ACCEL, MAX_ABS_LAT_ACCEL),
        jerk_magnitude: within(&jerk(&mag), -MAX_ABS_MAG_JERK, MAX_ABS_MAG_JERK),
        lon_jerk: within(&jerk(&ax), -MAX_ABS_LON_JERK, MAX_ABS_LON_JERK),
        yaw_accel: within(&yaw(2, 3), -MAX_ABS_YAW_ACCEL, MAX_ABS_YAW_ACCEL),
        yaw_rate: within(&yaw(1, 2), -MAX_ABS_YAW_RATE, MAX_ABS_YAW_RATE),
    }
}
