//! Batch LQR tracker (`pdm_planner/simulation/batch_lqr.py: BatchLQRTracker`) and its reference profiles
//! (`batch_lqr_utils.py: get_velocity_curvature_profiles_with_derivatives_from_poses`).

use super::DT;
use crate::pdm::util::{normalize_angle, principal_value, solve};
use crate::pdm::{StateArray, WHEEL_BASE, si};

const Q_LON: f64 = 10.0;
const R_LON: f64 = 1.0;
const Q_LAT: [f64; 3] = [1.0, 10.0, 0.0];
const R_LAT: f64 = 1.0;
const HORIZON: usize = 10;
const STOPPING_GAIN: f64 = 0.5;
const STOPPING_VELOCITY: f64 = 0.2;
const JERK_PENALTY: f64 = 1e-4;
const CURVATURE_RATE_PENALTY: f64 = 1e-2;
const INITIAL_CURVATURE_PENALTY: f64 = 1e-10;

/// The tracker for one proposal: its reference poses and fitted velocity / curvature profiles.
#[derive(Debug, Clone)]
pub struct LqrTracker {
    poses: Vec<[f64; 3]>,
    /// Fitted velocity profile (40 values).
    pub velocity: Vec<f64>,
    /// Fitted curvature profile (40 values).
    pub curvature: Vec<f64>,
}

/// `_generate_profile_from_initial_condition_and_derivatives`: cumulative sum of [x0, d0·dt, d1·dt, …].
fn profile(initial: f64, derivs: &[f64], dt: f64) -> Vec<f64> {
    let mut out = Vec::with_capacity(derivs.len() + 1);
    let mut cumsum = 0.0;
    out.push(initial);
    for d in derivs {
        cumsum += d * dt;
        out.push(initial + cumsum);
    }
    out
}

/// `_fit_initial_velocity_and_acceleration_profile`: `z = pinv(AᵀA + λRᵀR)·Aᵀy` with A (2m×m): rows 2i, 2i+1
/// = dt·(cos, sin) h_i in column 0 and dt²·(cos, sin) h_i in columns 1..=i. Since cos² + sin² = 1,
/// (AᵀA)[a][b] = w_a·w_b·#{i ≥ max(a, b)}, built in O(m²); M is well conditioned, so an LU solve matches the
/// pseudo-inverse to rounding.
fn fit_velocity(disp: &[[f64; 2]], headings: &[f64], dt: f64) -> (f64, Vec<f64>) {
    let m = disp.len();
    let w = |j: usize| if j == 0 { dt } else { dt * dt };
    let mut ata = vec![0.0; m * m];
    for a in 0..m {
        for b in 0..m {
            let count = (m - a.max(b)) as f64;
            ata[a * m + b] = w(a) * w(b) * count;
        }
    }
    // Aᵀy[a] = w_a · Σ_{i ≥ a} (cos h_i·dx_i + sin h_i·dy_i)
    let mut aty = vec![0.0; m];
    let mut suffix = 0.0;
    for i in (0..m).rev() {
        suffix += headings[i].cos() * disp[i][0] + headings[i].sin() * disp[i][1];
        aty[i] = w(i) * suffix;
    }
    // R = [0 | B] with B = `_make_banded_difference_matrix(m − 2)`. That helper assigns `[:, 1:] = eye` and
    // then `[:, :-1] = -eye`; the second, full-block assignment overwrites the +1 entries except in the last
    // row, so B = −I with one +1 at (m−3, m−2). NAVSIM's numbers come from this matrix, so we use it too:
    // RᵀR = I on columns 1..=m−2 plus the last row's (−1, +1) pair on columns m−2, m−1.
    if m >= 3 {
        let n = m - 2;
        for i in 0..n {
            ata[(1 + i) * m + (1 + i)] += JERK_PENALTY;
        }
        let (c0, c1) = (n, n + 1);
        ata[c1 * m + c1] += JERK_PENALTY;
        ata[c0 * m + c1] -= JERK_PENALTY;
        ata[c1 * m + c0] -= JERK_PENALTY;
    }
    let x = solve(ata, aty, m).unwrap_or_else(|| vec![0.0; m]);
    (x[0], x[1..].to_vec())
}

/// `_fit_initial_curvature_and_curvature_rate_profile`: A (m×m) with v_i·dt in column 0 and v_i·dt² in
/// columns 1..=i; Q = diag(1e-10, 1e-2, …); (AᵀA)[a][b] = w_a·w_b·Σ_{i ≥ max(a, b)} v_i².
fn fit_curvature(dh: &[f64], velocity: &[f64], dt: f64) -> (f64, Vec<f64>) {
    let m = dh.len();
    let w = |j: usize| if j == 0 { dt } else { dt * dt };
    let mut suffix_v2 = vec![0.0; m + 1];
    let mut aty = vec![0.0; m];
    let mut acc = 0.0;
    for i in (0..m).rev() {
        suffix_v2[i] = suffix_v2[i + 1] + velocity[i] * velocity[i];
        acc += velocity[i] * dh[i];
        aty[i] = w(i) * acc;
    }
    let mut ata = vec![0.0; m * m];
    for a in 0..m {
        for b in 0..m {
            ata[a * m + b] = w(a) * w(b) * suffix_v2[a.max(b)];
        }
    }
    ata[0] += INITIAL_CURVATURE_PENALTY;
    for j in 1..m {
        ata[j * m + j] += CURVATURE_RATE_PENALTY;
    }
    let x = solve(ata, aty, m).unwrap_or_else(|| vec![0.0; m]);
    (x[0], x[1..].to_vec())
}

impl LqrTracker {
    /// `BatchLQRTracker.update`: fits the profiles to the reference poses (41 of them).
    pub fn new(poses: &[[f64; 3]]) -> Self {
        let n = poses.len();
        let disp: Vec<[f64; 2]> = poses.windows(2).map(|w| [w[1][0] - w[0][0], w[1][1] - w[0][1]]).collect();
        let dh: Vec<f64> = poses.windows(2).map(|w| principal_value(w[1][2] - w[0][2])).collect();
        let headings: Vec<f64> = poses[..n.saturating_sub(1)].iter().map(|p| p[2]).collect();
        let (v0, acc) = fit_velocity(&disp, &headings, DT);
        let velocity = profile(v0, &acc, DT);
        let (k0, krate) = fit_curvature(&dh, &velocity, DT);
        let curvature = profile(k0, &krate, DT);
        Self { poses: poses.to_vec(), velocity, curvature }
    }

    /// `track_trajectory` at iteration `c` from state `s`: (acceleration, steering-rate) command.
    pub fn track(&self, c: usize, s: &StateArray) -> (f64, f64) {
        let rp = self.poses[c.min(self.poses.len() - 1)];
        let ex = s[si::X] - rp[0];
        let ey = s[si::Y] - rp[1];
        let lat = -ex * rp[2].sin() + ey * rp[2].cos();
        let head = normalize_angle(s[si::HEADING] - rp[2]);
        let lateral = [lat, head, s[si::STEERING]];
        let v = s[si::VX];

        let last = self.velocity.len() - 1;
        let r = (c + HORIZON).min(last);
        let v_ref = self.velocity[r];
        let mut kappa = [self.curvature[r]; HORIZON];
        for (j, k) in (c..r).enumerate() {
            if j < HORIZON {
                kappa[j] = self.curvature[k];
            }
        }

        if v_ref <= STOPPING_VELOCITY && v <= STOPPING_VELOCITY {
            return (-STOPPING_GAIN * (v - v_ref), 0.0);
        }
        // longitudinal one-step LQR, A = 1, B = horizon·dt
        let b = HORIZON as f64 * DT;
        let err = v - v_ref;
        let accel = -(1.0 / (b * Q_LON * b + R_LON)) * (b * Q_LON * err);

        // velocity over the horizon: cumulative sum of [v, a·dt, ...]
        let mut vel = [0.0; HORIZON];
        let mut cumsum = 0.0;
        for (j, o) in vel.iter_mut().enumerate() {
            if j > 0 {
                cumsum += accel * DT;
            }
            *o = v + cumsum;
        }
        // lateral: compose the affine steps
        let mut am = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        let mut bm = [0.0; 3];
        let mut g = [0.0; 3];
        for j in 0..HORIZON {
            let mut aj = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
            aj[0][1] = vel[j] * DT;
            aj[1][2] = vel[j] * DT / WHEEL_BASE;
            let gj = [0.0, -vel[j] * kappa[j] * DT, 0.0];
            am = matmul(&aj, &am);
            let nb = matvec(&aj, &bm);
            bm = [nb[0], nb[1], nb[2] + DT];
            let ng = matvec(&aj, &g);
            g = [ng[0] + gj[0], ng[1] + gj[1], ng[2] + gj[2]];
        }
        let mut x = matvec(&am, &lateral);
        for i in 0..3 {
            x[i] += g[i];
        }
        x[1] = normalize_angle(x[1]);
        x[2] = normalize_angle(x[2]);
        let btq = [bm[0] * Q_LAT[0], bm[1] * Q_LAT[1], bm[2] * Q_LAT[2]];
        let inv = 1.0 / (btq[0] * bm[0] + btq[1] * bm[1] + btq[2] * bm[2] + R_LAT);
        let tail = btq[0] * x[0] + btq[1] * x[1] + btq[2] * x[2];
        (accel, -inv * tail)
    }
}

fn matmul(a: &[[f64; 3]; 3], b: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let mut o = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            o[i][j] = a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j];
        }
    }
    o
}

fn matvec(a: &[[f64; 3]; 3], v: &[f64; 3]) -> [f64; 3] {
    [
        a[0][0] * v[0] + a[0][1] * v[1] + a[0][2] * v[2],
        a[1][0] * v[0] + a[1][1] * v[1] + a[1][2] * v[2],
        a[2][0] * v[0] + a[2][1] * v[1] + a[2][2] * v[2],
    ]
}
