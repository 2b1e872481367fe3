//! One function per metric of NAVSIM's `PDMScorer`, over one proposal's simulated states. The v1 PDMS
//! ([`super::score_proposals`]) and the v2 EPDMS ([`super::epdms::score_proposals`]) both build on them; where
//! the two versions differ, the difference is a parameter named after what it changes.

use super::super::geometry::{P2, aabb, aabb_overlap, point_segment_distance, polygons_intersect};
use super::super::observation::Observation;
use super::super::observation::occupancy::DrivableMap;
use super::super::observation::traffic_lights::RedLights;
use super::super::path::PdmPath;
use super::super::{StateArray, ego_coords, si};
use super::EgoAreaFlags;
use crate::scene::context::MapLayer;

const TTC_STOPPED_SPEED: f64 = 5e-3;
const COLLISION_STOPPED_SPEED: f64 = 5e-2;
/// DDC's window (1 s at 10 Hz, `int(1.0 / 0.1)`).
const DDC_HORIZON_STEPS: usize = 10;
/// LK's deviation limit (m).
const LANE_KEEPING_DEVIATION_M: f64 = 0.5;
/// LK's window: `ceil(2.0 s / 0.1 s)` steps in a row.
const LANE_KEEPING_STEPS: usize = 20;
/// TTC's look-ahead offsets (steps): `arange(0, 10, 3)`.
pub const TTC_OFFSETS: [usize; 4] = [0, 3, 6, 9];

/// One proposal's ego boxes: corners FL, RL, RR, FR and the centre per step.
pub struct EgoBoxes {
    /// `state_array_to_coords_array`: four corners and the centre.
    pub coords: Vec<[P2; 5]>,
    /// The four corners (the ego polygon).
    pub polys: Vec<[P2; 4]>,
}

impl EgoBoxes {
    /// The boxes of simulated states.
    pub fn new(states: &[StateArray]) -> Self {
        let coords: Vec<[P2; 5]> = states.iter().map(ego_coords).collect();
        let polys = coords.iter().map(|c| [c[0], c[1], c[2], c[3]]).collect();
        Self { coords, polys }
    }

    /// The box centre at step `k`.
    pub fn center(&self, k: usize) -> P2 {
        self.coords[k][4]
    }
}

/// Which map polygons are on-route lanes or lane connectors.
pub fn on_route_mask(map: &DrivableMap, route_lane_ids: &[String]) -> Vec<bool> {
    map.polygons
        .iter()
        .map(|p| matches!(p.layer, MapLayer::Lane | MapLayer::LaneConnector) && route_lane_ids.contains(&p.token))
        .collect()
}

/// `_calculate_ego_area`: per step, in multiple lanes, outside the drivable area, outside every on-route lane.
pub fn ego_areas(ego: &EgoBoxes, map: &DrivableMap, on_route: &[bool]) -> EgoAreaFlags {
    let n = ego.coords.len();
    let mut flags = EgoAreaFlags {
        multiple_lanes: vec![false; n],
        non_drivable_area: vec![false; n],
        oncoming_traffic: vec![false; n],
    };
    let mut cand = Vec::new();
    let mut lane_count = vec![0u8; map.polygons.len()];
    for (k, c) in ego.coords.iter().enumerate() {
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
    flags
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

/// `_calculate_no_at_fault_collision`: NC ∈ {0, 0.5, 1} and the first at-fault step.
pub fn no_at_fault_collisions(
    states: &[StateArray],
    ego: &EgoBoxes,
    flags: &EgoAreaFlags,
    obs: &Observation,
) -> (f64, Option<usize>) {
    let mut nc: f64 = 1.0;
    let mut first = None;
    let mut ignored: Vec<usize> = obs.collided.clone();
    for (k, s) in states.iter().enumerate() {
        let ego_aabb = aabb(&ego.polys[k]);
        for b in obs.frame(k) {
            if !aabb_overlap(&ego_aabb, &b.aabb) || ignored.contains(&b.obj) {
                continue;
            }
            if !polygons_intersect(&ego.polys[k], &b.corners) {
                continue;
            }
            let obj = &obs.objects[b.obj];
            let rear = [s[si::X], s[si::Y], s[si::HEADING]];
            let ego_stopped = s[si::VX].hypot(s[si::VY]) <= COLLISION_STOPPED_SPEED;
            // get_collision_type
            let (front_or_stopped, lateral) = if ego_stopped {
                (false, false)
            } else if obj.is_stopped() {
                (true, false)
            } else if is_behind(rear, b.centroid) {
                (false, false)
            } else if super::super::geometry::segment_intersects_polygon(ego.coords[k][0], ego.coords[k][3], &b.corners)
            {
                (true, false)
            } else {
                (false, true)
            };
            let in_multi_or_off = flags.multiple_lanes[k] || flags.non_drivable_area[k];
            if front_or_stopped || (in_multi_or_off && lateral) {
                nc = nc.min(if obj.is_agent() { 0.0 } else { 0.5 });
                first = Some(first.map_or(k, |f: usize| f.min(k)));
            } else {
                ignored.push(b.obj);
            }
        }
    }
    (nc, first)
}

/// `_calculate_drivable_area_compliance`: 0 when any corner leaves the drivable area at any step.
pub fn drivable_area_compliance(flags: &EgoAreaFlags) -> f64 {
    if flags.non_drivable_area.iter().any(|&b| b) { 0.0 } else { 1.0 }
}

/// `_calculate_driving_direction_compliance`: the largest centre travel over 11 consecutive steps spent
/// outside every on-route lane; < 2 m → 1, < 6 m → 0.5, else 0. NAVSIM v2 does not count steps whose centre
/// is in an intersection (`skip_intersections`); v1 counts them.
pub fn driving_direction_compliance(
    ego: &EgoBoxes,
    flags: &EgoAreaFlags,
    map: &DrivableMap,
    skip_intersections: bool,
) -> f64 {
    let n = ego.coords.len();
    let mut oncoming = vec![0.0; n];
    for (k, o) in oncoming.iter_mut().enumerate().skip(1) {
        let c = ego.center(k);
        if flags.oncoming_traffic[k] && !(skip_intersections && map.is_in_layer(c, MapLayer::Intersection)) {
            let p = ego.center(k - 1);
            let d = [c[0] - p[0], c[1] - p[1]];
            *o = (d[0] * d[0] + d[1] * d[1]).sqrt();
        }
    }
    let mut max_w: f64 = f64::NEG_INFINITY;
    for k in 0..n {
        let w: f64 = oncoming[k.saturating_sub(DDC_HORIZON_STEPS)..=k].iter().sum();
        max_w = max_w.max(w);
    }
    if max_w < 2.0 {
        1.0
    } else if max_w < 6.0 {
        0.5
    } else {
        0.0
    }
}

/// `_calculate_progress`: the centre's progress along the centerline from the first to the last step
/// (m, clipped at 0).
pub fn raw_progress(ego: &EgoBoxes, centerline: &PdmPath) -> f64 {
    let n = ego.coords.len();
    if n == 0 {
        return 0.0;
    }
    (centerline.project(ego.center(n - 1)) - centerline.project(ego.center(0))).max(0.0)
}

/// `_calculate_ttc`: 0 when the ego box, pushed ahead at its speed by 0, 0.3, 0.6 and 0.9 s, meets an object
/// (ahead, or not behind while in multiple lanes, off-road or in an intersection). `steps` is how many
/// steps are checked: all of them in v1 (whose observation reaches a second past the horizon), the first
/// `n − 9` in v2 (whose observation ends at the horizon).
pub fn time_to_collision(
    states: &[StateArray],
    ego: &EgoBoxes,
    flags: &EgoAreaFlags,
    obs: &Observation,
    map: &DrivableMap,
    steps: usize,
) -> (f64, Option<usize>) {
    let mut ttc: f64 = 1.0;
    let mut first = None;
    let mut ignored: Vec<usize> = obs.collided.clone();
    for (k, s) in states.iter().enumerate().take(steps) {
        let speed = s[si::VX].hypot(s[si::VY]);
        let dxy = [s[si::HEADING].cos() * speed, s[si::HEADING].sin() * speed];
        let rear = [s[si::X], s[si::Y], s[si::HEADING]];
        for j in TTC_OFFSETS {
            let dt = j as f64 * 0.1;
            let shifted: [P2; 4] =
                std::array::from_fn(|i| [ego.polys[k][i][0] + dxy[0] * dt, ego.polys[k][i][1] + dxy[1] * dt]);
            let sa = aabb(&shifted);
            for b in obs.frame(k + j) {
                if !aabb_overlap(&sa, &b.aabb) || !polygons_intersect(&shifted, &b.corners) {
                    continue;
                }
                if ignored.contains(&b.obj) || speed < TTC_STOPPED_SPEED {
                    continue;
                }
                let in_multi_or_off = flags.multiple_lanes[k] || flags.non_drivable_area[k];
                let violation = is_ahead(rear, b.centroid)
                    || ((in_multi_or_off || map.is_in_layer([rear[0], rear[1]], MapLayer::Intersection))
                        && !is_behind(rear, b.centroid));
                if violation {
                    ttc = 0.0;
                    first = Some(first.map_or(k, |f: usize| f.min(k)));
                } else {
                    ignored.push(b.obj);
                }
            }
        }
    }
    (ttc, first)
}

/// `_calculate_traffic_light_compliance` (v2): 0 when the ego box meets a red on-route lane connector at any
/// step (no exemption at t = 0).
pub fn traffic_light_compliance(ego: &EgoBoxes, red: &RedLights) -> f64 {
    for (k, poly) in ego.polys.iter().enumerate() {
        let bb = aabb(poly);
        if red.at_step(k).iter().any(|r| aabb_overlap(&bb, &r.aabb) && polygons_intersect(poly, &r.ring)) {
            return 0.0;
        }
    }
    1.0
}

/// `_calculate_lane_keeping` (v2): 0 once 20 counted steps in a row put the centre more than 0.5 m from the
/// centerline. Steps with the centre in an intersection are not counted and do not reset the run.
pub fn lane_keeping(ego: &EgoBoxes, centerline: &PdmPath, map: &DrivableMap) -> f64 {
    let mut run = 0usize;
    for k in 0..ego.coords.len() {
        let c = ego.center(k);
        if map.is_in_layer(c, MapLayer::Intersection) {
            continue;
        }
        if line_distance(c, centerline.points()) > LANE_KEEPING_DEVIATION_M {
            run += 1;
        } else {
            run = 0;
        }
        if run >= LANE_KEEPING_STEPS {
            return 0.0;
        }
    }
    1.0
}

/// shapely `Point.distance(LineString)`: the smallest distance to any segment (to the point itself for a
/// single vertex; infinite for none).
fn line_distance(p: P2, line: &[P2]) -> f64 {
    match line {
        [] => f64::INFINITY,
        [a] => point_segment_distance(p, *a, *a),
        _ => line.windows(2).map(|w| point_segment_distance(p, w[0], w[1])).fold(f64::INFINITY, f64::min),
    }
}
