//! NAVSIM's `ConstantVelocityAgent`: keep the current speed and heading.

use super::{PlanError, PlanInput, Planner, PlannerInfo, PlannerNeeds};
use crate::scene::context::{PLAN_INTERVAL_S, PLAN_POSES, Trajectory};

/// Drives straight ahead at the current speed: pose k is at x = speed · 0.5 s · (k + 1), y = 0, heading 0, as
/// NAVSIM's `constant_velocity_agent.py` computes it (speed = the norm of the ego-frame velocity).
#[derive(Debug, Clone, Default)]
pub struct ConstantVelocity;

impl Planner for ConstantVelocity {
    fn info(&self) -> PlannerInfo {
        PlannerInfo {
            name: "constant-velocity".into(),
            description: "NAVSIM's ConstantVelocityAgent: keeps the current speed and heading".into(),
            needs: PlannerNeeds::default(),
            model: None,
            batches: false,
        }
    }

    fn plan(&self, input: &PlanInput) -> Result<Trajectory, PlanError> {
        let [vx, vy] = input.status.velocity;
        // NAVSIM computes in float32 numpy arrays; do the same so the poses match its output bit for bit.
        let speed = (vx * vx + vy * vy).sqrt();
        let poses = (0..PLAN_POSES)
            .map(|k| {
                let t = (k as f32 + 1.0) * PLAN_INTERVAL_S as f32;
                [f64::from(t * speed), 0.0, 0.0]
            })
            .collect();
        Ok(Trajectory { poses })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::sensors::{DrivingCommand, EgoStatus};

    #[test]
    fn keeps_speed_and_heading() {
        let input = PlanInput {
            status: EgoStatus { command: DrivingCommand::Left, velocity: [3.0, 4.0], acceleration: [1.0, 0.0] },
            features: None,
            scoring: None,
        };
        let t = ConstantVelocity.plan(&input).unwrap();
        assert_eq!(t.poses.len(), 8);
        for (k, p) in t.poses.iter().enumerate() {
            assert!((p[0] - 2.5 * (k as f64 + 1.0)).abs() < 1e-6, "{p:?}");
            assert_eq!((p[1], p[2]), (0.0, 0.0));
        }
    }
}
