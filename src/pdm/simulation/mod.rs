//! Closed-loop simulation of proposals: resampling to 41 poses at 10 Hz, the batch LQR tracker and the
//! kinematic bicycle model (`pdm_planner/simulation/pdm_simulator.py: PDMSimulator.simulate_proposals`).

pub mod bicycle;
pub mod lqr;
pub mod resample;

use super::StateArray;

/// Number of simulation steps (4 s at 10 Hz); states are 0..=40.
pub const NUM_STEPS: usize = 40;
/// Simulation interval (s). nuPlan's `TimePoint(100000).time_s` is `100000 * 1e-6`.
pub const DT: f64 = 100000.0 * 1e-6;

/// Simulates one proposal: `reference` are its 41 poses (x, y, heading), `initial` the ego state array.
/// State 0 is the initial state verbatim; state k is the bicycle propagated with the LQR command at k−1.
pub fn simulate(reference: &[[f64; 3]], initial: &StateArray) -> Vec<StateArray> {
    let tracker = lqr::LqrTracker::new(reference);
    let mut states = Vec::with_capacity(NUM_STEPS + 1);
    states.push(*initial);
    for k in 1..=NUM_STEPS {
        let prev = states[k - 1];
        let (accel, steering_rate) = tracker.track(k - 1, &prev);
        states.push(bicycle::propagate(&prev, accel, steering_rate, DT));
    }
    states
}
