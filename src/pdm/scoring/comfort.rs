//! Comfort checks (`pdm_planner/scoring/pdm_comfort_metrics.py: ego_is_comfortable`) with scipy's
//! `savgol_filter` reproduced exactly: `savgol_coeffs` (even windows evaluated half a sample off centre),
//! `convolve1d`, and `mode='interp'` edges (`np.polyfit` on the first/last window, `np.polyval`).

use crate::pdm::util::{lstsq, round8, solve};
use crate::pdm::{REAR_AXLE_TO_CENTER, StateArray, si};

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

/// Which version of NAVSIM's comfort extraction runs (the windows and the acceleration's reference point).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ComfortVersion {
    /// navsim v1: every savgol window is the whole sequence (the jerk's inner acceleration uses 8, the yaw
    /// derivatives 5); accelerations at the rear axle.
    V1,
    /// navsim v2: the default windows (acceleration 8, jerk 15, yaw 5); longitudinal and lateral
    /// acceleration at the centre of gravity.
    V2,
}

/// `_phase_unwrap`ped headings and the mean time step of `ego_is_comfortable` (time axis 0.1·k).
fn headings_and_delta(states: &[StateArray]) -> (Vec<f64>, f64) {
    let n = states.len();
    let times: Vec<f64> = (0..n).map(|k| k as f64 * 0.1).collect();
    let diffs: Vec<f64> = times.windows(2).map(|w| w[1] - w[0]).collect();
    let delta = if diffs.is_empty() { 0.1 } else { numpy_sum(&diffs) / diffs.len() as f64 };
    (phase_unwrap(&states.iter().map(|s| s[si::HEADING]).collect::<Vec<_>>()), delta)
}

/// `_extract_ego_acceleration`: savgol (order 2) of `sig` over `min(window, n)`, rounded to 8 decimals.
fn smoothed(sig: &[f64], window: usize) -> Vec<f64> {
    savgol_filter(sig, window.min(sig.len()), 2, 0, 1.0).into_iter().map(round8).collect()
}

/// `_extract_ego_jerk`: the derivative (order 2, window `min(window, n)`) of the acceleration smoothed over 8.
fn jerk(sig: &[f64], window: usize, delta: f64) -> Vec<f64> {
    let a = smoothed(sig, 8);
    savgol_filter(&a, window.min(sig.len()), 2, 1, delta).into_iter().map(round8).collect()
}

/// `_extract_ego_yaw_rate`: derivative `deriv` of the unwrapped heading (window 5, order `poly`).
fn yaw_derivative(heading: &[f64], deriv: usize, poly: usize, delta: f64) -> Vec<f64> {
    savgol_filter(heading, 5.min(heading.len()), poly, deriv, delta).into_iter().map(round8).collect()
}

/// Rear-axle acceleration magnitude per state.
fn acceleration_magnitude(states: &[StateArray]) -> Vec<f64> {
    states.iter().map(|s| s[si::AX].hypot(s[si::AY])).collect()
}

/// `ego_is_comfortable` for one proposal's simulated states (time axis 0.1·k).
pub fn comfort_checks(states: &[StateArray]) -> ComfortChecks {
    comfort_checks_for(states, ComfortVersion::V1)
}

/// `ego_is_comfortable` of the given NAVSIM version.
pub fn comfort_checks_for(states: &[StateArray], version: ComfortVersion) -> ComfortChecks {
    let n = states.len();
    let (heading, delta) = headings_and_delta(states);
    let ax: Vec<f64> = states.iter().map(|s| s[si::AX]).collect();
    let ay: Vec<f64> = states.iter().map(|s| s[si::AY]).collect();
    let mag = acceleration_magnitude(states);
    let (lon, lat, acc_window, jerk_window) = match version {
        ComfortVersion::V1 => (ax.clone(), ay, n, n),
        ComfortVersion::V2 => {
            // state_array_to_center_state_array: get_acceleration_shifted with displacement (d, 0) adds
            // d·ω² + d·α to x and nothing to y
            let d = REAR_AXLE_TO_CENTER;
            let lon = states.iter().map(|s| s[si::AX] + d * s[si::YAW_RATE].powi(2) + d * s[si::YAW_ACCEL]).collect();
            (lon, ay, 8, 15)
        }
    };
    ComfortChecks {
        lon_accel: within(&smoothed(&lon, acc_window), MIN_LON_ACCEL, MAX_LON_ACCEL),
        lat_accel: within(&smoothed(&lat, acc_window), -MAX_ABS_LAT_ACCEL, MAX_ABS_LAT_ACCEL),
        jerk_magnitude: within(&jerk(&mag, jerk_window, delta), -MAX_ABS_MAG_JERK, MAX_ABS_MAG_JERK),
        lon_jerk: within(&jerk(&lon, jerk_window, delta), -MAX_ABS_LON_JERK, MAX_ABS_LON_JERK),
        yaw_accel: within(&yaw_derivative(&heading, 2, 3, delta), -MAX_ABS_YAW_ACCEL, MAX_ABS_YAW_ACCEL),
        yaw_rate: within(&yaw_derivative(&heading, 1, 2, delta), -MAX_ABS_YAW_RATE, MAX_ABS_YAW_RATE),
    }
}

/// Two-frame extended comfort's bounds on the RMS differences.
const EC_MAX_ACCEL_RMS: f64 = 0.7;
const EC_MAX_JERK_RMS: f64 = 0.5;
const EC_MAX_YAW_RATE_RMS: f64 = 0.1;
const EC_MAX_YAW_ACCEL_RMS: f64 = 0.1;

/// `ego_is_two_frame_extended_comfort`'s RMS differences of the overlapping states of two frames.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct ExtendedComfort {
    /// RMS difference of the acceleration magnitude (bound 0.7 m/s²).
    pub acceleration_rms: f64,
    /// RMS difference of the jerk magnitude (bound 0.5 m/s³).
    pub jerk_rms: f64,
    /// RMS difference of the yaw rate (bound 0.1 rad/s).
    pub yaw_rate_rms: f64,
    /// RMS difference of the yaw acceleration (bound 0.1 rad/s²).
    pub yaw_accel_rms: f64,
}

impl ExtendedComfort {
    /// EC: all four RMS differences within their bounds (inclusive).
    pub fn passes(&self) -> bool {
        self.acceleration_rms <= EC_MAX_ACCEL_RMS
            && self.jerk_rms <= EC_MAX_JERK_RMS
            && self.yaw_rate_rms <= EC_MAX_YAW_RATE_RMS
            && self.yaw_accel_rms <= EC_MAX_YAW_ACCEL_RMS
    }
}

/// `ego_is_two_frame_extended_comfort(current, previous)`: acceleration and jerk magnitude, yaw rate and yaw
/// acceleration (`extract_features`: yaw acceleration with order 2, unlike comfort's 3) of both state
/// sequences (same length), and the RMS of their differences.
pub fn extended_comfort(current: &[StateArray], previous: &[StateArray]) -> ExtendedComfort {
    let features = |states: &[StateArray]| {
        let (heading, delta) = headings_and_delta(states);
        let mag = acceleration_magnitude(states);
        [
            smoothed(&mag, 8),
            jerk(&mag, 15, delta),
            yaw_derivative(&heading, 1, 2, delta),
            yaw_derivative(&heading, 2, 2, delta),
        ]
    };
    let (a, b) = (features(current), features(previous));
    let rms = |i: usize| {
        let sq: Vec<f64> = a[i].iter().zip(&b[i]).map(|(x, y)| (x - y) * (x - y)).collect();
        if sq.is_empty() { 0.0 } else { (numpy_sum(&sq) / sq.len() as f64).sqrt() }
    };
    ExtendedComfort { acceleration_rms: rms(0), jerk_rms: rms(1), yaw_rate_rms: rms(2), yaw_accel_rms: rms(3) }
}
