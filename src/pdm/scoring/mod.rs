//! The PDM scorer (`pdm_planner/scoring/pdm_scorer.py: PDMScorer.score_proposals`, v1 weights): ego areas,
//! NC (at-fault collisions), DAC, DDC, EP (normalised over the proposals, 5 m rule), TTC, comfort and the
//! aggregate `NC·DAC·(5·EP + 5·TTC + 2·C + 0·DDC)/12`.

pub mod comfort;

use super::geometry::{P2, polygons_intersect, segment_intersects_polygon};
use super::observation::Observation;
use super::observation::occupancy::DrivableMap;
use super::path::PdmPath;
use super::{StateArray, ego_coords, si};
use crate::scene::scoring::MapLayer;
use comfort::{ComfortChecks, comfort_checks};

/// EP's distance threshold (m).
pub const PROGRESS_DISTANCE_THRESHOLD: f64 = 5.0;
const TTC_STOPPED_SPEED: f64 = 5e-3;
const COLLISION_STOPPED_SPEED: f64 = 5e-2;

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

/// `get_agent_relative_angle`: arccos of the ego heading · unit vector to the object (NaN when coincident).
fn relative_angle(rear: [f64; 3], c: P2) -> f64 {
    let v = [c[0] - rear[0], c[1] - rear[1]];
    let norm = (v[0] * v[0] + v[1] * v[1]).sqrt();
    let dot = rear[2].cos() * (v[0] / norm) + rear[2].sin() * (v[1] / norm);
    dot.acos()
}
fn is_ahead(rear: [f64; 3], c: P2) -> bool {
    relative_angle(rear, c) < 30f64.to_radians()
}
fn is_behind(rear: [f64; 3], c: P2) -> bool {
    relative_angle(rear, c) > 150f64.to_radians()
}

/// Scores simulated proposals against an observation, centerline, on-route lane ids and drivable map.
pub fn score_proposals(
    proposals: &[Vec<StateArray>],
    obs: &Observation,
    centerline: &PdmPath,
    route_lane_ids: &[String],
    map: &DrivableMap,
) -> Vec<ProposalScore> {
    let on_route: Vec<bool> = map
        .polygons
        .iter()
        .map(|p| matches!(p.layer, MapLayer::Lane | MapLayer::LaneConnector) && route_lane_ids.contains(&p.token))
        .collect();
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
    let n = states.len();
    let coords: Vec<[P2; 5]> = states.iter().map(ego_coords).collect();
    let polys: Vec<[P2; 4]> = coords.iter().map(|c| [c[0], c[1], c[2], c[3]]).collect();

    // _calculate_ego_area
    let mut flags = EgoAreaFlags {
        multiple_lanes: vec![false; n],
        non_drivable_area: vec![false; n],
        oncoming_traffic: vec![false; n],
    };
    let mut cand = Vec::new();
    let np = map.polygons.len();
    let mut lane_count = vec![0u8; np];
    for (k, c) in coords.iter().enumerate() {
        let mut touched: Vec<u32> = Vec::new();
        let mut corner_drivable = [false; 4];
        for (pi, &pt) in c[..4].iter().enumerate() {
            map.candidates(pt, &mut cand);
            for &i in &cand {
                let i = i as usize;
                let layer = map.polygons[i].layer;
                let lane = matches!(layer, MapLayer::Lane | MapLayer::LaneConnector);
                let drivable = matches!(layer, MapLayer::Roadblock | MapLayer::Intersection | MapLayer::CarparkArea);
                if !(lane || drivable) || !map.contains(i, pt) {
                    continue;
                }
                if lane {
                    if lane_count[i] == 0 {
                        touched.push(i as u32);
                    }
                    lane_count[i] += 1;
                }
                if drivable {
                    corner_drivable[pi] = true;
                }
            }
        }
        let all_four = touched.iter().any(|&i| lane_count[i as usize] == 4);
        flags.multiple_lanes[k] = touched.len() > 1 && !all_four;
        for &i in &touched {
            lane_count[i as usize] = 0;
        }
        flags.non_drivable_area[k] = !corner_drivable.iter().all(|&b| b);
        map.candidates(c[4], &mut cand);
        flags.oncoming_traffic[k] = !cand.iter().any(|&i| on_route[i as usize] && map.contains(i as usize, c[4]));
    }

    // _calculate_no_at_fault_collision
    let mut nc: f64 = 1.0;
    let mut first_collision = None;
    let mut ignored: Vec<usize> = obs.collided.clone();
    for k in 0..n {
        let ego_aabb = super::geometry::aabb(&polys[k]);
        for b in obs.frame(k) {
            if !super::geometry::aabb_overlap(&ego_aabb, &b.aabb) || ignored.contains(&b.obj) {
                continue;
            }
            if !polygons_intersect(&polys[k], &b.corners) {
                continue;
            }
            let obj = &obs.objects[b.obj];
            let s = &states[k];
            let rear = [s[si::X], s[si::Y], s[si::HEADING]];
            let ego_stopped = s[si::VX].hypot(s[si::VY]) <= COLLISION_STOPPED_SPEED;
            // get_collision_type
            let (front_or_stopped, lateral) = if ego_stopped {
                (false, false)
            } else if obj.is_stopped() {
                (true, false)
            } else if is_behind(rear, b.centroid) {
                (false, false)
            } else if segment_intersects_polygon(coords[k][0], coords[k][3], &b.corners) {
                (true, false)
            } else {
                (false, true)
            };
            let in_multi_or_off = flags.multiple_lanes[k] || flags.non_drivable_area[k];
            if front_or_stopped || (in_multi_or_off && lateral) {
                let v = if obj.is_agent() { 0.0 } else { 0.5 };
                nc = nc.min(v);
                first_collision = Some(first_collision.map_or(k, |f: usize| f.min(k)));
            } else {
                ignored.push(b.obj);
            }
        }
    }

    // _calculate_drivable_area_compliance
    let dac = if flags.non_drivable_area.iter().any(|&b| b) { 0.0 } else { 1.0 };

    // _calculate_driving_direction_compliance
    let mut oncoming = vec![0.0; n];
    for k in 1..n {
        if flags.oncoming_traffic[k] {
            let d = [coords[k][4][0] - coords[k - 1][4][0], coords[k][4][1] - coords[k - 1][4][1]];
            oncoming[k] = (d[0] * d[0] + d[1] * d[1]).sqrt();
        }
    }
    let horizon = (1.0f64 / 0.1) as usize;
    let mut max_w: f64 = f64::NEG_INFINITY;
    for k in 0..n {
        let w: f64 = oncoming[k.saturating_sub(horizon)..=k].iter().sum();
        max_w = max_w.max(w);
    }
    let ddc = if max_w < 2.0 {
        1.0
    } else if max_w < 6.0 {
        0.5
    } else {
        0.0
    };

    // _calculate_progress
    let raw = if n > 0 { centerline.project(coords[n - 1][4]) - centerline.project(coords[0][4]) } else { 0.0 };
    let raw_progress = raw.max(0.0);

    // _calculate_ttc
    let mut ttc: f64 = 1.0;
    let mut first_ttc = None;
    let mut ttc_ignored: Vec<usize> = obs.collided.clone();
    for k in 0..n {
        let s = &states[k];
        let speed = s[si::VX].hypot(s[si::VY]);
        let dxy = [s[si::HEADING].cos() * speed, s[si::HEADING].sin() * speed];
        let rear = [s[si::X], s[si::Y], s[si::HEADING]];
        for j in [0usize, 3, 6, 9] {
            let dt = j as f64 * 0.1;
            let shifted: [P2; 4] =
                std::array::from_fn(|i| [polys[k][i][0] + dxy[0] * dt, polys[k][i][1] + dxy[1] * dt]);
            let sa = super::geometry::aabb(&shifted);
            for b in obs.frame(k + j) {
                if !super::geometry::aabb_overlap(&sa, &b.aabb) || !polygons_intersect(&shifted, &b.corners) {
                    continue;
                }
                if ttc_ignored.contains(&b.obj) || speed < TTC_STOPPED_SPEED {
                    continue;
                }
                let obj_heading_unused = obs.objects[b.obj].heading;
                let _ = obj_heading_unused;
                let in_multi_or_off = flags.multiple_lanes[k] || flags.non_drivable_area[k];
                let violation = is_ahead(rear, b.centroid)
                    || ((in_multi_or_off || map.is_in_layer([rear[0], rear[1]], MapLayer::Intersection))
                        && !is_behind(rear, b.centroid));
                if violation {
                    ttc = ttc.min(0.0);
                    first_ttc = Some(first_ttc.map_or(k, |f: usize| f.min(k)));
                } else {
                    ttc_ignored.push(b.obj);
                }
            }
        }
    }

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
