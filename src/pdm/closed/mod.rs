//! PDM-Closed, run as NAVSIM's metric-cache processor runs it (`pdm_closed_planner.py`,
//! `abstract_pdm_closed_planner.py`, `metric_cache_processor.py`): route correction, starting lane,
//! Dijkstra centerline and drivable map from the lane graph (when the scene has one), 15 proposals
//! (centerline, −1 m, +1 m × IDM at 0.2…1.0 of the starting lane's speed limit), constant-velocity forecast
//! of the t = 0 agents, the same LQR/bicycle simulation and scorer, the first best proposal, extended to 5 s.
//!
//! Quirks kept on purpose (users compare with NAVSIM): every moving proposal brakes at −3 m/s² in the first
//! 0.1 s (the odd step copies the all-zero lead row 0); the path end is a stopped obstacle with rear length
//! half the ego length; lead values leak between the proposals of one path; state 0 of the trajectory is the
//! path point at the ego's projected progress, not the ego pose; only the starting lane's speed limit is used.

pub mod budget;
pub mod generator;
pub mod route;

use super::observation::Observation;
use super::observation::occupancy::DrivableMap;
use super::path::PdmPath;
use super::scoring::{ProposalScore, score_proposals};
use super::simulation::simulate;
use super::{HALF_LENGTH, HALF_WIDTH, PdmError, REAR_AXLE_TO_CENTER, StateArray, box_corners, ego_state_array};
use crate::scene::context::{Pose, ScoringScene};
use generator::{Generator, PROPOSAL_STEPS, SPEED_FRACTIONS, TRAJECTORY_STEPS};

/// NAVSIM's map radius (m).
pub const MAP_RADIUS: f64 = 100.0;
/// Lateral offsets of the proposal paths, after the centerline (m; negative is right).
pub const LATERAL_OFFSETS: [f64; 3] = [0.0, -1.0, 1.0];

/// Which proposal won.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ProposalChoice {
    /// 5·lateral index + longitudinal index.
    pub index: usize,
    /// 0, −1 or +1 m.
    pub lateral_offset_m: f64,
    /// Fraction of the speed limit (0.2 … 1.0).
    pub speed_fraction: f64,
}

/// PDM-Closed's output.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct PdmClosedPlan {
    /// 8 poses [x, y, heading] at 0.5 … 4 s in the frame of the initial rear axle.
    pub poses: Vec<Pose>,
    /// The winner.
    pub proposal: ProposalChoice,
    /// The stored 5 s trajectory: 51 rows [t, x, y, heading] (global rear axle), row 0 on the path.
    #[serde(skip)]
    pub trajectory: Vec<[f64; 4]>,
    /// Intermediate values.
    #[serde(skip)]
    pub debug: Option<Box<PdmClosedDebug>>,
}

/// Intermediate values of a PDM-Closed run.
#[derive(Debug, Clone, PartialEq)]
pub struct PdmClosedDebug {
    /// Route after correction.
    pub roadblock_ids_corrected: Vec<String>,
    /// On-route lane ids.
    pub route_lane_ids: Vec<String>,
    /// Starting lane id (lane-graph scenes).
    pub starting_lane_id: Option<String>,
    /// The speed limit used (None: fallback).
    pub speed_limit_mps: Option<f64>,
    /// Centerline.
    pub centerline: Vec<Pose>,
    /// Drivable map polygons (token, layer name).
    pub polygons: Vec<crate::scene::context::MapPolygon>,
    /// Target speeds.
    pub target_speeds_mps: [f64; 5],
    /// Proposal scores.
    pub proposal_scores: Vec<f64>,
    /// Per-proposal poses (41).
    pub proposal_states: Vec<Vec<[f64; 3]>>,
    /// Per-proposal IDM states.
    pub idm_states: Vec<Vec<[f64; 2]>>,
    /// Per-proposal leading agent rows.
    pub leading_agent: Vec<Vec<[f64; 3]>>,
    /// Per-proposal simulated states.
    pub simulated_states: Vec<Vec<StateArray>>,
    /// Per-proposal metrics.
    pub metrics: Vec<ProposalScore>,
}

/// Whether the scene lacks a centerline but has a lane graph and route roadblocks to derive one from.
pub fn needs_derivation(scene: &ScoringScene) -> bool {
    scene.route.centerline.len() < 2 && has_graph(scene)
}

fn has_graph(scene: &ScoringScene) -> bool {
    scene.lane_graph.as_ref().is_some_and(|g| !g.lanes.is_empty() && !g.roadblocks.is_empty())
        && !scene.route.roadblock_ids.is_empty()
}

struct MapSetup {
    corrected: Vec<String>,
    route_lane_ids: Vec<String>,
    starting_lane: Option<String>,
    speed_limit: Option<f64>,
    centerline: Vec<Pose>,
    polygons: Vec<crate::scene::context::MapPolygon>,
}

fn ego_center(scene: &ScoringScene) -> [f64; 2] {
    let e = &scene.ego;
    [e.x + REAR_AXLE_TO_CENTER * e.heading.cos(), e.y + REAR_AXLE_TO_CENTER * e.heading.sin()]
}

/// The map stage from the lane graph (as `compute_planner_trajectory` does it at iteration 0).
fn setup_from_graph(scene: &ScoringScene) -> Result<MapSetup, PdmError> {
    let graph = scene.lane_graph.as_ref().ok_or_else(|| PdmError::NoRoute("no lane graph".into()))?;
    let api = route::MapApi::new(graph);
    let e = &scene.ego;
    let pose = [e.x, e.y, e.heading];
    let (blocks0, _) = route::load_route(&api, &scene.route.roadblock_ids);
    let corrected = route::route_roadblock_correction(pose, &api, &blocks0);
    let (blocks, lanes) = route::load_route(&api, &corrected);
    let center = ego_center(scene);
    let polygons = route::drivable_polygons(&api, center, MAP_RADIUS);
    let footprint = box_corners(center, e.heading, HALF_LENGTH, HALF_WIDTH);
    let start = route::starting_lane(&api, &polygons, &lanes, pose, center, &footprint)
        .ok_or_else(|| PdmError::NoRoute("no on-route lane near the ego".into()))?;
    let start_idx = blocks.iter().position(|b| *b == start.roadblock_id).unwrap_or(0);
    let window_end = (start_idx + 30).min(blocks.len());
    let target = blocks.get(window_end.saturating_sub(1)).cloned().unwrap_or_default();
    let chain = route::dijkstra(&api, start, &lanes, &target);
    if budget::expired() {
        return Err(PdmError::NoRoute("the route search stopped at the request's deadline".into()));
    }
    let centerline: Vec<Pose> = chain.iter().flat_map(|l| l.baseline_path.iter().copied()).collect();
    if centerline.len() < 2 {
        return Err(PdmError::NoRoute("derived centerline has fewer than 2 points".into()));
    }
    Ok(MapSetup {
        corrected: blocks,
        route_lane_ids: lanes,
        starting_lane: Some(start.id.clone()),
        speed_limit: start.speed_limit_mps,
        centerline,
        polygons,
    })
}

/// The scene with centerline, route lane ids, speed limit and drivable polygons derived from its lane graph
/// as PDM-Closed derives them (what NAVSIM's metric cache then holds).
pub fn derive_map(scene: &ScoringScene) -> Result<ScoringScene, PdmError> {
    let m = setup_from_graph(scene)?;
    let mut out = scene.clone();
    out.route.centerline = m.centerline;
    out.route.route_lane_ids = m.route_lane_ids;
    out.route.speed_limit_mps = m.speed_limit;
    out.polygons = m.polygons;
    Ok(out)
}

/// `parallel_discrete_path`: every point shifted by `offset` along heading + π/2, heading kept.
fn parallel(path: &[Pose], offset: f64) -> Vec<Pose> {
    path.iter()
        .map(|s| {
            let th = s[2] + std::f64::consts::PI / 2.0;
            [s[0] + th.cos() * offset, s[1] + th.sin() * offset, s[2]]
        })
        .collect()
}

/// `convert_absolute_to_relative_se2_array` of one pose: `p` in the frame of `origin`.
pub fn to_ego_frame(origin: Pose, p: Pose) -> Pose {
    let theta = -origin[2];
    let (c, s) = (theta.cos(), theta.sin());
    let dx = p[0] - origin[0];
    let dy = p[1] - origin[1];
    [dx * c - dy * s, dx * s + dy * c, super::util::normalize_angle(p[2] - origin[2])]
}

/// Runs PDM-Closed on the scene. With a lane graph and route roadblocks the map stage is derived as NAVSIM
/// does; otherwise the scene's centerline, route lane ids, polygons and `route.speed_limit_mps` are used.
pub fn plan(scene: &ScoringScene) -> Result<PdmClosedPlan, PdmError> {
    let v = super::validate(scene, None);
    if !v.is_empty() {
        return Err(PdmError::Invalid(v));
    }
    let setup = if has_graph(scene) {
        setup_from_graph(scene)?
    } else {
        if scene.route.centerline.len() < 2 {
            return Err(PdmError::NoRoute("route.centerline needs at least 2 points".into()));
        }
        MapSetup {
            corrected: scene.route.roadblock_ids.clone(),
            route_lane_ids: scene.route.route_lane_ids.clone(),
            starting_lane: None,
            speed_limit: scene.route.speed_limit_mps,
            centerline: scene.route.centerline.clone(),
            polygons: scene.polygons.clone(),
        }
    };
    let e = &scene.ego;
    let paths: Vec<PdmPath> = LATERAL_OFFSETS
        .iter()
        .map(|&o| PdmPath::new(if o == 0.0 { setup.centerline.clone() } else { parallel(&setup.centerline, o) }))
        .collect();
    let obs = Observation::forecast(&scene.agents, e, MAP_RADIUS);
    let mut generator = Generator::new(&paths, &obs, setup.speed_limit);
    generator.generate([e.x, e.y], e.vx);

    let initial = ego_state_array(e);
    let sims: Vec<Vec<StateArray>> =
        generator.states.iter().map(|s| simulate(&s[..=PROPOSAL_STEPS], &initial)).collect();
    let map = DrivableMap::new(&setup.polygons);
    let scores = score_proposals(&sims, &obs, &paths[0], &setup.route_lane_ids, &map);
    // np.argmax: the first maximum
    let mut best = 0;
    for (i, s) in scores.iter().enumerate() {
        if s.score > scores[best].score {
            best = i;
        }
    }
    generator.extend(best);
    let traj: Vec<[f64; 4]> = (0..=TRAJECTORY_STEPS)
        .map(|k| {
            let s = generator.states[best][k];
            [k as f64 * 0.1, s[0], s[1], s[2]]
        })
        .collect();
    let origin = [e.x, e.y, e.heading];
    let poses: Vec<Pose> = (1..=8).map(|i| to_ego_frame(origin, generator.states[best][i * 5])).collect();
    let debug = PdmClosedDebug {
        roadblock_ids_corrected: setup.corrected,
        route_lane_ids: setup.route_lane_ids,
        starting_lane_id: setup.starting_lane,
        speed_limit_mps: setup.speed_limit,
        centerline: setup.centerline,
        polygons: setup.polygons,
        target_speeds_mps: generator.target_speeds(),
        proposal_scores: scores.iter().map(|s| s.score).collect(),
        proposal_states: generator.states.iter().map(|s| s[..=PROPOSAL_STEPS].to_vec()).collect(),
        idm_states: generator.idm.iter().map(|s| s[..=PROPOSAL_STEPS].to_vec()).collect(),
        leading_agent: generator.lead.iter().map(|s| s[..=PROPOSAL_STEPS].to_vec()).collect(),
        simulated_states: sims,
        metrics: scores,
    };
    Ok(PdmClosedPlan {
        poses,
        proposal: ProposalChoice {
            index: best,
            lateral_offset_m: LATERAL_OFFSETS[best / 5],
            speed_fraction: SPEED_FRACTIONS[best % 5],
        },
        trajectory: traj,
        debug: Some(Box::new(debug)),
    })
}
