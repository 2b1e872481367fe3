//! Semantic checks of scoring input before any work, reported as [`FieldViolation`]s with paths relative
//! to the scoring message (`polygons[3].exterior`, `agents[2].keyframes`, `trajectory.poses`).

use crate::scene::context::{AGENT_KEYFRAMES, MapLayer, PLAN_POSES, ScoringScene, TRAFFIC_LIGHT_KEYFRAMES, Trajectory};
use crate::scene::validation::ranges::{
    MAX_ACCEL_MPS2, MAX_ANGLE_RAD, MAX_ANGULAR_RATE, MAX_COORD_M, MAX_PLAN_COORD_M, MAX_SIZE_M, MAX_SPEED_MPS,
};
use crate::scene::{FieldViolation, Violations};

/// Shortest route centerline accepted (m): EP projects onto it, and a degenerate one makes every plan's
/// progress 0, which NAVSIM then scores as full progress.
const MIN_CENTERLINE_M: f64 = 1.0;

/// Checks `(name, value, bound)` triples under `prefix.`; stops at the first bad one of the group.
fn in_ranges(v: &mut Violations, prefix: &str, checks: &[(&str, f64, f64)]) -> bool {
    checks.iter().all(|(name, x, max)| v.check_range(format!("{prefix}.{name}"), *x, *max))
}

/// A pose `[x, y, heading]` with coordinates within ±`max_coord`.
fn pose_in_range(v: &mut Violations, field: &str, p: &[f64; 3], max_coord: f64) -> bool {
    in_ranges(v, field, &[("x", p[0], max_coord), ("y", p[1], max_coord), ("heading", p[2], MAX_ANGLE_RAD)])
}

fn finite_all(v: &mut Violations, field: &str, xs: &[f64]) -> bool {
    if let Some(x) = xs.iter().find(|x| !x.is_finite()) {
        v.push(field, format!("must be finite numbers, got {x}"));
        return false;
    }
    true
}

fn check_ring(v: &mut Violations, field: impl Fn() -> String, ring: &[[f64; 2]]) {
    if ring.len() < 3 {
        v.push(field(), format!("a polygon needs at least 3 points, has {}", ring.len()));
        return;
    }
    if let Some(x) = ring.iter().flatten().find(|x| !x.is_finite()) {
        v.push(field(), format!("must be finite numbers, got {x}"));
        return;
    }
    if let Some(x) = ring.iter().flatten().find(|x| x.abs() > MAX_COORD_M) {
        v.push(field(), format!("coordinates must be within ±{MAX_COORD_M} m, got {x}"));
        return;
    }
    if crate::pdm::geometry::signed_area(ring).abs() <= 1e-12 {
        v.push(field(), "polygon has zero area");
    }
}

/// Validates a scene (and optionally a plan). An empty result means [`crate::pdm::score`] can run.
pub fn validate(scene: &ScoringScene, plan: Option<&Trajectory>) -> Vec<FieldViolation> {
    let mut v = Violations::new();
    let e = &scene.ego;
    for (name, x) in e.named_fields() {
        let max = match name {
            "x" | "y" => MAX_COORD_M,
            "heading" | "steering_angle" => MAX_ANGLE_RAD,
            "vx" | "vy" => MAX_SPEED_MPS,
            "ax" | "ay" => MAX_ACCEL_MPS2,
            _ => MAX_ANGULAR_RATE,
        };
        v.check_range(format!("ego_state.{name}"), x, max);
    }
    for (i, p) in scene.polygons.iter().enumerate() {
        check_ring(&mut v, || format!("polygons[{i}].exterior"), &p.exterior);
    }
    let has_graph =
        scene.lane_graph.as_ref().is_some_and(|g| !g.lanes.is_empty()) && !scene.route.roadblock_ids.is_empty();
    if scene.route.centerline.len() < 2 && !has_graph {
        v.push(
            "route.centerline",
            format!(
                "needs at least 2 points (or a lane graph with route roadblocks), has {}",
                scene.route.centerline.len()
            ),
        );
    }
    if let Some(i) = scene.route.centerline.iter().position(|p| p.iter().any(|x| !x.is_finite())) {
        v.push(format!("route.centerline[{i}]"), "must be finite numbers");
    } else if let Some((i, p)) = scene
        .route
        .centerline
        .iter()
        .enumerate()
        .find(|(_, p)| p[0].abs() > MAX_COORD_M || p[1].abs() > MAX_COORD_M || p[2].abs() > MAX_ANGLE_RAD)
    {
        pose_in_range(&mut v, &format!("route.centerline[{i}]"), p, MAX_COORD_M);
    }
    let length: f64 = scene.route.centerline.windows(2).map(|w| (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1])).sum();
    if scene.route.centerline.len() >= 2 && length.is_finite() && length < MIN_CENTERLINE_M {
        v.push(
            "route.centerline",
            format!("must be at least {MIN_CENTERLINE_M} m long (progress is measured along it), is {length} m"),
        );
    }
    if let Some(s) = scene.route.speed_limit_mps
        && (!s.is_finite() || s <= 0.0)
    {
        v.push("route.speed_limit_mps", format!("must be a positive finite speed, got {s}"));
    }
    if let Some(g) = &scene.lane_graph {
        for (i, l) in g.lanes.iter().enumerate() {
            let f = format!("lane_graph.lanes[{i}]");
            if l.baseline_path.len() < 2 {
                v.push(format!("{f}.baseline_path"), format!("needs at least 2 points, has {}", l.baseline_path.len()));
            } else {
                finite_all(
                    &mut v,
                    &format!("{f}.baseline_path"),
                    &l.baseline_path.iter().flatten().copied().collect::<Vec<_>>(),
                );
            }
            check_ring(&mut v, || format!("{f}.polygon"), &l.polygon);
            if let Some(s) = l.speed_limit_mps
                && (!s.is_finite() || s <= 0.0)
            {
                v.push(format!("{f}.speed_limit_mps"), format!("must be a positive finite speed, got {s}"));
            }
        }
        for (i, b) in g.roadblocks.iter().enumerate() {
            check_ring(&mut v, || format!("lane_graph.roadblocks[{i}].polygon"), &b.polygon);
        }
        for (i, a) in g.intersections.iter().enumerate() {
            check_ring(&mut v, || format!("lane_graph.intersections[{i}].polygon"), &a.polygon);
        }
        for (i, a) in g.carpark_areas.iter().enumerate() {
            check_ring(&mut v, || format!("lane_graph.carpark_areas[{i}].polygon"), &a.polygon);
        }
    }
    let mut tokens: std::collections::HashSet<&str> = std::collections::HashSet::new();
    for (i, a) in scene.agents.iter().enumerate() {
        let f = || format!("agents[{i}]");
        if !tokens.insert(a.token.as_str()) {
            v.push(format!("{}.token", f()), format!("duplicate track token {:?}", a.token));
        }
        for (name, x) in [("length", a.length), ("width", a.width)] {
            if !x.is_finite() || x <= 0.0 || x > MAX_SIZE_M {
                v.push(
                    format!("{}.{name}", f()),
                    format!("must be a positive finite size up to {MAX_SIZE_M} m, got {x}"),
                );
            }
        }
        if !a.height.is_finite() || a.height < 0.0 {
            v.push(format!("{}.height", f()), format!("must be a non-negative finite size, got {}", a.height));
        }
        if a.keyframes.len() != AGENT_KEYFRAMES {
            v.push(
                format!("{}.keyframes", f()),
                format!("must have {AGENT_KEYFRAMES} entries (t = 0, 0.5, ..., 5 s), has {}", a.keyframes.len()),
            );
        }
        if let Some(j) = a
            .keyframes
            .iter()
            .position(|k| k.is_some_and(|k| [k.x, k.y, k.heading, k.vx, k.vy].iter().any(|x| !x.is_finite())))
        {
            v.push(format!("{}.keyframes[{j}]", f()), "must be finite numbers");
        } else {
            for (j, k) in a.keyframes.iter().enumerate() {
                let Some(k) = k else { continue };
                let ok = in_ranges(
                    &mut v,
                    &format!("{}.keyframes[{j}]", f()),
                    &[
                        ("x", k.x, MAX_COORD_M),
                        ("y", k.y, MAX_COORD_M),
                        ("heading", k.heading, MAX_ANGLE_RAD),
                        ("vx", k.vx, MAX_SPEED_MPS),
                        ("vy", k.vy, MAX_SPEED_MPS),
                    ],
                );
                if !ok {
                    break;
                }
            }
        }
    }
    if let Some(r) = &scene.reference {
        if r.states.len() != 41 {
            v.push("reference.states", format!("must have 41 rows (t = 0..4 s at 10 Hz), has {}", r.states.len()));
        }
        for (i, s) in r.states.iter().enumerate() {
            let f = format!("reference.states[{i}]");
            if !finite_all(&mut v, &f, s) || !pose_in_range(&mut v, &f, &[s[1], s[2], s[3]], MAX_COORD_M) {
                break;
            }
            if s[0].abs() > 100.0 {
                v.push(format!("{f}.t"), format!("must be within ±100 s, got {}", s[0]));
                break;
            }
        }
        let mut prev = f64::NEG_INFINITY;
        for (i, s) in r.states.iter().enumerate() {
            if s[0].is_finite() && s[0] <= prev {
                v.push(format!("reference.states[{i}]"), "times must increase");
                break;
            }
            prev = s[0];
        }
    }
    validate_epdms(&mut v, scene);
    if let Some(p) = plan {
        if p.poses.len() != PLAN_POSES {
            v.push("trajectory.poses", format!("must have {PLAN_POSES} poses (0.5 .. 4 s), has {}", p.poses.len()));
        }
        for (i, x) in p.poses.iter().enumerate() {
            let f = format!("trajectory.poses[{i}]");
            if !finite_all(&mut v, &f, x) || !pose_in_range(&mut v, &f, x, MAX_PLAN_COORD_M) {
                break;
            }
        }
    }
    v.0
}

/// The NAVSIM v2 inputs: past states finite, before t = 0 and in time order; the expert's 8 finite poses; at
/// most 9 traffic-light keyframes, every red on-route connector with a LANE / LANE_CONNECTOR polygon.
fn validate_epdms(v: &mut Violations, scene: &ScoringScene) {
    let x = &scene.epdms;
    let mut prev = f64::NEG_INFINITY;
    for (i, p) in x.past_states.iter().enumerate() {
        let f = format!("epdms.past_states[{i}]");
        let ok = in_ranges(
            v,
            &f,
            &[
                ("t", p.t, 100.0),
                ("x", p.x, MAX_COORD_M),
                ("y", p.y, MAX_COORD_M),
                ("heading", p.heading, MAX_ANGLE_RAD),
                ("vx", p.vx, MAX_SPEED_MPS),
                ("vy", p.vy, MAX_SPEED_MPS),
                ("ax", p.ax, MAX_ACCEL_MPS2),
                ("ay", p.ay, MAX_ACCEL_MPS2),
            ],
        );
        if !ok {
            continue;
        }
        if p.t >= 0.0 {
            v.push(format!("{f}.t"), format!("must be before t = 0, got {}", p.t));
        } else if p.t <= prev {
            v.push(format!("{f}.t"), "times must increase");
        }
        prev = p.t;
    }
    if let Some(h) = &x.human_trajectory {
        if h.poses.len() != PLAN_POSES {
            v.push("epdms.human_trajectory.poses", format!("must have {PLAN_POSES} poses, has {}", h.poses.len()));
        }
        for (i, p) in h.poses.iter().enumerate() {
            let f = format!("epdms.human_trajectory.poses[{i}]");
            if !finite_all(v, &f, p) || !pose_in_range(v, &f, p, MAX_PLAN_COORD_M) {
                break;
            }
        }
    }
    if let Some(f) = &x.frame
        && !(f.start_time_s.is_finite() && f.start_time_s.abs() < crate::pdm::epdms::MAX_START_TIME_S)
    {
        v.push(
            "epdms.start_time_s",
            format!("must be a finite time within ±{} s, got {}", crate::pdm::epdms::MAX_START_TIME_S, f.start_time_s),
        );
    }
    if x.traffic_lights.len() > TRAFFIC_LIGHT_KEYFRAMES {
        v.push(
            "epdms.traffic_lights",
            format!("at most {TRAFFIC_LIGHT_KEYFRAMES} keyframes (t = 0..4 s), has {}", x.traffic_lights.len()),
        );
    }
    for (k, frame) in x.traffic_lights.iter().enumerate() {
        for (j, s) in frame.iter().enumerate() {
            let on_route = scene.route.route_lane_ids.contains(&s.lane_connector_id);
            let has_polygon = scene
                .polygons
                .iter()
                .any(|p| p.token == s.lane_connector_id && matches!(p.layer, MapLayer::Lane | MapLayer::LaneConnector));
            if s.is_red && on_route && !has_polygon {
                v.push(
                    format!("epdms.traffic_lights[{k}].lights[{j}].lane_connector_id"),
                    format!("on-route connector {:?} has no LANE or LANE_CONNECTOR polygon", s.lane_connector_id),
                );
            }
        }
    }
}
