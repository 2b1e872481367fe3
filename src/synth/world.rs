//! Procedural driving scenes, deterministic from a seed: straight roads and curves with lanes both ways,
//! four-way intersections with a left, straight or right route, vehicles following their lanes (and each
//! other), parked and stopped vehicles, pedestrians on walkways and crossing, cones, buildings, and street
//! furniture (lamp posts, hedges, barriers) along the roads.
//!
//! Geometry is laid out in the ego frame (rear axle at the origin, heading 0, x forward, y left) and then
//! moved to a random global pose, so the scoring part exercises the frame transforms as logged scenes do.
//! Traffic keeps to the right.

use std::f64::consts::{FRAC_PI_2, PI};

use super::{furniture, scene_rng};
use crate::pdm::principal_value as wrap;
use crate::scene::context::{
    AGENT_KEYFRAMES, Agent, AgentKeyframe, AgentType, EgoState, MapLayer, MapPolygon, Pose, Route, ScoringScene,
};
use crate::scene::sensors::DrivingCommand;

/// Lane width (m).
pub const LANE_WIDTH: f64 = 3.5;
/// Walkway width (m).
pub(super) const WALKWAY_WIDTH: f64 = 3.0;
/// Drivable shoulder beyond the outer lanes (part of the roadblock), m.
const SHOULDER: f64 = 1.0;

/// A box in the ego frame at t = 0 that the sensors see: an agent, a parked car, a building or street
/// furniture.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Solid {
    /// Centre (m, ego frame).
    pub x: f64,
    /// Centre (m, ego frame).
    pub y: f64,
    /// Heading (rad, ego frame).
    pub heading: f64,
    /// Length along the heading (m).
    pub length: f64,
    /// Width (m).
    pub width: f64,
    /// Height (m), from the ground.
    pub height: f64,
    /// Base colour.
    pub rgb: [u8; 3],
}

/// A line painted on the road (ego frame).
#[derive(Debug, Clone, PartialEq)]
pub struct Marking {
    /// The points of the line.
    pub points: Vec<[f64; 2]>,
    /// Yellow (the divider) or white.
    pub yellow: bool,
    /// Dashed (3 m on, 6 m off) or solid.
    pub dashed: bool,
}

/// A ground surface (ego frame).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Surface {
    /// Asphalt.
    Road,
    /// Pavement.
    Walkway,
}

/// A generated scene: its scoring part (global frame), what the sensors see (ego frame) and the command.
#[derive(Debug, Clone)]
pub struct World {
    /// Map, route, agents and ego, global frame.
    pub scene: ScoringScene,
    /// The driving command the route implies.
    pub command: DrivingCommand,
    /// Ground polygons in the ego frame, drawn in order.
    pub surfaces: Vec<(Surface, Vec<[f64; 2]>)>,
    /// Road markings in the ego frame.
    pub markings: Vec<Marking>,
    /// Boxes the sensors see at t = 0 (agents, buildings, street furniture), ego frame.
    pub solids: Vec<Solid>,
    /// The ego's speed (m/s) and acceleration (m/s², ego frame).
    pub ego_velocity: [f64; 2],
    /// The ego's acceleration in its own frame.
    pub ego_acceleration: [f64; 2],
    /// What kind of layout it is (for reports).
    pub layout: &'static str,
}

/// A path sampled every `STEP` metres: poses (x, y, heading) and arc lengths.
#[derive(Debug, Clone)]
struct Path {
    poses: Vec<Pose>,
    s0: f64,
}

const STEP: f64 = 0.5;

impl Path {
    /// From `s0` to `s1` along a curvature profile `kappa(s)`, with pose `at0` at s = 0.
    fn integrate(at0: Pose, s0: f64, s1: f64, kappa: impl Fn(f64) -> f64) -> Self {
        let n_back = ((-s0) / STEP).round().max(0.0) as usize;
        let n_fwd = (s1 / STEP).round().max(0.0) as usize;
        let mut fwd = vec![at0];
        for i in 0..n_fwd {
            let p = fwd[i];
            let s = i as f64 * STEP;
            let h = p[2] + kappa(s + STEP / 2.0) * STEP;
            let hm = (p[2] + h) / 2.0;
            fwd.push([p[0] + STEP * hm.cos(), p[1] + STEP * hm.sin(), h]);
        }
        let mut back = vec![];
        let mut p = at0;
        for i in 0..n_back {
            let s = -(i as f64) * STEP;
            let h = p[2] - kappa(s - STEP / 2.0) * STEP;
            let hm = (p[2] + h) / 2.0;
            p = [p[0] - STEP * hm.cos(), p[1] - STEP * hm.sin(), h];
            back.push(p);
        }
        back.reverse();
        back.extend(fwd);
        Self { poses: back, s0: -(n_back as f64) * STEP }
    }

    /// A straight path from `a` along heading `h` for `len` metres.
    fn straight(a: [f64; 2], h: f64, len: f64) -> Self {
        let n = (len / STEP).round() as usize;
        Self {
            poses: (0..=n).map(|i| [a[0] + i as f64 * STEP * h.cos(), a[1] + i as f64 * STEP * h.sin(), h]).collect(),
            s0: 0.0,
        }
    }

    fn len(&self) -> f64 {
        (self.poses.len().saturating_sub(1)) as f64 * STEP
    }

    /// The pose at arc length `s` (clamped), offset `d` to the left.
    fn at(&self, s: f64, d: f64) -> Pose {
        let f = ((s - self.s0) / STEP).clamp(0.0, (self.poses.len() - 1) as f64);
        let i = (f.floor() as usize).min(self.poses.len().saturating_sub(2));
        let t = f - i as f64;
        let (a, b) = (self.poses[i], self.poses[(i + 1).min(self.poses.len() - 1)]);
        let h = a[2] + t * wrap(b[2] - a[2]);
        let (x, y) = (a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]));
        [x - d * h.sin(), y + d * h.cos(), h]
    }

    /// The strip between offsets `d0 < d1` from `sa` to `sb` as a polygon (open ring).
    fn strip(&self, sa: f64, sb: f64, d0: f64, d1: f64) -> Vec<[f64; 2]> {
        let n = (((sb - sa) / 2.0).ceil() as usize).max(1);
        let ss: Vec<f64> = (0..=n).map(|k| sa + (sb - sa) * k as f64 / n as f64).collect();
        let mut ring: Vec<[f64; 2]> = ss.iter().map(|&s| self.at(s, d0)).map(|p| [p[0], p[1]]).collect();
        ring.extend(ss.iter().rev().map(|&s| self.at(s, d1)).map(|p| [p[0], p[1]]));
        ring
    }

    /// The line at offset `d` from `sa` to `sb`, every metre.
    fn line(&self, sa: f64, sb: f64, d: f64) -> Vec<[f64; 2]> {
        let n = ((sb - sa).ceil() as usize).max(1);
        (0..=n).map(|k| self.at(sa + (sb - sa) * k as f64 / n as f64, d)).map(|p| [p[0], p[1]]).collect()
    }

    fn end(&self) -> f64 {
        self.s0 + self.len()
    }
}

/// One road: a divider path with `fwd` lanes on its right (driving along the path) and `back` lanes on its
/// left (driving against it), from `sa` to `sb`.
struct Road {
    name: String,
    path: Path,
    fwd: usize,
    back: usize,
    sa: f64,
    sb: f64,
}

impl Road {
    /// Offset of lane `i` of a direction (0 = next to the divider): negative for `fwd`.
    fn lane_offset(&self, forward: bool, i: usize) -> f64 {
        let d = (i as f64 + 0.5) * LANE_WIDTH;
        if forward { -d } else { d }
    }

    fn right_edge(&self) -> f64 {
        -(self.fwd as f64) * LANE_WIDTH
    }

    fn left_edge(&self) -> f64 {
        self.back as f64 * LANE_WIDTH
    }
}

/// Map pieces collected while laying roads out (ego frame).
#[derive(Default)]
struct MapBuilder {
    polygons: Vec<MapPolygon>,
    surfaces: Vec<(Surface, Vec<[f64; 2]>)>,
    markings: Vec<Marking>,
    /// Lane tokens per (road, forward, lane), in segment order.
    lanes: Vec<(String, bool, usize, Vec<String>)>,
}

const SEGMENT: f64 = 10.0;

impl MapBuilder {
    /// Lanes, roadblocks, walkways and markings of a road between `sa` and `sb`.
    fn road(&mut self, r: &Road, walkways: bool) {
        let mut s = r.sa;
        let mut k = 0;
        let mut ids: Vec<(bool, usize, Vec<String>)> = Vec::new();
        for (forward, n) in [(true, r.fwd), (false, r.back)] {
            for i in 0..n {
                ids.push((forward, i, Vec::new()));
            }
        }
        while s < r.sb - 1e-9 {
            let e = (s + SEGMENT).min(r.sb);
            for (forward, n) in [(true, r.fwd), (false, r.back)] {
                if n == 0 {
                    continue;
                }
                let (d0, d1) = if forward { (r.right_edge() - SHOULDER, 0.0) } else { (0.0, r.left_edge() + SHOULDER) };
                let dir = if forward { "f" } else { "b" };
                self.polygons.push(MapPolygon {
                    token: format!("{}_{dir}_rb{k}", r.name),
                    layer: MapLayer::Roadblock,
                    exterior: r.path.strip(s, e, d0, d1),
                });
                for i in 0..n {
                    let c = r.lane_offset(forward, i);
                    let token = format!("{}_{dir}{i}_s{k}", r.name);
                    self.polygons.push(MapPolygon {
                        token: token.clone(),
                        layer: MapLayer::Lane,
                        exterior: r.path.strip(s, e, c - LANE_WIDTH / 2.0, c + LANE_WIDTH / 2.0),
                    });
                    if let Some(l) = ids.iter_mut().find(|l| l.0 == forward && l.1 == i) {
                        l.2.push(token);
                    }
                }
            }
            s = e;
            k += 1;
        }
        for (forward, i, tokens) in ids {
            self.lanes.push((r.name.clone(), forward, i, tokens));
        }
        let (outer_r, outer_l) = (r.right_edge() - SHOULDER, r.left_edge() + if r.back > 0 { SHOULDER } else { 0.0 });
        self.surfaces.push((Surface::Road, r.path.strip(r.sa, r.sb, outer_r, outer_l)));
        if walkways {
            for (d0, d1) in [(outer_r - WALKWAY_WIDTH, outer_r), (outer_l, outer_l + WALKWAY_WIDTH)] {
                let ring = r.path.strip(r.sa, r.sb, d0, d1);
                self.polygons.push(MapPolygon {
                    token: format!("{}_walk{}", r.name, self.polygons.len()),
                    layer: MapLayer::Walkway,
                    exterior: ring.clone(),
                });
                self.surfaces.push((Surface::Walkway, ring));
            }
        }
        // Markings: the divider (double yellow when both directions exist), dashes between lanes, solid edges.
        if r.fwd > 0 && r.back > 0 {
            for d in [-0.15, 0.15] {
                self.markings.push(Marking { points: r.path.line(r.sa, r.sb, d), yellow: true, dashed: false });
            }
        }
        for i in 1..r.fwd {
            self.markings.push(Marking {
                points: r.path.line(r.sa, r.sb, -(i as f64) * LANE_WIDTH),
                yellow: false,
                dashed: true,
            });
        }
        for i in 1..r.back {
            self.markings.push(Marking {
                points: r.path.line(r.sa, r.sb, i as f64 * LANE_WIDTH),
                yellow: false,
                dashed: true,
            });
        }
        for d in [r.right_edge() + 0.2, r.left_edge() - 0.2] {
            self.markings.push(Marking { points: r.path.line(r.sa, r.sb, d), yellow: false, dashed: false });
        }
    }

    fn lane_tokens(&self, road: &str, forward: bool, i: usize) -> Vec<String> {
        self.lanes.iter().find(|l| l.0 == road && l.1 == forward && l.2 == i).map(|l| l.3.clone()).unwrap_or_default()
    }
}

/// A vehicle or pedestrian moving along a path at offset `d`, from arc length `s` with speed `v`.
struct Mover {
    path_idx: usize,
    d: f64,
    s: f64,
    v: f64,
    /// +1 along the path, −1 against it.
    dir: f64,
    kind: AgentType,
    size: [f64; 3],
    rgb: [u8; 3],
}

const VEHICLE_COLOURS: [[u8; 3]; 8] = [
    [200, 30, 30],
    [30, 60, 160],
    [230, 230, 230],
    [25, 25, 25],
    [120, 120, 125],
    [200, 170, 40],
    [40, 120, 60],
    [150, 80, 30],
];

/// Where the gap to the lead vehicle is measured from, ahead of the ego's rear axle (m): NAVSIM's front
/// bumper.
const EGO_FRONT: f64 = crate::pdm::FRONT_LENGTH;

/// IDM's acceleration with PDM-Closed's constants ([`crate::pdm::closed::generator`]: 1.5 m/s² up, 3 m/s²
/// braking, 1.5 s headway, 1 m minimum gap) at speed `v` toward `desired`, behind a vehicle `gap` metres
/// ahead at speed `v_lead`; clipped to [−3, 1.5].
pub(super) fn idm_acceleration(v: f64, desired: f64, lead: Option<(f64, f64)>) -> f64 {
    use crate::pdm::closed::generator::{ACCEL_MAX, DECEL_MAX, HEADWAY, MIN_GAP};
    let free = 1.0 - (v / desired.max(0.1)).powi(4);
    let interaction = lead.map_or(0.0, |(gap, v_lead)| {
        let wanted = (MIN_GAP + v * HEADWAY + v * (v - v_lead) / (2.0 * (ACCEL_MAX * DECEL_MAX).sqrt())).max(0.0);
        (wanted / gap.max(0.5)).powi(2)
    });
    (ACCEL_MAX * (free - interaction)).clamp(-DECEL_MAX, ACCEL_MAX)
}

/// A generated scene from `seed`.
pub fn generate(seed: u64) -> World {
    let mut rng = scene_rng(seed);
    let limit = *rng.pick(&[8.9, 11.2, 13.4, 15.6, 17.9]);
    let fwd = 1 + rng.below(3);
    let back = rng.below(3);
    let ego_lane = rng.below(fwd);
    let layout_roll = rng.uniform();
    let mut paths: Vec<Path> = Vec::new();
    // The stretch of the main road a junction takes (no parked cars, cones or buildings there).
    let mut junction: Option<(f64, f64)> = None;
    let mut mb = MapBuilder::default();
    // The divider of the ego's road passes (0, c) with heading 0, so that the ego's lane centre is the origin.
    let c = (ego_lane as f64 + 0.5) * LANE_WIDTH;
    let (layout, route_path, route_lanes, command, walkways);
    // The crossing road at a junction: its path, its drivable edges (offsets) and its arms' ends (s).
    let mut crossing: Option<(Path, [f64; 2], [f64; 2])> = None;
    let mut curve_speed: Option<f64> = None;
    if layout_roll < 0.45 {
        // A straight road or a curve of radius 25..400 m starting 0..40 m ahead (or already under way).
        let curved = rng.uniform() < 0.65;
        let radius = 40.0 + 360.0 * rng.uniform().powi(2);
        let sign = if rng.uniform() < 0.5 { 1.0 } else { -1.0 };
        let start = if rng.uniform() < 0.3 { -30.0 } else { 40.0 * rng.uniform() };
        let length = if curved { (PI / 2.0 * radius).min(90.0) * (0.6 + 0.4 * rng.uniform()) } else { 0.0 };
        let kappa = move |s: f64| if curved && s >= start && s < start + length { sign / radius } else { 0.0 };
        let p = Path::integrate([0.0, c, 0.0], -40.0, 130.0, kappa);
        let road = Road { name: "main".into(), fwd, back, sa: p.s0, sb: p.end(), path: p.clone() };
        walkways = rng.uniform() < 0.8;
        mb.road(&road, walkways);
        paths.push(p);
        let ego_d = road.lane_offset(true, ego_lane);
        route_path = Path {
            poses: (0..paths[0].poses.len()).map(|i| paths[0].at(paths[0].s0 + i as f64 * STEP, ego_d)).collect(),
            s0: paths[0].s0,
        };
        route_lanes = mb.lane_tokens("main", true, ego_lane);
        layout = if curved { "curve" } else { "straight" };
        command = command_of(&route_path);
        if curved {
            // No faster than a comfortable 2.5 m/s² of lateral acceleration in the curve.
            curve_speed = Some((2.5 * radius).sqrt());
        }
    } else {
        // A four-way intersection whose near edge lies 8..45 m ahead; the route turns left, right or goes on.
        let cross_fwd = 1 + rng.below(2);
        let cross_back = 1 + rng.below(2);
        let half_x = cross_fwd.max(cross_back) as f64 * LANE_WIDTH;
        let near = 8.0 + 37.0 * rng.uniform();
        let xc = near + half_x;
        junction = Some((near - WALKWAY_WIDTH - 3.0, xc + half_x + WALKWAY_WIDTH + 3.0));
        let main = Path::straight([-40.0, c], 0.0, 200.0);
        let main = Path { s0: -40.0, ..main };
        let y_lo = c - fwd as f64 * LANE_WIDTH;
        let y_hi = c + back as f64 * LANE_WIDTH;
        // The crossing road runs along +y with its divider at x = xc: its forward lanes (going +y) at x > xc.
        let cross = Path::straight([xc, -100.0], FRAC_PI_2, 200.0);
        let cross = Path { s0: -100.0, ..cross };
        let walk = rng.uniform() < 0.8;
        walkways = walk;
        let r_near = Road { name: "main".into(), fwd, back, sa: -40.0, sb: xc - half_x, path: main.clone() };
        let r_far = Road { name: "main_far".into(), fwd, back, sa: xc + half_x, sb: 160.0, path: main.clone() };
        // Along `cross` the arc length is y + 0 (s = y), so the crossing arms end at the main road's edges.
        let c_lo = Road {
            name: "cross_s".into(),
            fwd: cross_fwd,
            back: cross_back,
            sa: -100.0,
            sb: y_lo,
            path: cross.clone(),
        };
        let c_hi =
            Road { name: "cross_n".into(), fwd: cross_fwd, back: cross_back, sa: y_hi, sb: 100.0, path: cross.clone() };
        for r in [&r_near, &r_far, &c_lo, &c_hi] {
            mb.road(r, walk);
        }
        let square = vec![[xc - half_x, y_lo], [xc + half_x, y_lo], [xc + half_x, y_hi], [xc - half_x, y_hi]];
        mb.polygons.push(MapPolygon {
            token: "junction".into(),
            layer: MapLayer::Intersection,
            exterior: square.clone(),
        });
        mb.surfaces.push((Surface::Road, square));
        paths.push(main.clone());
        paths.push(cross.clone());
        let arm = if walk { WALKWAY_WIDTH + 1.0 } else { 1.0 };
        crossing = Some((
            cross.clone(),
            [c_lo.right_edge() - SHOULDER, c_lo.left_edge() + SHOULDER],
            [y_lo - SHOULDER - arm, y_hi + if back > 0 { SHOULDER } else { 0.0 } + arm],
        ));
        let entry = [xc - half_x, 0.0];
        let turn = rng.below(3); // 0 left, 1 straight, 2 right
        let mut poses: Vec<Pose> =
            (0..=(((entry[0] + 40.0) / STEP) as usize)).map(|i| [-40.0 + i as f64 * STEP, 0.0, 0.0]).collect();
        let mut lanes = mb.lane_tokens("main", true, ego_lane);
        let (exit, exit_h, after): ([f64; 2], f64, Vec<Pose>);
        match turn {
            1 => {
                exit = [xc + half_x, 0.0];
                exit_h = 0.0;
                after =
                    (0..=((160.0 - exit[0]) / STEP) as usize).map(|i| [exit[0] + i as f64 * STEP, 0.0, 0.0]).collect();
                lanes.extend(mb.lane_tokens("main_far", true, ego_lane));
            }
            0 => {
                // Left: onto the crossing road going +y, in its lane next to the divider.
                let x = xc + LANE_WIDTH / 2.0;
                exit = [x, y_hi];
                exit_h = FRAC_PI_2;
                after =
                    (0..=((100.0 - y_hi) / STEP) as usize).map(|i| [x, y_hi + i as f64 * STEP, FRAC_PI_2]).collect();
                lanes.extend(mb.lane_tokens("cross_n", true, 0));
            }
            _ => {
                // Right: onto the crossing road going −y, in its rightmost lane.
                let x = xc - (cross_back as f64 - 0.5) * LANE_WIDTH;
                exit = [x, y_lo];
                exit_h = -FRAC_PI_2;
                after =
                    (0..=((y_lo + 100.0) / STEP) as usize).map(|i| [x, y_lo - i as f64 * STEP, -FRAC_PI_2]).collect();
                lanes.extend(mb.lane_tokens("cross_s", false, cross_back - 1));
            }
        }
        let conn = hermite(entry, 0.0, exit, exit_h);
        mb.polygons.push(MapPolygon {
            token: "connector".into(),
            layer: MapLayer::LaneConnector,
            exterior: tube(&conn, LANE_WIDTH / 2.0),
        });
        lanes.push("connector".into());
        poses.extend(conn.iter().skip(1));
        poses.extend(after.iter().skip(1));
        route_path = Path { poses, s0: -40.0 };
        route_lanes = lanes;
        layout = ["intersection-left", "intersection-straight", "intersection-right"][turn];
        command = [DrivingCommand::Left, DrivingCommand::Straight, DrivingCommand::Right][turn];
    }

    // The ego: standstill in one scene in ten, otherwise up to the limit.
    let v_ego = if rng.uniform() < 0.1 {
        0.0
    } else {
        (limit * (0.3 + 0.8 * rng.uniform())).min(curve_speed.unwrap_or(f64::INFINITY))
    };
    let kappa0 = wrap(route_path.at(1.0, 0.0)[2] - route_path.at(-1.0, 0.0)[2]) / 2.0;
    let ego_velocity = [v_ego, 0.0];
    let accel_noise = 0.3 * (rng.uniform() - 0.5);

    // Traffic on the main road's lanes (both directions) and, at junctions, on the crossing road.
    let mut movers: Vec<Mover> = Vec::new();
    for (pi, path) in paths.iter().enumerate() {
        let (nf, nb) = if pi == 0 { (fwd, back) } else { (2, 2) };
        for (forward, n) in [(true, nf), (false, nb)] {
            for lane in 0..n {
                if pi == 1 && lane > 0 {
                    continue;
                }
                let d = if forward { -(lane as f64 + 0.5) * LANE_WIDTH } else { (lane as f64 + 0.5) * LANE_WIDTH };
                let mut s = path.s0 + 5.0 + 20.0 * rng.uniform();
                while s < path.end() - 10.0 {
                    let on_ego_lane = pi == 0 && forward && lane == ego_lane;
                    // Keep the ego's own spot free.
                    if !(on_ego_lane && (-12.0..8.0).contains(&s)) && rng.uniform() < 0.55 {
                        let truck = rng.uniform() < 0.12;
                        let size = if truck {
                            [9.0, 2.5, 3.2]
                        } else {
                            [4.4 + 0.8 * rng.uniform(), 1.85 + 0.2 * rng.uniform(), 1.5 + 0.3 * rng.uniform()]
                        };
                        let stopped = rng.uniform() < 0.2;
                        let v = if stopped { 0.0 } else { limit * (0.5 + 0.6 * rng.uniform()) };
                        movers.push(Mover {
                            path_idx: pi,
                            d,
                            s,
                            v,
                            dir: if forward { 1.0 } else { -1.0 },
                            kind: AgentType::Vehicle,
                            size,
                            rgb: *rng.pick(&VEHICLE_COLOURS),
                        });
                        s += size[0];
                    }
                    s += 8.0 + 30.0 * rng.uniform();
                }
            }
        }
    }
    // The ego's longitudinal acceleration is what a driver would be doing already: following IDM toward
    // the speed it may drive, braking for the vehicle ahead on its lane (its state at t = 0 says so, as a
    // real log's does), with a little noise.
    let ego_d = -(ego_lane as f64 + 0.5) * LANE_WIDTH;
    let lead = movers
        .iter()
        .filter(|m| m.path_idx == 0 && m.dir > 0.0 && m.kind == AgentType::Vehicle && (m.d - ego_d).abs() < 0.5)
        .map(|m| (m.s - m.size[0] / 2.0 - EGO_FRONT, m.v))
        .filter(|&(gap, _)| gap > -1.0)
        .min_by(|a, b| a.0.total_cmp(&b.0));
    let desired = curve_speed.map_or(limit, |c| c.min(limit));
    let ego_acceleration = [idm_acceleration(v_ego, desired, lead) + accel_noise, v_ego * v_ego * kappa0];

    // Pedestrians on the main road's walkways and a few crossing ahead.
    let main = &paths[0];
    let edge_r = -(fwd as f64) * LANE_WIDTH;
    let edge_l = back as f64 * LANE_WIDTH;
    let (outer_r, outer_l) = (edge_r - SHOULDER, edge_l + if back > 0 { SHOULDER } else { 0.0 });
    for _ in 0..rng.below(6) {
        let right = rng.uniform() < 0.5;
        let d = if right { outer_r - 1.5 } else { outer_l + 1.5 };
        movers.push(Mover {
            path_idx: 0,
            d,
            s: -20.0 + 80.0 * rng.uniform(),
            v: 1.0 + 0.6 * rng.uniform(),
            dir: if rng.uniform() < 0.5 { 1.0 } else { -1.0 },
            kind: AgentType::Pedestrian,
            size: [0.6, 0.6, 1.7],
            rgb: *rng.pick(&[[60, 60, 90], [120, 40, 40], [40, 40, 40], [200, 180, 150]]),
        });
    }
    let free = |s: f64, len: f64| junction.is_none_or(|(a, b)| s + len < a || s > b);
    let mut extra: Vec<Agent> = Vec::new();
    let mut solids_extra: Vec<Solid> = Vec::new();
    if rng.uniform() < 0.25 {
        // Someone crossing 12..40 m ahead, from the right or the left.
        let s = 12.0 + 28.0 * rng.uniform();
        let from_right = rng.uniform() < 0.5;
        let d0 = if from_right { outer_r - 1.0 } else { outer_l + 1.0 } + (rng.uniform() - 0.5) * 4.0;
        let v = 1.1 + 0.5 * rng.uniform();
        let dir = if from_right { 1.0 } else { -1.0 };
        let kfs: Vec<Option<AgentKeyframe>> = (0..AGENT_KEYFRAMES)
            .map(|k| {
                let t = k as f64 * 0.5;
                let p = main.at(s, d0 + dir * v * t);
                let h = p[2] + dir * FRAC_PI_2;
                Some(AgentKeyframe { x: p[0], y: p[1], heading: h, vx: v * h.cos(), vy: v * h.sin() })
            })
            .collect();
        extra.push(Agent {
            token: "crossing".into(),
            agent_type: AgentType::Pedestrian,
            length: 0.6,
            width: 0.6,
            height: 1.7,
            keyframes: kfs,
        });
    }
    if rng.uniform() < 0.3 {
        // Cones along the right edge ahead.
        let s0 = 10.0 + 40.0 * rng.uniform();
        for k in 0..(3 + rng.below(5)) {
            if !free(s0 + 3.0 * k as f64, 0.5) {
                continue;
            }
            let p = main.at(s0 + 3.0 * k as f64, edge_r + 0.25);
            let kf = Some(AgentKeyframe { x: p[0], y: p[1], heading: p[2], vx: 0.0, vy: 0.0 });
            extra.push(Agent {
                token: format!("cone{k}"),
                agent_type: AgentType::TrafficCone,
                length: 0.4,
                width: 0.4,
                height: 0.7,
                keyframes: vec![kf; AGENT_KEYFRAMES],
            });
        }
    }
    if rng.uniform() < 0.6 {
        // Parked cars beyond the right edge (on the walkway's kerb side).
        let mut s = -30.0 + 10.0 * rng.uniform();
        while s < 90.0 {
            if rng.uniform() < 0.5 && free(s - 2.5, 5.0) {
                let p = main.at(s, edge_r - 1.05);
                let kf = Some(AgentKeyframe { x: p[0], y: p[1], heading: p[2], vx: 0.0, vy: 0.0 });
                extra.push(Agent {
                    token: format!("parked{}", extra.len()),
                    agent_type: AgentType::Vehicle,
                    length: 4.6,
                    width: 1.9,
                    height: 1.6,
                    keyframes: vec![kf; AGENT_KEYFRAMES],
                });
            }
            s += 7.0 + 6.0 * rng.uniform();
        }
    }
    if rng.uniform() < 0.6 {
        // Buildings behind the walkways.
        for side in [1.0, -1.0] {
            let d_edge = if side > 0.0 { outer_l + WALKWAY_WIDTH + 1.0 } else { outer_r - WALKWAY_WIDTH - 1.0 };
            let mut s = main.s0 + 5.0;
            while s < main.end() - 10.0 {
                let len = 8.0 + 14.0 * rng.uniform();
                let depth = 8.0 + 8.0 * rng.uniform();
                if !free(s, len) {
                    s += len;
                    continue;
                }
                let p = main.at(s + len / 2.0, d_edge + side * depth / 2.0);
                let grey = 120 + (rng.below(100) as u8);
                solids_extra.push(Solid {
                    x: p[0],
                    y: p[1],
                    heading: p[2],
                    length: len,
                    width: depth,
                    height: 4.0 + 12.0 * rng.uniform(),
                    rgb: [grey, grey - 10, grey - 25],
                });
                s += len + 2.0 + 6.0 * rng.uniform();
            }
        }
    }

    let agents_local = simulate(&movers, &paths, extra);
    let mut solids: Vec<Solid> = agents_local
        .iter()
        .filter_map(|(a, rgb)| {
            let k = a.keyframes.first().copied().flatten()?;
            Some(Solid {
                x: k.x,
                y: k.y,
                heading: k.heading,
                length: a.length,
                width: a.width,
                height: a.height,
                rgb: *rgb,
            })
        })
        .collect();
    solids.extend(solids_extra);

    // Move the scoring part to a random global pose.
    let g = [2000.0 * (rng.uniform() - 0.5), 2000.0 * (rng.uniform() - 0.5), PI * (2.0 * rng.uniform() - 1.0)];
    let to_g = |p: [f64; 2]| -> [f64; 2] {
        let (s, c) = g[2].sin_cos();
        [g[0] + p[0] * c - p[1] * s, g[1] + p[0] * s + p[1] * c]
    };
    let pose_g = |p: Pose| -> Pose {
        let q = to_g([p[0], p[1]]);
        [q[0], q[1], wrap(p[2] + g[2])]
    };
    // Street furniture, drawn after everything else so that the scene's other draws stay as they were.
    for (edge, side) in [(outer_r, -1.0), (outer_l, 1.0)] {
        let at = |s: f64, d: f64| main.at(s, d);
        solids.extend(furniture::along_side(&at, -25.0, 85.0, edge, side, walkways, &mut rng, &free));
    }
    if let Some((cross, edges, [lo, hi])) = &crossing {
        let at = |s: f64, d: f64| cross.at(s, d);
        let anywhere = |_: f64, _: f64| true;
        for (sa, sb) in [(-60.0, *lo), (*hi, 60.0)] {
            for (edge, side) in [(edges[0], -1.0), (edges[1], 1.0)] {
                solids.extend(furniture::along_side(&at, sa, sb, edge, side, walkways, &mut rng, &anywhere));
            }
        }
    }
    let polygons = mb
        .polygons
        .iter()
        .map(|p| MapPolygon {
            token: p.token.clone(),
            layer: p.layer,
            exterior: p.exterior.iter().map(|&q| to_g(q)).collect(),
        })
        .collect();
    let agents = agents_local
        .into_iter()
        .map(|(mut a, _)| {
            for k in a.keyframes.iter_mut().flatten() {
                let q = pose_g([k.x, k.y, k.heading]);
                let (s, c) = g[2].sin_cos();
                *k =
                    AgentKeyframe { x: q[0], y: q[1], heading: q[2], vx: k.vx * c - k.vy * s, vy: k.vx * s + k.vy * c };
            }
            a
        })
        .collect();
    // The body-frame state, steering consistent with the curvature (wheelbase 3.089 m, as the tracker's).
    let ego = EgoState {
        x: g[0],
        y: g[1],
        heading: g[2],
        vx: ego_velocity[0],
        vy: ego_velocity[1],
        ax: ego_acceleration[0],
        ay: ego_acceleration[1],
        steering_angle: (3.089 * kappa0).atan(),
        angular_velocity: v_ego * kappa0,
        ..Default::default()
    };
    let centerline: Vec<Pose> = route_path.poses.iter().map(|&p| pose_g(p)).collect();
    let scene = ScoringScene {
        ego,
        polygons,
        lane_graph: None,
        route: Route { centerline, route_lane_ids: route_lanes, speed_limit_mps: Some(limit), roadblock_ids: vec![] },
        agents,
        reference: None,
        epdms: Default::default(),
    };
    World {
        scene,
        command,
        surfaces: mb.surfaces,
        markings: mb.markings,
        solids,
        ego_velocity,
        ego_acceleration,
        layout,
    }
}

/// The command of a route laid out in the ego frame.
fn command_of(route: &Path) -> DrivingCommand {
    super::command_from_route(&route.poses)
}

/// A cubic Hermite curve from `a` (heading `ha`) to `b` (heading `hb`), every 0.5 m or so.
fn hermite(a: [f64; 2], ha: f64, b: [f64; 2], hb: f64) -> Vec<Pose> {
    let dist = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt();
    let m = dist * 1.2;
    let (ta, tb) = ([m * ha.cos(), m * ha.sin()], [m * hb.cos(), m * hb.sin()]);
    let n = ((dist * 1.6 / STEP).ceil() as usize).max(2);
    let pt = |t: f64| -> [f64; 2] {
        let (t2, t3) = (t * t, t * t * t);
        let (h00, h10, h01, h11) = (2.0 * t3 - 3.0 * t2 + 1.0, t3 - 2.0 * t2 + t, -2.0 * t3 + 3.0 * t2, t3 - t2);
        [h00 * a[0] + h10 * ta[0] + h01 * b[0] + h11 * tb[0], h00 * a[1] + h10 * ta[1] + h01 * b[1] + h11 * tb[1]]
    };
    (0..=n)
        .map(|i| {
            let t = i as f64 / n as f64;
            let (p, q) = (pt((t - 1e-4).max(0.0)), pt((t + 1e-4).min(1.0)));
            let c = pt(t);
            [c[0], c[1], (q[1] - p[1]).atan2(q[0] - p[0])]
        })
        .collect()
}

/// A polygon `half` metres either side of a path.
fn tube(path: &[Pose], half: f64) -> Vec<[f64; 2]> {
    let mut ring: Vec<[f64; 2]> = path.iter().map(|p| [p[0] + half * p[2].sin(), p[1] - half * p[2].cos()]).collect();
    ring.extend(path.iter().rev().map(|p| [p[0] - half * p[2].sin(), p[1] + half * p[2].cos()]));
    ring
}

/// Keyframes for the movers: each follows its path at its speed, slowing behind the one ahead in its lane
/// (a gap of at least 2 m plus one second), sampled at 2 Hz from a 10 Hz integration.
fn simulate(movers: &[Mover], paths: &[Path], extra: Vec<Agent>) -> Vec<(Agent, [u8; 3])> {
    let mut out = Vec::new();
    // Leaders first within a lane: sort by progress along the driving direction, descending.
    let mut order: Vec<usize> = (0..movers.len()).collect();
    order.sort_by(|&a, &b| (movers[b].s * movers[b].dir).total_cmp(&(movers[a].s * movers[a].dir)));
    let mut tracks: Vec<Option<Vec<f64>>> = vec![None; movers.len()];
    for &i in &order {
        let m = &movers[i];
        let leader = order.iter().copied().filter(|&j| j != i && tracks[j].is_some()).find(|&j| {
            let o = &movers[j];
            o.kind == AgentType::Vehicle
                && m.kind == AgentType::Vehicle
                && o.path_idx == m.path_idx
                && (o.d - m.d).abs() < 0.5
                && o.dir == m.dir
                && (o.s - m.s) * m.dir > 0.0
        });
        let mut s = m.s;
        let mut v = m.v;
        let mut track = Vec::with_capacity(51);
        for step in 0..51 {
            track.push(s);
            if let Some(j) = leader {
                let ls = tracks[j].as_ref().map_or(f64::INFINITY, |t| t[step.min(t.len() - 1)]);
                let gap = (ls - s) * m.dir - (movers[j].size[0] + m.size[0]) / 2.0;
                let safe = 2.0 + v;
                if gap < safe {
                    v = (v - 4.0 * 0.1).max(0.0).min((gap - 2.0).max(0.0));
                } else if v < m.v {
                    v = (v + 1.0 * 0.1).min(m.v);
                }
            }
            s += m.dir * v * 0.1;
        }
        tracks[i] = Some(track);
    }
    for (i, m) in movers.iter().enumerate() {
        let track = tracks[i].take().unwrap_or_default();
        let path = &paths[m.path_idx];
        let kfs: Vec<Option<AgentKeyframe>> = (0..AGENT_KEYFRAMES)
            .map(|k| {
                let s = track[k * 5];
                let p = path.at(s, m.d);
                let h = if m.dir > 0.0 { p[2] } else { wrap(p[2] + PI) };
                let v = if k * 5 + 1 < track.len() { (track[k * 5 + 1] - track[k * 5]).abs() / 0.1 } else { 0.0 };
                Some(AgentKeyframe { x: p[0], y: p[1], heading: h, vx: v * h.cos(), vy: v * h.sin() })
            })
            .collect();
        out.push((
            Agent {
                token: format!("agent{i}"),
                agent_type: m.kind,
                length: m.size[0],
                width: m.size[1],
                height: m.size[2],
                keyframes: kfs,
            },
            m.rgb,
        ));
    }
    for a in extra {
        let rgb = match a.agent_type {
            AgentType::TrafficCone => [240, 110, 20],
            AgentType::Pedestrian => [70, 50, 110],
            _ => [90, 90, 100],
        };
        out.push((a, rgb));
    }
    out
}
