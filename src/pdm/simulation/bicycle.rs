//! Kinematic bicycle model, rear-axle reference, explicit Euler
//! (`pdm_planner/simulation/batch_kinematic_bicycle.py: BatchKinematicBicycleModel.propagate_state`).

use crate::pdm::util::principal_value;
use crate::pdm::{StateArray, WHEEL_BASE, si};

/// Acceleration low-pass time constant (s).
pub const ACCEL_TIME_CONSTANT: f64 = 0.2;
/// Steering-angle low-pass time constant (s).
pub const STEERING_TIME_CONSTANT: f64 = 0.05;
/// Steering-angle limit (rad).
pub const MAX_STEERING_ANGLE: f64 = std::f64::consts::PI / 3.0;

/// One step: command filtering (`_update_commands`), derivatives from the previous state with the filtered
/// commands (`get_state_dot`), forward integration; only the steering angle is clipped.
pub fn propagate(s: &StateArray, accel_cmd: f64, steering_rate_cmd: f64, dt: f64) -> StateArray {
    let accel = s[si::AX];
    let delta = s[si::STEERING];
    let ideal_delta = dt * steering_rate_cmd + delta;
    let new_accel = dt / (dt + ACCEL_TIME_CONSTANT) * (accel_cmd - accel) + accel;
    let new_delta = dt / (dt + STEERING_TIME_CONSTANT) * (ideal_delta - delta) + delta;
    let new_rate = (new_delta - delta) / dt;

    let v = s[si::VX];
    let h = s[si::HEADING];
    let x_dot = v * h.cos();
    let y_dot = v * h.sin();
    let h_dot = v * delta.tan() / WHEEL_BASE;

    let mut out = *s;
    out[si::X] = s[si::X] + x_dot * dt;
    out[si::Y] = s[si::Y] + y_dot * dt;
    out[si::HEADING] = principal_value(h + h_dot * dt);
    out[si::VX] = v + new_accel * dt;
    out[si::VY] = 0.0;
    out[si::STEERING] = (delta + new_rate * dt).clamp(-MAX_STEERING_ANGLE, MAX_STEERING_ANGLE);
    out[si::YAW_RATE] = out[si::VX] * out[si::STEERING].tan() / WHEEL_BASE;
    out[si::YAW_ACCEL] = (out[si::YAW_RATE] - s[si::YAW_RATE]) / dt;
    out[si::AX] = new_accel;
    out[si::AY] = 0.0;
    out[si::STEERING_RATE] = new_rate;
    out
}
