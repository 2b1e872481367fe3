//! Agent observations as the scorer sees them: boxes per 10 Hz step plus each object "as at its first
//! appearance" (`pdm_planner/observation/pdm_observation.py: PDMObservation`), built either from the
//! ground-truth 2 Hz keyframes (`metric_cache_processor.py: _interpolate_gt_observation`) or, inside
//! PDM-Closed, from a constant-velocity forecast of the t = 0 objects (`PDMObservation.update`,
//! `pdm_object_manager.py`).

pub mod occupancy;
pub mod traffic_lights;

use super::geometry::{Aabb, P2, aabb, polygons_intersect};
use super::util::{normalize_angle, unwrap};
use super::{HALF_LENGTH, HALF_WIDTH, REAR_AXLE_TO_CENTER, box_corners};
use crate::scene::context::{Agent, AgentType, EgoState};

/// One object's box at one step.
#[derive(Debug, Clone)]
pub struct ObjBox {
    /// Index into [`Observation::objects`].
    pub obj: usize,
    /// Corners FL, RL, RR, FR.
    pub corners: [P2; 4],
    /// Box centroid.
    pub centroid: P2,
    /// Bounding box of the corners.
    pub aabb: Aabb,
}

impl ObjBox {
    fn new(obj: usize, corners: [P2; 4], centroid: P2) -> Self {
        Self { obj, corners, centroid, aabb: aabb(&corners) }
    }
}

/// An object as at its first appearance (`PDMObservation.unique_objects[token]`).
#[derive(Debug, Clone)]
pub struct UniqueObject {
    /// Track token.
    pub token: String,
    /// Type.
    pub agent_type: AgentType,
    /// Heading at first appearance (rad).
    pub heading: f64,
    /// Speed |v| at first appearance (m/s); 0 for static objects.
    pub speed: f64,
}

impl UniqueObject {
    /// `is_track_stopped`: static objects always, agents when |v| ≤ 0.05 m/s.
    pub fn is_stopped(&self) -> bool {
        self.agent_type.is_static() || self.speed <= 0.05
    }
    /// VEHICLE, PEDESTRIAN or BICYCLE (nuPlan's `AGENT_TYPES`).
    pub fn is_agent(&self) -> bool {
        !self.agent_type.is_static()
    }
}

/// Occupancy over time.
#[derive(Debug, Clone, Default)]
pub struct Observation {
    /// Stored frames.
    pub frames: Vec<Vec<ObjBox>>,
    /// 10 Hz step k reads frame `k / sample_res` (1 for ground truth, 2 for PDM-Closed's forecast).
    pub sample_res: usize,
    /// Objects by index.
    pub objects: Vec<UniqueObject>,
    /// Objects overlapping the ego at t = 0 (only PDM-Closed's observation fills this), ignored by NC/TTC.
    pub collided: Vec<usize>,
}

impl Observation {
    /// The boxes at 10 Hz step `k` (the last frame when `k` is beyond the horizon).
    pub fn frame(&self, k: usize) -> &[ObjBox] {
        if self.frames.is_empty() {
            return &[];
        }
        let i = (k / self.sample_res.max(1)).min(self.frames.len() - 1);
        &self.frames[i]
    }

    /// The ground-truth observation of NAVSIM v1: all 11 keyframes (5 s) at 51 steps of 10 Hz.
    pub fn from_ground_truth(agents: &[Agent]) -> Self {
        Self::from_keyframes(agents, 11, 51)
    }

    /// The ground-truth observation of NAVSIM v2: the keyframes up to the 4 s horizon (9) at 41 steps.
    pub fn from_ground_truth_v2(agents: &[Agent]) -> Self {
        Self::from_keyframes(agents, 9, 41)
    }

    /// NAVSIM v2's log-replay policy: objects whose box meets the ego's at t = 0 leave every frame.
    pub fn without_overlapping_ego(mut self, ego: &EgoState) -> Self {
        let center = [ego.x + REAR_AXLE_TO_CENTER * ego.heading.cos(), ego.y + REAR_AXLE_TO_CENTER * ego.heading.sin()];
        let ego_poly = box_corners(center, ego.heading, HALF_LENGTH, HALF_WIDTH);
        let ego_bb = aabb(&ego_poly);
        let removed: Vec<usize> = self
            .frames
            .first()
            .map(|f| {
                f.iter()
                    .filter(|b| {
                        super::geometry::aabb_overlap(&ego_bb, &b.aabb) && polygons_intersect(&ego_poly, &b.corners)
                    })
                    .map(|b| b.obj)
                    .collect()
            })
            .unwrap_or_default();
        if !removed.is_empty() {
            for f in &mut self.frames {
                f.retain(|b| !removed.contains(&b.obj));
            }
        }
        self
    }

    /// The ground-truth observation: the first `keyframes` 2 Hz keyframes interpolated linearly to `steps`
    /// steps at 10 Hz (heading unwrapped first), only inside each object's observed span; an object seen
    /// once is repeated as is.
    fn from_keyframes(agents: &[Agent], keyframes: usize, steps: usize) -> Self {
        let mut frames: Vec<Vec<ObjBox>> = (0..steps).map(|_| Vec::with_capacity(agents.len())).collect();
        let mut objects = Vec::new();
        for agent in agents {
            let dynamic = !agent.agent_type.is_static();
            let mut ts = Vec::new();
            let mut cols: [Vec<f64>; 5] = Default::default();
            for (m, kf) in agent.keyframes.iter().enumerate().take(keyframes) {
                if let Some(k) = kf {
                    ts.push(m as f64 * 0.5);
                    let (vx, vy) = if dynamic { (k.vx, k.vy) } else { (0.0, 0.0) };
                    for (c, v) in cols.iter_mut().zip([k.x, k.y, k.heading, vx, vy]) {
                        c.push(v);
                    }
                }
            }
            if ts.is_empty() {
                continue;
            }
            cols[2] = unwrap(&cols[2]);
            let (start, end) = (ts[0], ts[ts.len() - 1]);
            let idx = objects.len();
            let mut first: Option<UniqueObject> = None;
            // corner offsets depend only on the heading: reuse them while it does not change
            let mut cached: Option<(f64, [P2; 4])> = None;
            let mut last_heading: Option<(f64, f64)> = None;
            for (k, frame) in frames.iter_mut().enumerate() {
                let t = k as f64 * 0.1;
                let state = if start == end {
                    // the initial detection, unchanged
                    Some([cols[0][0], cols[1][0], cols[2][0], cols[3][0], cols[4][0]])
                } else if start <= t && t <= end {
                    // scipy interp1d: searchsorted(left), clipped to [1, n-1]; one search for all columns
                    let n = ts.len();
                    let i = ts.partition_point(|&v| v < t).clamp(1, n - 1);
                    let (lo, hi) = (i - 1, i);
                    let mut s = [0.0; 5];
                    for (o, c) in s.iter_mut().zip(&cols) {
                        let slope = (c[hi] - c[lo]) / (ts[hi] - ts[lo]);
                        *o = slope * (t - ts[lo]) + c[lo];
                    }
                    // normalize_angle(h); the same input gives the same output, so reuse it while h repeats
                    s[2] = match last_heading {
                        Some((raw, norm)) if raw.to_bits() == s[2].to_bits() => norm,
                        _ => {
                            let norm = normalize_angle(s[2]);
                            last_heading = Some((s[2], norm));
                            norm
                        }
                    };
                    Some(s)
                } else {
                    None
                };
                if let Some(s) = state {
                    if first.is_none() {
                        first = Some(UniqueObject {
                            token: agent.token.clone(),
                            agent_type: agent.agent_type,
                            heading: s[2],
                            speed: if dynamic { s[3].hypot(s[4]) } else { 0.0 },
                        });
                    }
                    let offsets = match cached {
                        Some((h, o)) if h.to_bits() == s[2].to_bits() => o,
                        _ => {
                            let o = box_corners([0.0, 0.0], s[2], agent.length / 2.0, agent.width / 2.0);
                            cached = Some((s[2], o));
                            o
                        }
                    };
                    let corners = offsets.map(|o| [s[0] + o[0], s[1] + o[1]]);
                    frame.push(ObjBox::new(idx, corners, [s[0], s[1]]));
                }
            }
            if let Some(f) = first {
                objects.push(f);
            }
        }
        Self { frames, sample_res: 1, objects, collided: Vec::new() }
    }

    /// PDM-Closed's observation: the t = 0 objects within 100 m of the ego centre (nearest 50 vehicles,
    /// 25 pedestrians, 10 bicycles, 50 static objects), forecast at constant velocity along their heading
    /// (flipped when driving backwards), sampled every 0.2 s for 26 frames; objects overlapping the ego at
    /// t = 0 become `collided`.
    pub fn forecast(agents: &[Agent], ego: &EgoState, map_radius: f64) -> Self {
        let center = [ego.x + REAR_AXLE_TO_CENTER * ego.heading.cos(), ego.y + REAR_AXLE_TO_CENTER * ego.heading.sin()];
        struct Item {
            corners: [P2; 4],
            c: P2,
            dxy: P2,
            dist: f64,
            obj: UniqueObject,
        }
        let mut statics: Vec<Item> = Vec::new();
        let mut dynamics: [Vec<Item>; 3] = Default::default();
        for agent in agents {
            let Some(Some(k)) = agent.keyframes.first() else { continue };
            let dist = (center[0] - k.x).hypot(center[1] - k.y);
            if dist > map_radius {
                continue;
            }
            let corners = box_corners([k.x, k.y], k.heading, agent.length / 2.0, agent.width / 2.0);
            let dynamic = !agent.agent_type.is_static();
            let speed = if dynamic { k.vx.hypot(k.vy) } else { 0.0 };
            let obj =
                UniqueObject { token: agent.token.clone(), agent_type: agent.agent_type, heading: k.heading, speed };
            if dynamic {
                let vel_angle = k.vy.atan2(k.vx);
                let forward = normalize_angle(k.heading - vel_angle).abs() < std::f64::consts::PI / 2.0;
                let th = if forward { k.heading } else { normalize_angle(k.heading + std::f64::consts::PI) };
                let dxy = [th.cos() * speed, th.sin() * speed];
                let slot = match agent.agent_type {
                    AgentType::Vehicle => 0,
                    AgentType::Pedestrian => 1,
                    _ => 2,
                };
                dynamics[slot].push(Item { corners, c: [k.x, k.y], dxy, dist, obj });
            } else {
                statics.push(Item { corners, c: [k.x, k.y], dxy: [0.0, 0.0], dist, obj });
            }
        }
        let by_dist = |a: &Item, b: &Item| a.dist.partial_cmp(&b.dist).unwrap_or(std::cmp::Ordering::Equal);
        statics.sort_by(by_dist);
        statics.truncate(50);
        let mut items: Vec<Item> = statics;
        for (slot, max) in [(0usize, 50usize), (1, 25), (2, 10)] {
            let mut v = std::mem::take(&mut dynamics[slot]);
            v.sort_by(by_dist);
            v.truncate(max);
            items.extend(v);
        }
        let mut frames = Vec::with_capacity(26);
        for sample in (0..=50).step_by(2) {
            let dt = sample as f64 * 0.1;
            let frame: Vec<ObjBox> = items
                .iter()
                .enumerate()
                .map(|(i, it)| {
                    let mut cs = it.corners;
                    for c in &mut cs {
                        c[0] += dt * it.dxy[0];
                        c[1] += dt * it.dxy[1];
                    }
                    ObjBox::new(i, cs, [it.c[0] + dt * it.dxy[0], it.c[1] + dt * it.dxy[1]])
                })
                .collect();
            frames.push(frame);
        }
        let ego_poly = box_corners(center, ego.heading, HALF_LENGTH, HALF_WIDTH);
        let collided: Vec<usize> =
            frames[0].iter().filter(|b| polygons_intersect(&ego_poly, &b.corners)).map(|b| b.obj).collect();
        let objects = items.into_iter().map(|it| it.obj).collect();
        Self { frames, sample_res: 2, objects, collided }
    }
}
