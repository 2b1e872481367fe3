//! The PDM scorer as the service calls it: validation with request paths, and the domain result →
//! `drama.v1.PdmScore`.

use super::errors::ServiceError;
use crate::{
    api::pb,
    pdm::{self, PdmError},
    scene::{
        FieldViolation,
        scoring::{ScoringScene, Trajectory},
    },
};

/// Puts the scorer's paths (relative to the scoring message, or `trajectory.*` for the plan) where they are
/// in a request: `scene.scoring.route.centerline`, `trajectory.poses[2]`.
fn request_paths(v: Vec<FieldViolation>) -> Vec<FieldViolation> {
    v.into_iter().map(|f| if f.field.starts_with("trajectory") { f } else { f.prefixed("scene.scoring") }).collect()
}

/// The scorer's semantic checks of a scene (and a plan), with request paths; empty when all is well.
pub fn validate(scene: &ScoringScene, plan: Option<&Trajectory>) -> Vec<FieldViolation> {
    request_paths(pdm::validate(scene, plan))
}

/// Maps a scorer or PDM-Closed failure to the service error.
pub fn error(e: PdmError) -> ServiceError {
    match e {
        PdmError::Invalid(v) => ServiceError::InvalidArgument(request_paths(v)),
        PdmError::NoRoute(why) => ServiceError::FailedPrecondition(why),
    }
}

/// Scores `trajectory` on `scene` (PDM-Closed supplies the reference when the scene has none).
pub fn score(scene: &ScoringScene, trajectory: &Trajectory) -> Result<pb::PdmScore, ServiceError> {
    let r = pdm::score(scene, trajectory).map_err(error)?;
    Ok(pb::PdmScore {
        no_at_fault_collisions: r.no_at_fault_collisions,
        drivable_area_compliance: r.drivable_area_compliance,
        ego_progress: r.ego_progress,
        time_to_collision_within_bound: r.time_to_collision_within_bound,
        comfort: r.comfort,
        driving_direction_compliance: r.driving_direction_compliance,
        score: r.score,
        reference_source: if scene.reference.is_some() { "request" } else { "pdm-closed" }.into(),
    })
}
