//! The status feature, as NAVSIM's `transfuser_features.py: _get_ego_status_feature`:
//! `torch.cat([driving_command, ego_velocity, ego_acceleration])`, where NAVSIM's driving command is already a
//! one-hot of (left, straight, right, unknown).

use crate::scene::Violations;
use crate::scene::sensors::{DrivingCommand, EgoStatus};

use super::{STATUS_ACCELERATION, STATUS_LEN};

/// Index of `command` in NAVSIM's one-hot: left 0, straight 1, right 2, unknown 3.
pub fn command_index(command: DrivingCommand) -> usize {
    match command {
        DrivingCommand::Left => 0,
        DrivingCommand::Straight => 1,
        DrivingCommand::Right => 2,
        DrivingCommand::Unknown => 3,
    }
}

/// The 8 floats: command one-hot (left, straight, right, unknown), vx, vy, ax, ay. Non-finite velocity or
/// acceleration components are recorded as violations of `ego.velocity` / `ego.acceleration` (the returned
/// vector is then not used). An unspecified command is rejected by the API layer before a [`DrivingCommand`]
/// exists (the enum has no "unspecified"); [`DrivingCommand::Unknown`] is NAVSIM's explicit fourth class.
pub fn status_feature(status: &EgoStatus, violations: &mut Violations) -> [f32; STATUS_LEN] {
    for (name, values) in [("ego.velocity", status.velocity), ("ego.acceleration", status.acceleration)] {
        let bad: Vec<String> = values
            .iter()
            .zip(["x", "y"])
            .filter(|(v, _)| !v.is_finite())
            .map(|(v, axis)| format!("{axis} = {v}"))
            .collect();
        if !bad.is_empty() {
            violations.push(name, format!("must be finite numbers, got {}", bad.join(", ")));
        }
    }
    let mut out = [0.0; STATUS_LEN];
    out[command_index(status.command)] = 1.0;
    out[4..6].copy_from_slice(&status.velocity);
    out[STATUS_ACCELERATION].copy_from_slice(&status.acceleration);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn order_is_command_one_hot_then_velocity_then_acceleration() {
        let mut v = Violations::new();
        for (command, hot) in [
            (DrivingCommand::Left, 0),
            (DrivingCommand::Straight, 1),
            (DrivingCommand::Right, 2),
            (DrivingCommand::Unknown, 3),
        ] {
            let s = status_feature(&EgoStatus { command, velocity: [5.5, -0.25], acceleration: [1.5, 0.75] }, &mut v);
            let mut want = [0.0, 0.0, 0.0, 0.0, 5.5, -0.25, 1.5, 0.75];
            want[hot] = 1.0;
            assert_eq!(s, want, "{command:?}");
        }
        assert!(v.is_empty());
    }

    #[test]
    fn non_finite_values_are_violations() {
        let mut v = Violations::new();
        let st = EgoStatus {
            command: DrivingCommand::Left,
            velocity: [f32::NAN, 1.0],
            acceleration: [f32::INFINITY, f32::NEG_INFINITY],
        };
        status_feature(&st, &mut v);
        assert_eq!(v.0.len(), 2);
        assert_eq!(v.0[0].field, "ego.velocity");
        assert!(v.0[0].description.contains("x = NaN"), "{}", v.0[0].description);
        assert_eq!(v.0[1].field, "ego.acceleration");
        assert!(v.0[1].description.contains("y = -inf"), "{}", v.0[1].description);
    }
}
