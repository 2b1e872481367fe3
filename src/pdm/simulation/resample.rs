//! Resampling of trajectories to the 41 poses the tracker follows (`navsim/evaluate/pdm_score.py:
//! transform_trajectory, get_trajectory_as_array` with nuPlan's `InterpolatedTrajectory`).

use crate::pdm::util::{interp1d, principal_value, unwrap};
use crate::pdm::{StateArray, ego_state_array};
use crate::scene::context::{EgoState, PastEgoState, Pose};

/// The ego's timestamp (µs) the shared NAVSIM cases were generated with. It matters: NAVSIM samples at
/// `int((t + t0) * 1e6)`, and the float sum truncates some samples by 1 µs (for t0 = 1 s: the 3.1 s sample
/// becomes 3 099 999 µs), which moves a reference pose by v·1 µs and shows in the tracker's acceleration.
pub const CASE_START_TIME_US: i64 = 1_000_000;

/// The 41 absolute sample times (µs) of `get_trajectory_as_array`: `int((t + t0·1e-6) * 1e6)` for
/// `t = arange(0, 4.1, 0.1)`.
pub fn sample_times_us(start_us: i64) -> [i64; 41] {
    let t0 = start_us as f64 * 1e-6;
    let mut out = [0i64; 41];
    for (k, o) in out.iter_mut().enumerate() {
        *o = ((k as f64 * 0.1 + t0) * 1e6) as i64;
    }
    out
}

/// nuPlan `relative_to_absolute_poses(origin, [pose])`: SE(2) matrix product, heading from the matrix.
pub fn relative_to_absolute(origin: [f64; 3], rel: Pose) -> Pose {
    let (c0, s0) = (origin[2].cos(), origin[2].sin());
    let (c1, s1) = (rel[2].cos(), rel[2].sin());
    // [[c0, -s0, x0], [s0, c0, y0]] @ [[c1, -s1, x1], [s1, c1, y1]]
    let m00 = c0 * c1 + (-s0) * s1;
    let m10 = s0 * c1 + c0 * s1;
    let x = c0 * rel[0] + (-s0) * rel[1] + origin[0];
    let y = s0 * rel[0] + c0 * rel[1] + origin[1];
    [x, y, m10.atan2(m00)]
}

/// Samples knots `(time_us, x, y, heading)` at the 41 sample times (clipped to the knots' span): linear in
/// x, y; heading interpolated on the unwrapped sequence and wrapped back.
pub fn sample_knots(knots: &[(i64, Pose)], start_us: i64) -> Vec<[f64; 3]> {
    let ts: Vec<f64> = knots.iter().map(|k| k.0 as f64).collect();
    let xs: Vec<f64> = knots.iter().map(|k| k.1[0]).collect();
    let ys: Vec<f64> = knots.iter().map(|k| k.1[1]).collect();
    let hs: Vec<f64> = unwrap(&knots.iter().map(|k| k.1[2]).collect::<Vec<_>>());
    let (t0, t1) = (knots.first().map(|k| k.0).unwrap_or(0), knots.last().map(|k| k.0).unwrap_or(0));
    sample_times_us(start_us)
        .iter()
        .map(|&t| {
            let t = t.clamp(t0, t1) as f64;
            [interp1d(&ts, &xs, t), interp1d(&ts, &ys, t), principal_value(interp1d(&ts, &hs, t))]
        })
        .collect()
}

/// The plan (8 ego-frame poses at 0.5 s) as 41 global poses: the initial ego pose at t = 0, then the poses.
/// Knot times follow `_get_fixed_timesteps`: `int((0.5·i + 0.5 + t0) * 1e6)`.
pub fn plan_reference(ego: &EgoState, poses: &[Pose], start_us: i64) -> Vec<[f64; 3]> {
    let origin = [ego.x, ego.y, ego.heading];
    let t0 = start_us as f64 * 1e-6;
    let mut knots = vec![(start_us, origin)];
    for (i, p) in poses.iter().enumerate() {
        let t = ((i as f64 * 0.5 + 0.5 + t0) * 1e6) as i64;
        knots.push((t, relative_to_absolute(origin, *p)));
    }
    sample_knots(&knots, start_us)
}

/// A reference trajectory given as rows `[t, x, y, heading]`, optionally with row 0 replaced by the ego pose.
/// Row times are relative to the ego's timestamp `start_us`.
pub fn rows_reference(ego: &EgoState, rows: &[[f64; 4]], replace_first: bool, start_us: i64) -> Vec<[f64; 3]> {
    let knots: Vec<(i64, Pose)> = rows
        .iter()
        .enumerate()
        .map(|(i, r)| {
            let t = start_us + (r[0] * 1e6).round() as i64;
            if i == 0 && replace_first { (t, [ego.x, ego.y, ego.heading]) } else { (t, [r[1], r[2], r[3]]) }
        })
        .collect();
    sample_knots(&knots, start_us)
}

/// History comfort's past states (`PDMScorer._calculate_history_comfort`): nuPlan's `InterpolatedTrajectory`
/// over the past states and the initial state (linear in everything but heading, yaw rate and yaw
/// acceleration, which are unwrapped, interpolated and wrapped back), sampled every 0.1 s from the oldest
/// state up to but excluding t = 0, and the last sample dropped (NAVSIM: 14 states for −1.5 … −0.2 s).
/// Empty when there are no past states.
pub fn history_states(ego: &EgoState, past: &[PastEgoState]) -> Vec<StateArray> {
    let Some(first) = past.first() else { return Vec::new() };
    let mut knots: Vec<(f64, StateArray)> = past
        .iter()
        .map(|p| {
            let t = (p.t * 1e6).round();
            (t, [p.x, p.y, p.heading, p.vx, p.vy, p.ax, p.ay, 0.0, 0.0, 0.0, 0.0])
        })
        .collect();
    knots.push((0.0, ego_state_array(ego)));
    let ts: Vec<f64> = knots.iter().map(|k| k.0).collect();
    let column = |i: usize| -> Vec<f64> { knots.iter().map(|k| k.1[i]).collect() };
    let mut cols: Vec<Vec<f64>> = (0..11).map(column).collect();
    // AngularInterpolator: heading, angular velocity and acceleration
    for i in [2usize, 9, 10] {
        cols[i] = unwrap(&cols[i]);
    }
    let start = (first.t * 1e6).round() as i64;
    let times: Vec<i64> = (start..0).step_by(100_000).collect();
    let keep = times.len().saturating_sub(1);
    times[..keep]
        .iter()
        .map(|&t| {
            let t = t as f64;
            std::array::from_fn(|i| {
                let v = interp1d(&ts, &cols[i], t);
                if matches!(i, 2 | 9 | 10) { principal_value(v) } else { v }
            })
        })
        .collect()
}
