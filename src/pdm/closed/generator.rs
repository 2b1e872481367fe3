//! Proposal generation (`proposal/pdm_generator.py: PDMGenerator`, `proposal/batch_idm_policy.py`): IDM
//! unrolls along each lateral path with the leading agent searched in a driving corridor every 2 steps,
//! including NAVSIM's quirks (step-1 braking from the copied all-zero lead row, the path end as a stopped
//! obstacle, lead values leaking between the proposals of one path).

use crate::pdm::geometry::{
    Aabb, P2, aabb, aabb_overlap, point_polygon_distance, polygon_distance, polygons_intersect,
};
use crate::pdm::observation::Observation;
use crate::pdm::path::PdmPath;
use crate::pdm::util::normalize_angle;
use crate::pdm::{HALF_LENGTH, HALF_WIDTH, REAR_AXLE_TO_CENTER, WIDTH, box_corners};

/// IDM parameters (metric-cache configuration).
pub const MIN_GAP: f64 = 1.0;
/// Desired time headway (s).
pub const HEADWAY: f64 = 1.5;
/// Maximum acceleration (m/s²).
pub const ACCEL_MAX: f64 = 1.5;
/// Maximum deceleration (m/s²).
pub const DECEL_MAX: f64 = 3.0;
/// Speed-limit fractions of the five longitudinal policies.
pub const SPEED_FRACTIONS: [f64; 5] = [0.2, 0.4, 0.6, 0.8, 1.0];
/// Target speed when the lane has no limit (m/s).
pub const FALLBACK_TARGET: f64 = 15.0;
/// Final trajectory length (steps of 0.1 s).
pub const TRAJECTORY_STEPS: usize = 50;
/// Proposal length (steps of 0.1 s).
pub const PROPOSAL_STEPS: usize = 40;
const SAMPLE_INTERVAL: f64 = 0.1;

/// The buffered corridor: convex pieces (segment rectangles, square-capped at the ends) and round joins.
struct Corridor {
    rects: Vec<([P2; 4], Aabb)>,
    joins: Vec<P2>,
    radius: f64,
    bbox: Aabb,
}

impl Corridor {
    /// `LineString(points).buffer(r, cap_style=square)`.
    fn new(points: &[P2], r: f64) -> Self {
        let mut pts: Vec<P2> = Vec::with_capacity(points.len());
        for p in points {
            if pts.last() != Some(p) {
                pts.push(*p);
            }
        }
        let mut rects = Vec::new();
        let mut joins = Vec::new();
        if pts.len() == 1 {
            let p = pts[0];
            let sq = [[p[0] - r, p[1] - r], [p[0] + r, p[1] - r], [p[0] + r, p[1] + r], [p[0] - r, p[1] + r]];
            rects.push((sq, aabb(&sq)));
        }
        let n = pts.len();
        for i in 0..n.saturating_sub(1) {
            let (mut a, mut b) = (pts[i], pts[i + 1]);
            let d = [b[0] - a[0], b[1] - a[1]];
            let len = (d[0] * d[0] + d[1] * d[1]).sqrt();
            let u = [d[0] / len, d[1] / len];
            if i == 0 {
                a = [a[0] - u[0] * r, a[1] - u[1] * r];
            }
            if i + 2 == n {
                b = [b[0] + u[0] * r, b[1] + u[1] * r];
            }
            let nrm = [-u[1] * r, u[0] * r];
            let q = [
                [a[0] + nrm[0], a[1] + nrm[1]],
                [a[0] - nrm[0], a[1] - nrm[1]],
                [b[0] - nrm[0], b[1] - nrm[1]],
                [b[0] + nrm[0], b[1] + nrm[1]],
            ];
            rects.push((q, aabb(&q)));
            if i > 0 {
                joins.push(pts[i]);
            }
        }
        let mut bbox = [f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY];
        for (_, b) in &rects {
            bbox = [bbox[0].min(b[0]), bbox[1].min(b[1]), bbox[2].max(b[2]), bbox[3].max(b[3])];
        }
        Self { rects, joins, radius: r, bbox }
    }

    fn intersects(&self, poly: &[P2], pb: &Aabb) -> bool {
        if !aabb_overlap(&self.bbox, pb) {
            return false;
        }
        for (q, qb) in &self.rects {
            if aabb_overlap(qb, pb) && polygons_intersect(q, poly) {
                return true;
            }
        }
        let r = self.radius;
        for j in &self.joins {
            let jb = [j[0] - r, j[1] - r, j[0] + r, j[1] + r];
            if aabb_overlap(&jb, pb) && point_polygon_distance(*j, poly) <= r {
                return true;
            }
        }
        false
    }
}

/// The unrolled proposals and the state the final trajectory needs to continue.
pub struct Generator<'a> {
    paths: &'a [PdmPath],
    obs: &'a Observation,
    target_speeds: [f64; 5],
    /// Proposal poses per step (51 slots; 0..=40 filled by [`Generator::generate`]).
    pub states: Vec<Vec<[f64; 3]>>,
    /// IDM (progress, velocity) per step.
    pub idm: Vec<Vec<[f64; 2]>>,
    /// Leading agent (progress, velocity, rear length) per step.
    pub lead: Vec<Vec<[f64; 3]>>,
    corridors: Vec<Option<Corridor>>,
}

impl<'a> Generator<'a> {
    /// 15 proposals: lateral path `p / 5`, longitudinal policy `p % 5`.
    pub fn new(paths: &'a [PdmPath], obs: &'a Observation, speed_limit: Option<f64>) -> Self {
        let limit = speed_limit.unwrap_or(FALLBACK_TARGET);
        let target_speeds = SPEED_FRACTIONS.map(|f| f * limit);
        let n = paths.len() * 5;
        Self {
            paths,
            obs,
            target_speeds,
            states: vec![vec![[0.0; 3]; TRAJECTORY_STEPS + 1]; n],
            idm: vec![vec![[0.0; 2]; TRAJECTORY_STEPS + 1]; n],
            lead: vec![vec![[0.0; 3]; TRAJECTORY_STEPS + 1]; n],
            corridors: (0..paths.len()).map(|_| None).collect(),
        }
    }

    /// Target speeds of the five policies.
    pub fn target_speeds(&self) -> [f64; 5] {
        self.target_speeds
    }

    /// `generate_proposals`.
    pub fn generate(&mut self, ego_xy: P2, ego_vx: f64) {
        for lat in 0..self.paths.len() {
            let batch: Vec<usize> = (lat * 5..lat * 5 + 5).collect();
            let path = &self.paths[lat];
            let progress = path.project(ego_xy);
            let s0 = path.interpolate(progress);
            for &p in &batch {
                self.idm[p][0] = [progress, ego_vx];
                self.states[p][0] = s0;
            }
            for t in 1..=PROPOSAL_STEPS {
                self.step(&batch, t);
            }
        }
    }

    /// `generate_trajectory`: continues proposal `p` to 5 s.
    pub fn extend(&mut self, p: usize) {
        for t in PROPOSAL_STEPS + 1..=TRAJECTORY_STEPS {
            self.step(&[p], t);
        }
    }

    fn step(&mut self, batch: &[usize], t: usize) {
        self.update_leading_agents(batch, t);
        for &p in batch {
            self.idm[p][t] = self.propagate(self.idm[p][t - 1], self.lead[p][t], p % 5);
            self.states[p][t] = self.paths[p / 5].interpolate(self.idm[p][t][0]);
        }
    }

    /// `BatchIDMPolicy.propagate` for one proposal.
    fn propagate(&self, prev: [f64; 2], lead: [f64; 3], lon: usize) -> [f64; 2] {
        let (x, v) = (prev[0], prev[1]);
        let (x_lead, v_lead, l_r) = (lead[0], lead[1], lead[2]);
        let target = self.target_speeds[lon];
        let s_star = MIN_GAP + v * HEADWAY + (v * (v - v_lead)) / (2.0 * (ACCEL_MAX * DECEL_MAX).sqrt());
        let s_alpha = (x_lead - x - l_r).max(MIN_GAP);
        let ratio = s_star / s_alpha;
        let v_dot = ACCEL_MAX * (1.0 - (v / target).powf(10.0) - ratio * ratio);
        // np.clip (NaN stays NaN, as with f64::clamp)
        let v_dot = v_dot.clamp(-DECEL_MAX, ACCEL_MAX);
        [x + SAMPLE_INTERVAL * v, v + SAMPLE_INTERVAL * v_dot]
    }

    fn corridor(&mut self, lat: usize) -> &Corridor {
        if self.corridors[lat].is_none() {
            let start = self.idm[lat * 5][0][0];
            let max_target = self.target_speeds.iter().copied().fold(f64::NEG_INFINITY, f64::max).abs();
            let end = start + max_target * TRAJECTORY_STEPS as f64 * SAMPLE_INTERVAL;
            let pts = self.paths[lat].substring(start, end);
            self.corridors[lat] = Some(Corridor::new(&pts, WIDTH / 2.0));
        }
        self.corridors[lat].as_ref().expect("set above")
    }

    /// `_update_leading_agents`.
    fn update_leading_agents(&mut self, batch: &[usize], t: usize) {
        if !t.is_multiple_of(2) {
            for &p in batch {
                self.lead[p][t] = self.lead[p][t - 1];
            }
            return;
        }
        let lat = batch[0] / 5;
        let obs = self.obs;
        let frame = obs.frame(t);
        let corridor = self.corridor(lat);
        let hits: Vec<usize> = (0..frame.len())
            .filter(|&i| {
                !obs.collided.contains(&frame[i].obj) && corridor.intersects(&frame[i].corners, &frame[i].aabb)
            })
            .collect();
        let path = &self.paths[lat];
        let progress: Vec<(usize, f64)> = hits.iter().map(|&i| (i, path.project(frame[i].centroid))).collect();
        // one shared array for the whole batch, not reset between proposals (NAVSIM's leak)
        let mut shared = [0.0f64; 3];
        for &p in batch {
            let cur = self.idm[p][t - 1][0];
            let ahead: Vec<usize> = progress.iter().filter(|(_, pr)| *pr > cur).map(|(i, _)| *i).collect();
            if !ahead.is_empty() {
                let s = self.states[p][t - 1];
                let center = [s[0] + REAR_AXLE_TO_CENTER * s[2].cos(), s[1] + REAR_AXLE_TO_CENTER * s[2].sin()];
                let ego_poly = box_corners(center, s[2], HALF_LENGTH, HALF_WIDTH);
                let mut best = (0usize, f64::INFINITY);
                for &i in &ahead {
                    let d = polygon_distance(&ego_poly, &frame[i].corners);
                    if d < best.1 {
                        best = (i, d);
                    }
                }
                if best.1.is_infinite() {
                    best.1 = polygon_distance(&ego_poly, &frame[ahead[0]].corners);
                    best.0 = ahead[0];
                }
                shared[0] = cur + best.1;
                let o = &obs.objects[frame[best.0].obj];
                shared[1] = if o.is_agent() {
                    let rel = normalize_angle(o.heading - s[2]);
                    // transform(StateSE2(|v|, 0, 0), StateSE2(0, 0, rel).as_matrix()).x
                    rel.cos() * o.speed
                } else {
                    0.0
                };
            } else {
                shared[0] = self.paths[p / 5].length();
                shared[2] = HALF_LENGTH;
            }
            self.lead[p][t] = shared;
        }
    }
}
