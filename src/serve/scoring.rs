//! The PDM scorer as the service calls it: domain result → `drama.v1.PdmScore`.

use super::errors::ServiceError;
use crate::{
    api::pb,
    scene::scoring::{ScoringScene, Trajectory},
};

/// Scores `trajectory` on `scene` (PDM-Closed supplies the reference when the scene has none).
pub fn score(_scene: &ScoringScene, _trajectory: &Trajectory) -> Result<pb::PdmScore, ServiceError> {
    // INTEGRATION-PENDING: replaced by crate::pdm::score once the scorer lands.
    Err(ServiceError::Internal("scorer not integrated".into()))
}
