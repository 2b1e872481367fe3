//! Wire messages → validated domain types. Every check reports a [`FieldViolation`] with the proto field path
//! and validation goes on after a failure, so a client sees every problem of a request at once.
//!
//! Structural checks live here (presence, enum values, counts, sizes, finite numbers). Checks that need the
//! content decoded (a JPEG that does not decode) belong to the feature builder, and geometric ones to the
//! scorer; both report the same violation shape.

use std::{collections::HashSet, time::Duration};

use super::pb;
use crate::planner::PlannerNeeds;
use crate::scene::{
    Violations,
    scoring::{
        AGENT_KEYFRAMES, Agent, AgentKeyframe, AgentType, EgoState, GraphArea, GraphLane, GraphRoadblock, LaneGraph,
        MapLayer, MapPolygon, PLAN_POSES, Pose, ReferenceTrajectory, Route, ScoringScene, Trajectory,
    },
    sensors::{CameraId, CameraImage, DrivingCommand, EgoStatus, ImageEncoding, LidarPointCloud, SensorScene},
};

/// Rows of a reference trajectory: 4 s at 10 Hz, both ends included.
pub const REFERENCE_STATES: usize = 41;

/// The request limits the API layer enforces (from [`crate::config::ServeConfig`]).
#[derive(Debug, Clone)]
pub struct Limits {
    /// Most LiDAR points in one sweep.
    pub max_lidar_points: usize,
    /// Most cameras in one scene.
    pub max_cameras: usize,
    /// Most pixels of one image.
    pub max_image_pixels: usize,
    /// Most agents in a scoring context.
    pub max_agents: usize,
    /// Most polygons in a scoring context.
    pub max_polygons: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_lidar_points: 1_000_000,
            max_cameras: 8,
            max_image_pixels: 4096 * 4096,
            max_agents: 2_000,
            max_polygons: 20_000,
        }
    }
}

/// A plan request that passed validation.
#[derive(Debug, Clone)]
pub struct ValidPlanRequest {
    /// The client's id, or a fresh one.
    pub request_id: String,
    /// The client's scene id.
    pub scene_id: String,
    /// The resolved planner name.
    pub planner: String,
    /// Whether to score the plan.
    pub score: bool,
    /// Whether missing cameras may be zero-filled.
    pub allow_missing_cameras: bool,
    /// The request's own deadline, if it set one.
    pub timeout: Option<Duration>,
    /// Cameras, LiDAR and ego status.
    pub sensors: SensorScene,
    /// The scoring part, if sent.
    pub scoring: Option<ScoringScene>,
}

/// A score request that passed validation.
#[derive(Debug, Clone)]
pub struct ValidScoreRequest {
    /// The client's id, or a fresh one.
    pub request_id: String,
    /// The scoring part of the scene.
    pub scoring: ScoringScene,
    /// The plan to score.
    pub trajectory: Trajectory,
    /// The request's own deadline, if it set one.
    pub timeout: Option<Duration>,
}

fn request_id_or_new(id: String) -> String {
    if id.is_empty() { uuid::Uuid::new_v4().to_string() } else { id }
}

fn timeout(ms: u32) -> Option<Duration> {
    (ms > 0).then(|| Duration::from_millis(u64::from(ms)))
}

/// Validates a plan request. `resolve` maps the requested planner name (empty = default) to the resolved name
/// and what it needs, or explains why it is unknown.
pub fn plan_request(
    req: pb::PlanRequest,
    limits: &Limits,
    resolve: impl Fn(&str) -> Result<(String, PlannerNeeds), String>,
) -> Result<ValidPlanRequest, Vec<crate::scene::FieldViolation>> {
    let mut v = Violations::new();
    if req.request_id.len() > 256 {
        v.push("request_id", "must be at most 256 bytes");
    }
    let options = req.options.unwrap_or_default();
    let resolved = match resolve(&options.planner) {
        Ok(r) => Some(r),
        Err(why) => {
            v.push("options.planner", why);
            None
        }
    };
    let Some(scene) = req.scene else {
        v.push("scene", "required");
        return Err(v.0);
    };
    let needs = resolved.as_ref().map(|r| r.1).unwrap_or_default();
    let status = ego_status(scene.ego.as_ref(), "scene.ego", &mut v);
    let cameras = cameras(&scene.cameras, limits, &mut v);
    let lidar = scene.lidar.as_ref().and_then(|l| lidar(l, limits, &mut v));
    if needs.sensors {
        if scene.cameras.is_empty() && !options.allow_missing_cameras {
            v.push("scene.cameras", "required by this planner (cam_l0, cam_f0 and cam_r0)");
        }
        if scene.lidar.is_none() {
            v.push("scene.lidar", "required by this planner");
        }
    }
    let scoring = match scene.scoring.as_ref() {
        Some(s) => scoring_context(s, "scene.scoring", limits, &mut v),
        None => {
            if needs.scoring {
                v.push("scene.scoring", "required by this planner (map, route and agents)");
            }
            if options.score {
                v.push("scene.scoring", "required when options.score is set");
            }
            None
        }
    };
    let (Some((planner, _)), Some(status), true) = (resolved, status, v.is_empty()) else {
        return Err(v.0);
    };
    Ok(ValidPlanRequest {
        request_id: request_id_or_new(req.request_id),
        scene_id: scene.scene_id,
        planner,
        score: options.score,
        allow_missing_cameras: options.allow_missing_cameras,
        timeout: timeout(options.timeout_ms),
        sensors: SensorScene { cameras, lidar, status },
        scoring,
    })
}

/// Validates a score request.
pub fn score_request(
    req: pb::ScoreRequest,
    limits: &Limits,
) -> Result<ValidScoreRequest, Vec<crate::scene::FieldViolation>> {
    let mut v = Violations::new();
    if req.request_id.len() > 256 {
        v.push("request_id", "must be at most 256 bytes");
    }
    let scoring = match req.scene.as_ref().map(|s| s.scoring.as_ref()) {
        None => {
            v.push("scene", "required");
            None
        }
        Some(None) => {
            v.push("scene.scoring", "required");
            None
        }
        Some(Some(s)) => scoring_context(s, "scene.scoring", limits, &mut v),
    };
    let trajectory = match req.trajectory.as_ref() {
        Some(t) => trajectory(t, "trajectory", &mut v),
        None => {
            v.push("trajectory", "required");
            None
        }
    };
    match (scoring, trajectory, v.is_empty()) {
        (Some(scoring), Some(trajectory), true) => Ok(ValidScoreRequest {
            request_id: request_id_or_new(req.request_id),
            scoring,
            trajectory,
            timeout: timeout(req.timeout_ms),
        }),
        _ => Err(v.0),
    }
}

fn finite2(vec: Option<&pb::Vector2>, path: &str, v: &mut Violations) -> Option<[f32; 2]> {
    let Some(vec) = vec else {
        v.push(path, "required");
        return None;
    };
    let ok = v.check_finite(format!("{path}.x"), vec.x) & v.check_finite(format!("{path}.y"), vec.y);
    ok.then_some([vec.x as f32, vec.y as f32])
}

fn ego_status(ego: Option<&pb::EgoStatus>, path: &str, v: &mut Violations) -> Option<EgoStatus> {
    let Some(ego) = ego else {
        v.push(path, "required (velocity, acceleration and driving_command)");
        return None;
    };
    let velocity = finite2(ego.velocity.as_ref(), &format!("{path}.velocity"), v);
    let acceleration = finite2(ego.acceleration.as_ref(), &format!("{path}.acceleration"), v);
    let command = match pb::DrivingCommand::try_from(ego.driving_command) {
        Ok(pb::DrivingCommand::Left) => Some(DrivingCommand::Left),
        Ok(pb::DrivingCommand::Straight) => Some(DrivingCommand::Straight),
        Ok(pb::DrivingCommand::Right) => Some(DrivingCommand::Right),
        Ok(pb::DrivingCommand::Unknown) => Some(DrivingCommand::Unknown),
        Ok(pb::DrivingCommand::Unspecified) => {
            v.push(format!("{path}.driving_command"), "required: LEFT, STRAIGHT, RIGHT, or UNKNOWN when there is none");
            None
        }
        Err(_) => {
            v.push(format!("{path}.driving_command"), format!("unknown value {}", ego.driving_command));
            None
        }
    };
    Some(EgoStatus { command: command?, velocity: velocity?, acceleration: acceleration? })
}

fn camera_id(id: pb::CameraId) -> Option<CameraId> {
    Some(match id {
        pb::CameraId::Unspecified => return None,
        pb::CameraId::CamF0 => CameraId::F0,
        pb::CameraId::CamL0 => CameraId::L0,
        pb::CameraId::CamR0 => CameraId::R0,
        pb::CameraId::CamL1 => CameraId::L1,
        pb::CameraId::CamR1 => CameraId::R1,
        pb::CameraId::CamL2 => CameraId::L2,
        pb::CameraId::CamR2 => CameraId::R2,
        pb::CameraId::CamB0 => CameraId::B0,
    })
}

fn cameras(cams: &[pb::CameraImage], limits: &Limits, v: &mut Violations) -> Vec<CameraImage> {
    if cams.len() > limits.max_cameras {
        v.push("scene.cameras", format!("at most {} cameras, got {}", limits.max_cameras, cams.len()));
        return Vec::new();
    }
    let mut seen = HashSet::new();
    let mut out = Vec::with_capacity(cams.len());
    for (i, c) in cams.iter().enumerate() {
        let path = format!("scene.cameras[{i}]");
        let id = match pb::CameraId::try_from(c.camera).ok() {
            Some(pb::CameraId::Unspecified) => {
                v.push(format!("{path}.camera"), "required (e.g. CAMERA_ID_CAM_F0)");
                None
            }
            Some(id) => {
                let id = camera_id(id);
                if let Some(id) = id
                    && !seen.insert(id)
                {
                    v.push(format!("{path}.camera"), format!("{} appears more than once", id.name()));
                }
                id
            }
            None => {
                v.push(format!("{path}.camera"), format!("unknown value {}", c.camera));
                None
            }
        };
        let encoding = match pb::ImageEncoding::try_from(c.encoding) {
            Ok(pb::ImageEncoding::Jpeg) => Some(ImageEncoding::Jpeg),
            Ok(pb::ImageEncoding::Png) => Some(ImageEncoding::Png),
            Ok(pb::ImageEncoding::RawRgb8) => Some(ImageEncoding::RawRgb8),
            Ok(pb::ImageEncoding::Unspecified) => {
                v.push(format!("{path}.encoding"), "required: JPEG, PNG or RAW_RGB8");
                None
            }
            Err(_) => {
                v.push(format!("{path}.encoding"), format!("unknown value {}", c.encoding));
                None
            }
        };
        let pixels = u64::from(c.width) * u64::from(c.height);
        if pixels > limits.max_image_pixels as u64 {
            v.push(
                format!("{path}.width"),
                format!("{}x{} exceeds the limit of {} pixels", c.width, c.height, limits.max_image_pixels),
            );
        }
        if c.data.is_empty() {
            v.push(format!("{path}.data"), "required: the image bytes");
        } else {
            match encoding {
                Some(ImageEncoding::Jpeg) if !c.data.starts_with(&[0xFF, 0xD8, 0xFF]) => {
                    v.push(format!("{path}.data"), "not a JPEG (no JPEG start marker)")
                }
                Some(ImageEncoding::Png) if !c.data.starts_with(b"\x89PNG\r\n\x1a\n") => {
                    v.push(format!("{path}.data"), "not a PNG (no PNG signature)")
                }
                Some(ImageEncoding::RawRgb8) => {
                    if c.width == 0 || c.height == 0 {
                        v.push(format!("{path}.width"), "width and height are required for RAW_RGB8");
                    } else if c.data.len() as u64 != pixels * 3 {
                        v.push(
                            format!("{path}.data"),
                            format!(
                                "RAW_RGB8 {}x{} needs {} bytes, got {}",
                                c.width,
                                c.height,
                                pixels * 3,
                                c.data.len()
                            ),
                        );
                    }
                }
                _ => {}
            }
        }
        if let (Some(camera), Some(encoding)) = (id, encoding) {
            out.push(CameraImage { camera, encoding, data: c.data.clone(), width: c.width, height: c.height });
        }
    }
    out
}

fn lidar(l: &pb::LidarPointCloud, limits: &Limits, v: &mut Violations) -> Option<LidarPointCloud> {
    let path = "scene.lidar";
    let layout: Vec<i32> = if l.layout.is_empty() {
        vec![
            pb::LidarChannel::X as i32,
            pb::LidarChannel::Y as i32,
            pb::LidarChannel::Z as i32,
            pb::LidarChannel::Intensity as i32,
        ]
    } else {
        l.layout.clone()
    };
    let mut xyz = [None; 3];
    let mut ok = true;
    for (i, &ch) in layout.iter().enumerate() {
        let slot = match pb::LidarChannel::try_from(ch) {
            Ok(pb::LidarChannel::X) => Some(0),
            Ok(pb::LidarChannel::Y) => Some(1),
            Ok(pb::LidarChannel::Z) => Some(2),
            Ok(pb::LidarChannel::Unspecified) | Err(_) => {
                v.push(format!("{path}.layout[{i}]"), format!("unknown or unspecified channel {ch}"));
                ok = false;
                None
            }
            Ok(_) => None,
        };
        if let Some(s) = slot {
            if xyz[s].is_some() {
                v.push(format!("{path}.layout[{i}]"), "X, Y and Z must each appear once");
                ok = false;
            }
            xyz[s] = Some(i);
        }
    }
    let [Some(x), Some(y), Some(z)] = xyz else {
        v.push(format!("{path}.layout"), "must contain X, Y and Z");
        return None;
    };
    let stride = layout.len();
    let n = l.num_points as usize;
    if n > limits.max_lidar_points {
        v.push(format!("{path}.num_points"), format!("at most {} points, got {n}", limits.max_lidar_points));
        ok = false;
    }
    let expected = n as u64 * stride as u64 * 4;
    if l.points.len() as u64 != expected {
        v.push(
            format!("{path}.points"),
            format!("{n} points of {stride} float32 need {expected} bytes, got {} bytes", l.points.len()),
        );
        ok = false;
    }
    ok.then(|| LidarPointCloud { data: l.points.clone(), stride_floats: stride, xyz_offsets: [x, y, z] })
}

fn pose(p: &pb::Pose2, path: &str, v: &mut Violations) -> Option<Pose> {
    let ok = v.check_finite(format!("{path}.x"), p.x)
        & v.check_finite(format!("{path}.y"), p.y)
        & v.check_finite(format!("{path}.heading"), p.heading);
    ok.then_some([p.x, p.y, p.heading])
}

fn poses(ps: &[pb::Pose2], path: &str, v: &mut Violations) -> Vec<Pose> {
    ps.iter().enumerate().filter_map(|(i, p)| pose(p, &format!("{path}[{i}]"), v)).collect()
}

fn ring(points: &[pb::Point2], path: &str, v: &mut Violations) -> Vec<[f64; 2]> {
    if points.len() < 3 {
        v.push(path, format!("a polygon needs at least 3 points, got {}", points.len()));
    }
    let mut out = Vec::with_capacity(points.len());
    for (i, p) in points.iter().enumerate() {
        let ok = v.check_finite(format!("{path}[{i}].x"), p.x) & v.check_finite(format!("{path}[{i}].y"), p.y);
        if ok {
            out.push([p.x, p.y]);
        }
    }
    out
}

fn layer(raw: i32, path: &str, allowed: &[MapLayer], v: &mut Violations) -> Option<MapLayer> {
    let layer = match pb::MapLayer::try_from(raw) {
        Ok(pb::MapLayer::Roadblock) => MapLayer::Roadblock,
        Ok(pb::MapLayer::RoadblockConnector) => MapLayer::RoadblockConnector,
        Ok(pb::MapLayer::Lane) => MapLayer::Lane,
        Ok(pb::MapLayer::LaneConnector) => MapLayer::LaneConnector,
        Ok(pb::MapLayer::Intersection) => MapLayer::Intersection,
        Ok(pb::MapLayer::CarparkArea) => MapLayer::CarparkArea,
        Ok(pb::MapLayer::Crosswalk) => MapLayer::Crosswalk,
        Ok(pb::MapLayer::Walkway) => MapLayer::Walkway,
        Ok(pb::MapLayer::StopLine) => MapLayer::StopLine,
        Ok(pb::MapLayer::Unspecified) => {
            v.push(path, "required (e.g. MAP_LAYER_LANE)");
            return None;
        }
        Err(_) => {
            v.push(path, format!("unknown layer {raw}"));
            return None;
        }
    };
    if !allowed.is_empty() && !allowed.contains(&layer) {
        v.push(path, format!("{} is not allowed here", layer.name()));
        return None;
    }
    Some(layer)
}

fn agent_type(raw: i32, path: &str, v: &mut Violations) -> Option<AgentType> {
    Some(match pb::AgentType::try_from(raw) {
        Ok(pb::AgentType::Vehicle) => AgentType::Vehicle,
        Ok(pb::AgentType::Pedestrian) => AgentType::Pedestrian,
        Ok(pb::AgentType::Bicycle) => AgentType::Bicycle,
        Ok(pb::AgentType::TrafficCone) => AgentType::TrafficCone,
        Ok(pb::AgentType::Barrier) => AgentType::Barrier,
        Ok(pb::AgentType::CzoneSign) => AgentType::CzoneSign,
        Ok(pb::AgentType::GenericObject) => AgentType::GenericObject,
        Ok(pb::AgentType::Unspecified) => {
            v.push(path, "required (e.g. AGENT_TYPE_VEHICLE)");
            return None;
        }
        Err(_) => {
            v.push(path, format!("unknown agent type {raw}"));
            return None;
        }
    })
}

fn positive(value: f64, path: String, v: &mut Violations) -> bool {
    if value.is_finite() && value > 0.0 {
        true
    } else {
        v.push(path, format!("must be a finite number > 0, got {value}"));
        false
    }
}

fn ego_state(e: &pb::EgoState, path: &str, v: &mut Violations) -> EgoState {
    let ego = EgoState {
        x: e.x,
        y: e.y,
        heading: e.heading,
        vx: e.vx,
        vy: e.vy,
        ax: e.ax,
        ay: e.ay,
        steering_angle: e.steering_angle,
        steering_rate: e.steering_rate,
        angular_velocity: e.angular_velocity,
        angular_acceleration: e.angular_acceleration,
    };
    for (name, value) in ego.named_fields() {
        v.check_finite(format!("{path}.{name}"), value);
    }
    ego
}

fn agent(a: &pb::Agent, path: &str, v: &mut Violations) -> Option<Agent> {
    let ty = agent_type(a.r#type, &format!("{path}.type"), v);
    let sizes = positive(a.length, format!("{path}.length"), v)
        & positive(a.width, format!("{path}.width"), v)
        & positive(a.height, format!("{path}.height"), v);
    if a.keyframes.len() != AGENT_KEYFRAMES {
        v.push(
            format!("{path}.keyframes"),
            format!("exactly {AGENT_KEYFRAMES} keyframes (t = 0, 0.5, ..., 5 s), got {}", a.keyframes.len()),
        );
        return None;
    }
    let mut keyframes = Vec::with_capacity(AGENT_KEYFRAMES);
    let mut ok = true;
    for (i, k) in a.keyframes.iter().enumerate() {
        if !k.observed {
            keyframes.push(None);
            continue;
        }
        let p = format!("{path}.keyframes[{i}]");
        for (name, value) in [("x", k.x), ("y", k.y), ("heading", k.heading), ("vx", k.vx), ("vy", k.vy)] {
            ok &= v.check_finite(format!("{p}.{name}"), value);
        }
        keyframes.push(Some(AgentKeyframe { x: k.x, y: k.y, heading: k.heading, vx: k.vx, vy: k.vy }));
    }
    if keyframes.iter().all(Option::is_none) {
        v.push(format!("{path}.keyframes"), "the agent is never observed");
        ok = false;
    }
    let ty = ty?;
    (sizes && ok).then(|| Agent {
        token: a.token.clone(),
        agent_type: ty,
        length: a.length,
        width: a.width,
        height: a.height,
        keyframes,
    })
}

fn lane_graph(g: &pb::LaneGraph, path: &str, v: &mut Violations) -> LaneGraph {
    let lanes = g
        .lanes
        .iter()
        .enumerate()
        .filter_map(|(i, l)| {
            let p = format!("{path}.lanes[{i}]");
            let layer = layer(l.layer, &format!("{p}.layer"), &[MapLayer::Lane, MapLayer::LaneConnector], v);
            let polygon = ring(&l.polygon, &format!("{p}.polygon"), v);
            if l.baseline_path.len() < 2 {
                v.push(format!("{p}.baseline_path"), "needs at least 2 poses");
            }
            let baseline_path = poses(&l.baseline_path, &format!("{p}.baseline_path"), v);
            if let Some(s) = l.speed_limit_mps
                && !(s.is_finite() && s >= 0.0)
            {
                v.push(format!("{p}.speed_limit_mps"), format!("must be a finite number >= 0, got {s}"));
            }
            Some(GraphLane {
                id: l.id.clone(),
                layer: layer?,
                roadblock_id: l.roadblock_id.clone(),
                speed_limit_mps: l.speed_limit_mps,
                polygon,
                baseline_path,
                incoming: l.incoming.clone(),
                outgoing: l.outgoing.clone(),
            })
        })
        .collect();
    let roadblocks = g
        .roadblocks
        .iter()
        .enumerate()
        .filter_map(|(i, r)| {
            let p = format!("{path}.roadblocks[{i}]");
            let layer = layer(r.layer, &format!("{p}.layer"), &[MapLayer::Roadblock, MapLayer::RoadblockConnector], v);
            Some(GraphRoadblock {
                id: r.id.clone(),
                layer: layer?,
                polygon: ring(&r.polygon, &format!("{p}.polygon"), v),
                lane_ids: r.lane_ids.clone(),
                incoming: r.incoming.clone(),
                outgoing: r.outgoing.clone(),
            })
        })
        .collect();
    let areas = |list: &[pb::GraphArea], name: &str, v: &mut Violations| -> Vec<GraphArea> {
        list.iter()
            .enumerate()
            .map(|(i, a)| GraphArea {
                id: a.id.clone(),
                polygon: ring(&a.polygon, &format!("{path}.{name}[{i}].polygon"), v),
            })
            .collect()
    };
    LaneGraph {
        lanes,
        roadblocks,
        intersections: areas(&g.intersections, "intersections", v),
        carpark_areas: areas(&g.carpark_areas, "carpark_areas", v),
    }
}

/// Validates and converts a scoring context found at `path` (e.g. `scene.scoring`).
pub fn scoring_context(
    s: &pb::ScoringContext,
    path: &str,
    limits: &Limits,
    v: &mut Violations,
) -> Option<ScoringScene> {
    let before = v.0.len();
    let ego = match s.ego_state.as_ref() {
        Some(e) => ego_state(e, &format!("{path}.ego_state"), v),
        None => {
            v.push(format!("{path}.ego_state"), "required");
            EgoState::default()
        }
    };
    if s.polygons.len() > limits.max_polygons {
        v.push(
            format!("{path}.polygons"),
            format!("at most {} polygons, got {}", limits.max_polygons, s.polygons.len()),
        );
    }
    let polygons: Vec<MapPolygon> = s
        .polygons
        .iter()
        .take(limits.max_polygons)
        .enumerate()
        .filter_map(|(i, p)| {
            let pp = format!("{path}.polygons[{i}]");
            let layer = layer(p.layer, &format!("{pp}.layer"), &[], v);
            let exterior = ring(&p.exterior, &format!("{pp}.exterior"), v);
            Some(MapPolygon { token: p.token.clone(), layer: layer?, exterior })
        })
        .collect();
    let graph = s.lane_graph.as_ref().map(|g| lane_graph(g, &format!("{path}.lane_graph"), v));
    let route = match s.route.as_ref() {
        Some(r) => {
            let rp = format!("{path}.route");
            let derivable = graph.is_some() && !r.roadblock_ids.is_empty();
            if r.centerline.len() < 2 && !derivable {
                v.push(
                    format!("{rp}.centerline"),
                    format!(
                        "needs at least 2 poses (or lane_graph with route.roadblock_ids), got {}",
                        r.centerline.len()
                    ),
                );
            }
            if let Some(limit) = r.speed_limit_mps
                && !(limit.is_finite() && limit > 0.0)
            {
                v.push(format!("{rp}.speed_limit_mps"), format!("must be a finite number > 0, got {limit}"));
            }
            Route {
                centerline: poses(&r.centerline, &format!("{rp}.centerline"), v),
                route_lane_ids: r.route_lane_ids.clone(),
                speed_limit_mps: r.speed_limit_mps,
                roadblock_ids: r.roadblock_ids.clone(),
            }
        }
        None => {
            v.push(format!("{path}.route"), "required");
            Route::default()
        }
    };
    if s.agents.len() > limits.max_agents {
        v.push(format!("{path}.agents"), format!("at most {} agents, got {}", limits.max_agents, s.agents.len()));
    }
    let agents: Vec<Agent> = s
        .agents
        .iter()
        .take(limits.max_agents)
        .enumerate()
        .filter_map(|(i, a)| agent(a, &format!("{path}.agents[{i}]"), v))
        .collect();
    let reference = s.reference.as_ref().map(|r| {
        let rp = format!("{path}.reference.states");
        if r.states.len() != REFERENCE_STATES {
            v.push(&rp, format!("exactly {REFERENCE_STATES} states (t = 0, 0.1, ..., 4 s), got {}", r.states.len()));
        }
        let states = r
            .states
            .iter()
            .enumerate()
            .filter_map(|(i, st)| {
                let p = format!("{rp}[{i}]");
                let ok = v.check_finite(format!("{p}.t"), st.t)
                    & v.check_finite(format!("{p}.x"), st.x)
                    & v.check_finite(format!("{p}.y"), st.y)
                    & v.check_finite(format!("{p}.heading"), st.heading);
                ok.then_some([st.t, st.x, st.y, st.heading])
            })
            .collect();
        ReferenceTrajectory { states, replace_first_with_ego: !r.keep_first_state }
    });
    (v.0.len() == before).then_some(ScoringScene {
        ego,
        polygons,
        lane_graph: graph,
        route,
        agents,
        reference,
        epdms: Default::default(),
    })
}

/// Validates a plan found at `path`: exactly [`PLAN_POSES`] finite poses.
pub fn trajectory(t: &pb::Trajectory, path: &str, v: &mut Violations) -> Option<Trajectory> {
    let pp = format!("{path}.poses");
    if t.poses.len() != PLAN_POSES {
        v.push(&pp, format!("exactly {PLAN_POSES} poses (t = 0.5, ..., 4 s), got {}", t.poses.len()));
        return None;
    }
    let before = v.0.len();
    let poses = poses(&t.poses, &pp, v);
    (v.0.len() == before).then_some(Trajectory { poses })
}

/// The wire form of a plan.
pub fn trajectory_to_pb(t: &Trajectory) -> pb::Trajectory {
    pb::Trajectory { poses: t.poses.iter().map(|p| pb::Pose2 { x: p[0], y: p[1], heading: p[2] }).collect() }
}

// Domain → wire, for clients built on this crate (loadgen, examples, tests): the inverse of the checks above.

fn point_pb(p: &[f64; 2]) -> pb::Point2 {
    pb::Point2 { x: p[0], y: p[1] }
}

fn pose_pb(p: &Pose) -> pb::Pose2 {
    pb::Pose2 { x: p[0], y: p[1], heading: p[2] }
}

fn layer_pb(l: MapLayer) -> pb::MapLayer {
    match l {
        MapLayer::Roadblock => pb::MapLayer::Roadblock,
        MapLayer::RoadblockConnector => pb::MapLayer::RoadblockConnector,
        MapLayer::Lane => pb::MapLayer::Lane,
        MapLayer::LaneConnector => pb::MapLayer::LaneConnector,
        MapLayer::Intersection => pb::MapLayer::Intersection,
        MapLayer::CarparkArea => pb::MapLayer::CarparkArea,
        MapLayer::Crosswalk => pb::MapLayer::Crosswalk,
        MapLayer::Walkway => pb::MapLayer::Walkway,
        MapLayer::StopLine => pb::MapLayer::StopLine,
    }
}

fn agent_type_pb(t: AgentType) -> pb::AgentType {
    match t {
        AgentType::Vehicle => pb::AgentType::Vehicle,
        AgentType::Pedestrian => pb::AgentType::Pedestrian,
        AgentType::Bicycle => pb::AgentType::Bicycle,
        AgentType::TrafficCone => pb::AgentType::TrafficCone,
        AgentType::Barrier => pb::AgentType::Barrier,
        AgentType::CzoneSign => pb::AgentType::CzoneSign,
        AgentType::GenericObject => pb::AgentType::GenericObject,
    }
}

/// The wire form of a scoring context.
pub fn scoring_to_pb(s: &ScoringScene) -> pb::ScoringContext {
    let e = &s.ego;
    pb::ScoringContext {
        ego_state: Some(pb::EgoState {
            x: e.x,
            y: e.y,
            heading: e.heading,
            vx: e.vx,
            vy: e.vy,
            ax: e.ax,
            ay: e.ay,
            steering_angle: e.steering_angle,
            steering_rate: e.steering_rate,
            angular_velocity: e.angular_velocity,
            angular_acceleration: e.angular_acceleration,
        }),
        polygons: s
            .polygons
            .iter()
            .map(|p| pb::MapPolygon {
                token: p.token.clone(),
                layer: layer_pb(p.layer) as i32,
                exterior: p.exterior.iter().map(point_pb).collect(),
            })
            .collect(),
        route: Some(pb::Route {
            centerline: s.route.centerline.iter().map(pose_pb).collect(),
            route_lane_ids: s.route.route_lane_ids.clone(),
            speed_limit_mps: s.route.speed_limit_mps,
            roadblock_ids: s.route.roadblock_ids.clone(),
        }),
        agents: s
            .agents
            .iter()
            .map(|a| pb::Agent {
                token: a.token.clone(),
                r#type: agent_type_pb(a.agent_type) as i32,
                length: a.length,
                width: a.width,
                height: a.height,
                keyframes: a
                    .keyframes
                    .iter()
                    .map(|k| match k {
                        Some(k) => {
                            pb::AgentKeyframe { observed: true, x: k.x, y: k.y, heading: k.heading, vx: k.vx, vy: k.vy }
                        }
                        None => pb::AgentKeyframe::default(),
                    })
                    .collect(),
            })
            .collect(),
        reference: s.reference.as_ref().map(|r| pb::ReferenceTrajectory {
            states: r.states.iter().map(|s| pb::TimedPose { t: s[0], x: s[1], y: s[2], heading: s[3] }).collect(),
            keep_first_state: !r.replace_first_with_ego,
        }),
        lane_graph: s.lane_graph.as_ref().map(|g| pb::LaneGraph {
            lanes: g
                .lanes
                .iter()
                .map(|l| pb::GraphLane {
                    id: l.id.clone(),
                    layer: layer_pb(l.layer) as i32,
                    roadblock_id: l.roadblock_id.clone(),
                    speed_limit_mps: l.speed_limit_mps,
                    polygon: l.polygon.iter().map(point_pb).collect(),
                    baseline_path: l.baseline_path.iter().map(pose_pb).collect(),
                    incoming: l.incoming.clone(),
                    outgoing: l.outgoing.clone(),
                })
                .collect(),
            roadblocks: g
                .roadblocks
                .iter()
                .map(|r| pb::GraphRoadblock {
                    id: r.id.clone(),
                    layer: layer_pb(r.layer) as i32,
                    polygon: r.polygon.iter().map(point_pb).collect(),
                    lane_ids: r.lane_ids.clone(),
                    incoming: r.incoming.clone(),
                    outgoing: r.outgoing.clone(),
                })
                .collect(),
            intersections: g
                .intersections
                .iter()
                .map(|a| pb::GraphArea { id: a.id.clone(), polygon: a.polygon.iter().map(point_pb).collect() })
                .collect(),
            carpark_areas: g
                .carpark_areas
                .iter()
                .map(|a| pb::GraphArea { id: a.id.clone(), polygon: a.polygon.iter().map(point_pb).collect() })
                .collect(),
        }),
    }
}

fn camera_pb(c: CameraId) -> pb::CameraId {
    match c {
        CameraId::F0 => pb::CameraId::CamF0,
        CameraId::L0 => pb::CameraId::CamL0,
        CameraId::R0 => pb::CameraId::CamR0,
        CameraId::L1 => pb::CameraId::CamL1,
        CameraId::R1 => pb::CameraId::CamR1,
        CameraId::L2 => pb::CameraId::CamL2,
        CameraId::R2 => pb::CameraId::CamR2,
        CameraId::B0 => pb::CameraId::CamB0,
    }
}

/// The wire form of the sensor part of a scene (cameras, LiDAR, ego status).
pub fn sensors_to_pb(s: &SensorScene) -> (pb::EgoStatus, Vec<pb::CameraImage>, Option<pb::LidarPointCloud>) {
    let command = match s.status.command {
        DrivingCommand::Left => pb::DrivingCommand::Left,
        DrivingCommand::Straight => pb::DrivingCommand::Straight,
        DrivingCommand::Right => pb::DrivingCommand::Right,
        DrivingCommand::Unknown => pb::DrivingCommand::Unknown,
    };
    let ego = pb::EgoStatus {
        velocity: Some(pb::Vector2 { x: f64::from(s.status.velocity[0]), y: f64::from(s.status.velocity[1]) }),
        acceleration: Some(pb::Vector2 {
            x: f64::from(s.status.acceleration[0]),
            y: f64::from(s.status.acceleration[1]),
        }),
        driving_command: command as i32,
    };
    let cameras = s
        .cameras
        .iter()
        .map(|c| pb::CameraImage {
            camera: camera_pb(c.camera) as i32,
            encoding: match c.encoding {
                ImageEncoding::Jpeg => pb::ImageEncoding::Jpeg,
                ImageEncoding::Png => pb::ImageEncoding::Png,
                ImageEncoding::RawRgb8 => pb::ImageEncoding::RawRgb8,
            } as i32,
            data: c.data.clone(),
            width: c.width,
            height: c.height,
        })
        .collect();
    let lidar = s.lidar.as_ref().map(|l| {
        let mut layout = vec![pb::LidarChannel::Other as i32; l.stride_floats];
        for (slot, ch) in l.xyz_offsets.iter().zip([pb::LidarChannel::X, pb::LidarChannel::Y, pb::LidarChannel::Z]) {
            if let Some(x) = layout.get_mut(*slot) {
                *x = ch as i32;
            }
        }
        pb::LidarPointCloud { points: l.data.clone(), num_points: l.num_points() as u32, layout }
    });
    (ego, cameras, lidar)
}
