//! The PDM scorer (`pdm_planner/scoring/pdm_scorer.py: PDMScorer.score_proposals`, v1 weights): ego areas,
//! NC (at-fault collisions), DAC, DDC, EP (normalised over the proposals, 5 m rule), TTC, comfort and the
//! aggregate `NC·DAC·(5·EP + 5·TTC + 2·C + 0·DDC)/12`.

pub mod comfort;
pub mod epdms;
pub mod metrics;

use super::StateArray;
use super::observation::Observation;
use super::observation::occupancy::DrivableMap;
use super::path::PdmPath;
use comfort::{ComfortChecks, comfort_checks};
use metrics::EgoBoxes;

/// EP's distance threshold (m).
pub const PROGRESS_DISTANCE_THRESHOLD: f64 = 5.0;

/// Per-step ego-area flags of one proposal.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct EgoAreaFlags {
    /// More than one lane polygon holds a corner and none holds all four.
    pub multiple_lanes: Vec<bool>,
    /// Some corner is in no ROADBLOCK / INTERSECTION / CARPARK_AREA polygon.
    pub non_drivable_area: Vec<bool>,
    /// The centre is in no on-route lane polygon.
    pub oncoming_traffic: Vec<bool>,
}

/// Every value the scorer computes for one proposal.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ProposalScore {
    /// NC ∈ {0, 0.5, 1}.
    pub no_at_fault_collisions: f64,
    /// DAC ∈ {0, 1}.
    pub drivable_area_compliance: f64,
    /// DDC ∈ {0, 0.5, 1} (weight 0 in v1).
    pub driving_direction_compliance: f64,
    /// Normalised EP.
    pub ego_progress: f64,
    /// TTC ∈ {0, 1}.
    pub time_to_collision_within_bound: f64,
    /// Comfort ∈ {0, 1}.
    pub comfort: f64,
    /// The aggregate score.
    pub score: f64,
    /// Progress of the box centre along the centerline (m, clipped at 0).
    pub raw_progress_m: f64,
    /// NC·DAC.
    pub multiplicative_product: f64,
    /// First step with an at-fault collision.
    pub first_at_fault_collision_step: Option<usize>,
    /// First step with a TTC violation.
    pub first_ttc_violation_step: Option<usize>,
    /// The six comfort checks.
    pub comfort_checks: ComfortChecks,
    /// Per-step ego-area flags.
    pub ego_area_flags_per_step: EgoAreaFlags,
}

/// Scores simulated proposals against an observation, centerline, on-route lane ids and drivable map.
pub fn score_proposals(
    proposals: &[Vec<StateArray>],
    obs: &Observation,
    centerline: &PdmPath,
    route_lane_ids: &[String],
    map: &DrivableMap,
) -> Vec<ProposalScore> {
    let on_route = metrics::on_route_mask(map, route_lane_ids);
    let mut partial: Vec<Partial> =
        proposals.iter().map(|states| score_one(states, obs, centerline, map, &on_route)).collect();

    // _aggregate_scores: EP normalised by the best NC·DAC-masked progress.
    let masked: Vec<f64> = partial.iter().map(|p| p.raw_progress * p.multi).collect();
    let max = masked.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    for (p, m) in partial.iter_mut().zip(&masked) {
        p.ep = if max > PROGRESS_DISTANCE_THRESHOLD {
            m / max
        } else if p.multi == 0.0 {
            0.0
        } else {
            1.0
        };
    }
    partial
        .into_iter()
        .map(|p| {
            let weighted = (5.0 * p.ep + 5.0 * p.ttc + 2.0 * p.comfort + 0.0 * p.ddc) / 12.0;
            ProposalScore {
                no_at_fault_collisions: p.nc,
                drivable_area_compliance: p.dac,
                driving_direction_compliance: p.ddc,
                ego_progress: p.ep,
                time_to_collision_within_bound: p.ttc,
                comfort: p.comfort,
                score: p.nc * p.dac * weighted,
                raw_progress_m: p.raw_progress,
                multiplicative_product: p.multi,
                first_at_fault_collision_step: p.first_collision,
                first_ttc_violation_step: p.first_ttc,
                comfort_checks: p.checks,
                ego_area_flags_per_step: p.flags,
            }
        })
        .collect()
}

struct Partial {
    nc: f64,
    dac: f64,
    ddc: f64,
    ep: f64,
    ttc: f64,
    comfort: f64,
    multi: f64,
    raw_progress: f64,
    first_collision: Option<usize>,
    first_ttc: Option<usize>,
    checks: ComfortChecks,
    flags: EgoAreaFlags,
}

fn score_one(
    states: &[StateArray],
    obs: &Observation,
    centerline: &PdmPath,
    map: &DrivableMap,
    on_route: &[bool],
) -> Partial {
    let ego = EgoBoxes::new(states);
    let flags = metrics::ego_areas(&ego, map, on_route);
    let (nc, first_collision) = metrics::no_at_fault_collisions(states, &ego, &flags, obs);
    let dac = metrics::drivable_area_compliance(&flags);
    let ddc = metrics::driving_direction_compliance(&ego, &flags, map, false);
    let raw_progress = metrics::raw_progress(&ego, centerline);
    let (ttc, first_ttc) = metrics::time_to_collision(states, &ego, &flags, obs, map, states.len());
    let checks = comfort_checks(states);
    Partial {
        nc,
        dac,
        ddc,
        ep: 0.0,
        ttc,
        comfort: if checks.all() { 1.0 } else { 0.0 },
        multi: nc * dac,
        raw_progress,
        first_collision,
        first_ttc,
        checks,
        flags,
    }
}
