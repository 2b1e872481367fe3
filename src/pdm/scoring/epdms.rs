//! NAVSIM v2's `PDMScorer.score_proposals` (navsim v2.2; identical in v2.1.2): the multiplicative NC, DAC,
//! DDC (intersections not counted) and TLC, the weighted EP (normalised by the best multiplier-masked
//! progress, clipped to [0, 1]), TTC (the steps whose look-ahead stays inside the horizon), LK and HC, and
//! the per-proposal score without two-frame extended comfort, `prod · (5·EP + 5·TTC + 2·LK + 2·HC) / 14`.

use super::comfort::{ComfortChecks, ComfortVersion, comfort_checks_for};
use super::metrics::{self, EgoBoxes, TTC_OFFSETS};
use super::{EgoAreaFlags, PROGRESS_DISTANCE_THRESHOLD};
use crate::pdm::StateArray;
use crate::pdm::observation::Observation;
use crate::pdm::observation::occupancy::DrivableMap;
use crate::pdm::observation::traffic_lights::RedLights;
use crate::pdm::path::PdmPath;

/// The weights of EP, TTC, LK, HC and EC (`PDMScorerConfig`).
pub const WEIGHTS: [f64; 5] = [5.0, 5.0, 2.0, 2.0, 2.0];

/// The eight EPDMS sub-scores of one proposal, named (and serialised) as NAVSIM's result columns.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct EpdmsSubScores {
    /// NC ∈ {0, 0.5, 1}.
    pub no_at_fault_collisions: f64,
    /// DAC ∈ {0, 1}.
    pub drivable_area_compliance: f64,
    /// DDC ∈ {0, 0.5, 1}.
    pub driving_direction_compliance: f64,
    /// TLC ∈ {0, 1}.
    pub traffic_light_compliance: f64,
    /// EP ∈ [0, 1].
    pub ego_progress: f64,
    /// TTC ∈ {0, 1}.
    pub time_to_collision_within_bound: f64,
    /// LK ∈ {0, 1}.
    pub lane_keeping: f64,
    /// HC ∈ {0, 1}.
    pub history_comfort: f64,
}

impl EpdmsSubScores {
    /// In column order (NC, DAC, DDC, TLC, EP, TTC, LK, HC), for averaging.
    pub fn to_array(&self) -> [f64; 8] {
        [
            self.no_at_fault_collisions,
            self.drivable_area_compliance,
            self.driving_direction_compliance,
            self.traffic_light_compliance,
            self.ego_progress,
            self.time_to_collision_within_bound,
            self.lane_keeping,
            self.history_comfort,
        ]
    }

    /// From column order (the inverse of [`EpdmsSubScores::to_array`]).
    pub fn from_array([nc, dac, ddc, tlc, ep, ttc, lk, hc]: [f64; 8]) -> Self {
        Self {
            no_at_fault_collisions: nc,
            drivable_area_compliance: dac,
            driving_direction_compliance: ddc,
            traffic_light_compliance: tlc,
            ego_progress: ep,
            time_to_collision_within_bound: ttc,
            lane_keeping: lk,
            history_comfort: hc,
        }
    }
}

/// Every value the v2 scorer computes for one proposal.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct EpdmsProposalScore {
    /// The sub-scores.
    #[serde(flatten)]
    pub sub: EpdmsSubScores,
    /// NC·DAC·DDC·TLC.
    pub multiplicative_metrics_prod: f64,
    /// The score without extended comfort (NAVSIM's `pdm_score` column).
    pub pdm_score: f64,
    /// Progress of the box centre along the centerline (m, clipped at 0).
    pub raw_progress_m: f64,
    /// First step with an at-fault collision.
    pub first_at_fault_collision_step: Option<usize>,
    /// First step with a TTC violation.
    pub first_ttc_violation_step: Option<usize>,
    /// The six comfort checks over the history-padded states (`None` without a history).
    pub history_comfort_checks: Option<ComfortChecks>,
    /// Per-step ego-area flags.
    pub ego_area_flags_per_step: EgoAreaFlags,
}

impl EpdmsProposalScore {
    /// The weighted metrics EP, TTC, LK, HC in NAVSIM's `WeightedMetricIndex` order (EC comes last).
    pub fn weighted_metrics(&self) -> [f64; 4] {
        let s = &self.sub;
        [s.ego_progress, s.time_to_collision_within_bound, s.lane_keeping, s.history_comfort]
    }
}

/// What the v2 scorer reads besides the proposals: the observation after the traffic policy, the route,
/// the map, the red lights and the history-comfort past states.
pub struct ScoringInputs<'a> {
    /// The agents as the log-replay policy leaves them.
    pub observation: &'a Observation,
    /// Route centerline.
    pub centerline: &'a PdmPath,
    /// On-route lane ids.
    pub route_lane_ids: &'a [String],
    /// Drivable map.
    pub map: &'a DrivableMap,
    /// Red on-route connectors per step.
    pub red_lights: &'a RedLights,
    /// The interpolated past states put before each proposal for HC; `None`: HC is 1.
    pub history: Option<&'a [StateArray]>,
}

/// `sum(metrics · weights) / sum(weights)` summed in NAVSIM's order (numpy sums fewer than 8 terms left to
/// right).
pub fn weighted_average(metrics: &[f64], weights: &[f64]) -> f64 {
    let num = metrics.iter().zip(weights).fold(0.0, |acc, (m, w)| acc + m * w);
    let den = weights.iter().fold(0.0, |acc, w| acc + w);
    num / den
}

/// Scores simulated proposals (41 states each) as the v2 scorer does.
pub fn score_proposals(proposals: &[Vec<StateArray>], inputs: &ScoringInputs<'_>) -> Vec<EpdmsProposalScore> {
    let on_route = metrics::on_route_mask(inputs.map, inputs.route_lane_ids);
    let mut scores: Vec<EpdmsProposalScore> = proposals.iter().map(|s| score_one(s, inputs, &on_route)).collect();
    // _aggregate_pdm_scores
    let norm =
        scores.iter().map(|s| s.raw_progress_m * s.multiplicative_metrics_prod).fold(f64::NEG_INFINITY, f64::max);
    for s in &mut scores {
        s.sub.ego_progress =
            if norm > PROGRESS_DISTANCE_THRESHOLD { (s.raw_progress_m / norm).clamp(0.0, 1.0) } else { 1.0 };
        s.pdm_score = s.multiplicative_metrics_prod * weighted_average(&s.weighted_metrics(), &WEIGHTS[..4]);
    }
    scores
}

fn score_one(states: &[StateArray], inputs: &ScoringInputs<'_>, on_route: &[bool]) -> EpdmsProposalScore {
    let ego = EgoBoxes::new(states);
    let map = inputs.map;
    let flags = metrics::ego_areas(&ego, map, on_route);
    let (nc, first_collision) = metrics::no_at_fault_collisions(states, &ego, &flags, inputs.observation);
    let dac = metrics::drivable_area_compliance(&flags);
    let tlc = metrics::traffic_light_compliance(&ego, inputs.red_lights);
    let ddc = metrics::driving_direction_compliance(&ego, &flags, map, true);
    let raw_progress = metrics::raw_progress(&ego, inputs.centerline);
    let ttc_steps = states.len().saturating_sub(TTC_OFFSETS[TTC_OFFSETS.len() - 1]);
    let (ttc, first_ttc) = metrics::time_to_collision(states, &ego, &flags, inputs.observation, map, ttc_steps);
    let lk = metrics::lane_keeping(&ego, inputs.centerline, map);
    let history_checks = inputs.history.map(|h| {
        let padded: Vec<StateArray> = h.iter().chain(states).copied().collect();
        comfort_checks_for(&padded, ComfortVersion::V2)
    });
    let hc = if history_checks.is_none_or(|c| c.all()) { 1.0 } else { 0.0 };
    EpdmsProposalScore {
        sub: EpdmsSubScores {
            no_at_fault_collisions: nc,
            drivable_area_compliance: dac,
            driving_direction_compliance: ddc,
            traffic_light_compliance: tlc,
            ego_progress: 0.0,
            time_to_collision_within_bound: ttc,
            lane_keeping: lk,
            history_comfort: hc,
        },
        multiplicative_metrics_prod: nc * dac * ddc * tlc,
        pdm_score: 0.0,
        raw_progress_m: raw_progress,
        first_at_fault_collision_step: first_collision,
        first_ttc_violation_step: first_ttc,
        history_comfort_checks: history_checks,
        ego_area_flags_per_step: flags,
    }
}
