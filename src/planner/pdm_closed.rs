//! NAVSIM's PDM-Closed as a planner: 15 IDM proposals along the route centerline and its ±1 m offsets, scored
//! with the PDM scorer against constant-velocity forecasts; the first best wins (see [`crate::pdm::closed`]).

use super::{PlanError, PlanInput, Planner, PlannerInfo, PlannerNeeds};
use crate::{
    pdm::{self, PdmError},
    scene::context::Trajectory,
};

/// The PDM-Closed planner (rule-based; needs `scene.scoring`).
#[derive(Debug, Clone, Default)]
pub struct PdmClosed;

impl Planner for PdmClosed {
    fn info(&self) -> PlannerInfo {
        PlannerInfo {
            name: "pdm-closed".into(),
            description: "NAVSIM's PDM-Closed: IDM proposals on the route centerline, chosen by the PDM scorer".into(),
            needs: PlannerNeeds { scoring: true, ..Default::default() },
            model: None,
            batches: false,
        }
    }

    fn plan(&self, input: &PlanInput) -> Result<Trajectory, PlanError> {
        let scene =
            input.scoring.as_deref().ok_or_else(|| PlanError::Unplannable("pdm-closed needs scene.scoring".into()))?;
        match pdm::closed::plan(scene) {
            Ok(p) => Ok(Trajectory { poses: p.poses }),
            Err(PdmError::NoRoute(why)) => Err(PlanError::Unplannable(why)),
            Err(e @ PdmError::Invalid(_)) => Err(PlanError::Unplannable(e.to_string())),
        }
    }

    fn warmup_input(&self) -> Option<PlanInput> {
        let (scene, _) = pdm::synthetic::dense_scene();
        let mut input = super::constant_velocity::ConstantVelocity.warmup_input()?;
        input.scoring = Some(std::sync::Arc::new(scene));
        Some(input)
    }
}
