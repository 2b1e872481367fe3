//! Wire messages → validated domain types. Every check reports a [`FieldViolation`] with the proto field path
//! and validation goes on after a failure, so a client sees every problem of a request at once.
//!
//! Structural checks live here (presence, enum values, counts, sizes, finite numbers). Checks that need the
//! content decoded (a JPEG that does not decode) belong to the feature builder, and geometric ones to the
//! scorer; both report the same violation shape.

use std::{collections::HashSet, time::Duration};

use super::{
    enums::{self, IfUnspecified},
    pb,
};
use crate::pdm::{Metric, epdms::NavsimVersion};
use crate::planner::PlannerNeeds;
use crate::scene::{
    Violations,
    context::{
        AGENT_KEYFRAMES, Agent, AgentKeyframe, AgentType, EgoState, EpdmsInputs, FrameId, GraphArea, GraphLane,
        GraphRoadblock, LaneGraph, MapLayer, MapPolygon, PLAN_POSES, PastEgoState, Pose, PreviousFrame,
        ReferenceTrajectory, Route, SceneType, ScoringScene, TRAFFIC_LIGHT_KEYFRAMES, TrafficLightStatus, Trajectory,
    },
    sensors::{CameraId, CameraImage, DrivingCommand, EgoStatus, ImageEncoding, LidarPointCloud, SensorScene},
    validation::ranges,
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
    /// Most items in one ScoreBatch.
    pub max_batch_items: usize,
    /// Most vertices of one polygon (map polygons and the lane graph's).
    pub max_polygon_vertices: usize,
    /// Most lanes, roadblocks and areas of a lane graph, together.
    pub max_lane_graph_items: usize,
    /// Most poses of the route centerline and of each lane's baseline path.
    pub max_path_points: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_lidar_points: crate::features::DEFAULT_MAX_LIDAR_POINTS,
            max_cameras: 8,
            max_image_pixels: crate::features::DEFAULT_MAX_IMAGE_PIXELS,
            max_agents: 2_000,
            max_polygons: 20_000,
            max_batch_items: 256,
            max_polygon_vertices: 10_000,
            max_lane_graph_items: 20_000,
            max_path_points: 100_000,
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
    /// The metric to score with.
    pub metric: Metric,
    /// With EPDMS: the previous frame, for two-frame extended comfort.
    pub previous_frame: Option<PreviousFrame>,
    /// Whether missing cameras may be zero-filled.
    pub allow_missing_cameras: bool,
    /// Whether to draw the scene and the plan (`PlanResponse.render_png`).
    pub render: bool,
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
    /// The metric to score with.
    pub metric: Metric,
    /// With EPDMS: the previous frame, for two-frame extended comfort.
    pub previous_frame: Option<PreviousFrame>,
    /// The request's own deadline, if it set one.
    pub timeout: Option<Duration>,
}

/// A score-batch request whose envelope passed validation; each item is valid or carries its violations
/// (paths from the request root, `items[3].scene.scoring...`).
#[derive(Debug, Clone)]
pub struct ValidScoreBatchRequest {
    /// The client's id, or a fresh one.
    pub request_id: String,
    /// The frames, in request order.
    pub items: Vec<Result<(ScoringScene, Trajectory), Vec<crate::scene::FieldViolation>>>,
    /// The metric to score with.
    pub metric: Metric,
    /// The request's own deadline, if it set one.
    pub timeout: Option<Duration>,
}

/// The metric a request chose (`metric` and `navsim_version` at `path`).
fn metric(raw_metric: i32, raw_version: i32, path: &str, v: &mut Violations) -> Metric {
    let version = enums::read::<pb::NavsimVersion, _>(
        raw_version,
        &format!("{path}navsim_version"),
        IfUnspecified::Default(NavsimVersion::V2_2),
        v,
    )
    .unwrap_or_default();
    // not one-to-one (EPDMS carries its NAVSIM version), so not an `enums` pair
    match pb::ScoreMetric::try_from(raw_metric) {
        Ok(pb::ScoreMetric::Unspecified | pb::ScoreMetric::Pdms) => Metric::Pdms,
        Ok(pb::ScoreMetric::Epdms) => Metric::Epdms(version),
        Err(_) => {
            v.push(format!("{path}metric"), format!("unknown metric {raw_metric}"));
            Metric::Pdms
        }
    }
}

/// The previous frame at `path` (only read with EPDMS).
fn previous_frame(p: &pb::PreviousFrame, path: &str, v: &mut Violations) -> Option<PreviousFrame> {
    let before = v.0.len();
    let ego = match p.ego_state.as_ref() {
        Some(e) => ego_state(e, &format!("{path}.ego_state"), v),
        None => {
            v.push(format!("{path}.ego_state"), "required");
            EgoState::default()
        }
    };
    let trajectory = match p.trajectory.as_ref() {
        Some(t) => trajectory(t, &format!("{path}.trajectory"), v),
        None => {
            v.push(format!("{path}.trajectory"), "required");
            None
        }
    };
    v.check_finite(format!("{path}.start_time_s"), p.start_time_s);
    let trajectory = trajectory?;
    (v.0.len() == before).then_some(PreviousFrame { ego, trajectory, start_time_s: p.start_time_s })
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
    let chosen = metric(options.metric, options.navsim_version, "options.", &mut v);
    let previous = match (&chosen, options.previous_frame.as_ref()) {
        (Metric::Epdms(_), Some(p)) => previous_frame(p, "options.previous_frame", &mut v),
        (Metric::Pdms, Some(_)) => {
            v.push("options.previous_frame", "only read with metric SCORE_METRIC_EPDMS");
            None
        }
        _ => None,
    };
    if !v.is_empty() {
        return Err(v.0);
    }
    Ok(ValidPlanRequest {
        request_id: request_id_or_new(req.request_id),
        scene_id: scene.scene_id,
        planner,
        score: options.score,
        metric: chosen,
        previous_frame: previous,
        allow_missing_cameras: options.allow_missing_cameras,
        render: options.render,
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
    let chosen = metric(req.metric, req.navsim_version, "", &mut v);
    let previous = match (&chosen, req.previous_frame.as_ref()) {
        (Metric::Epdms(_), Some(p)) => previous_frame(p, "previous_frame", &mut v),
        (Metric::Pdms, Some(_)) => {
            v.push("previous_frame", "only read with metric SCORE_METRIC_EPDMS");
            None
        }
        _ => None,
    };
    match (scoring, trajectory, v.is_empty()) {
        (Some(scoring), Some(trajectory), true) => Ok(ValidScoreRequest {
            request_id: request_id_or_new(req.request_id),
            scoring,
            trajectory,
            metric: chosen,
            previous_frame: previous,
            timeout: timeout(req.timeout_ms),
        }),
        _ => Err(v.0),
    }
}

/// Validates a score-batch request: the envelope (id, item count, metric) as a whole, each item on its own.
pub fn score_batch_request(
    req: pb::ScoreBatchRequest,
    limits: &Limits,
) -> Result<ValidScoreBatchRequest, Vec<crate::scene::FieldViolation>> {
    let mut v = Violations::new();
    if req.request_id.len() > 256 {
        v.push("request_id", "must be at most 256 bytes");
    }
    if req.items.is_empty() {
        v.push("items", "at least one item");
    }
    if req.items.len() > limits.max_batch_items {
        v.push("items", format!("at most {} items, got {}", limits.max_batch_items, req.items.len()));
    }
    let chosen = metric(req.metric, req.navsim_version, "", &mut v);
    if !v.is_empty() {
        return Err(v.0);
    }
    let items = req
        .items
        .iter()
        .enumerate()
        .map(|(i, item)| {
            let mut iv = Violations::new();
            let path = format!("items[{i}]");
            let scoring = match item.scene.as_ref().map(|s| s.scoring.as_ref()) {
                None => {
                    iv.push(format!("{path}.scene"), "required");
                    None
                }
                Some(None) => {
                    iv.push(format!("{path}.scene.scoring"), "required");
                    None
                }
                Some(Some(s)) => scoring_context(s, &format!("{path}.scene.scoring"), limits, &mut iv),
            };
            let plan = match item.trajectory.as_ref() {
                Some(t) => trajectory(t, &format!("{path}.trajectory"), &mut iv),
                None => {
                    iv.push(format!("{path}.trajectory"), "required");
                    None
                }
            };
            match (scoring, plan, iv.is_empty()) {
                (Some(s), Some(t), true) => Ok((s, t)),
                _ => Err(iv.0),
            }
        })
        .collect();
    Ok(ValidScoreBatchRequest {
        request_id: request_id_or_new(req.request_id),
        items,
        metric: chosen,
        timeout: timeout(req.timeout_ms),
    })
}

/// A vector the network reads as f32: finite and within ±`max` (so narrowing and the arithmetic after it stay
/// finite).
fn bounded2(vec: Option<&pb::Vector2>, path: &str, max: f64, v: &mut Violations) -> Option<[f32; 2]> {
    let Some(vec) = vec else {
        v.push(path, "required");
        return None;
    };
    let ok = v.check_range(format!("{path}.x"), vec.x, max) & v.check_range(format!("{path}.y"), vec.y, max);
    ok.then_some([vec.x as f32, vec.y as f32])
}

fn ego_status(ego: Option<&pb::EgoStatus>, path: &str, v: &mut Violations) -> Option<EgoStatus> {
    let Some(ego) = ego else {
        v.push(path, "required (velocity, acceleration and driving_command)");
        return None;
    };
    let velocity = bounded2(ego.velocity.as_ref(), &format!("{path}.velocity"), ranges::MAX_SPEED_MPS, v);
    let acceleration = bounded2(ego.acceleration.as_ref(), &format!("{path}.acceleration"), ranges::MAX_ACCEL_MPS2, v);
    let command = enums::read::<pb::DrivingCommand, DrivingCommand>(
        ego.driving_command,
        &format!("{path}.driving_command"),
        IfUnspecified::Required("LEFT, STRAIGHT, RIGHT, or UNKNOWN when there is none"),
        v,
    );
    Some(EgoStatus { command: command?, velocity: velocity?, acceleration: acceleration? })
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
        let camera_path = format!("{path}.camera");
        let id = enums::read::<pb::CameraId, CameraId>(
            c.camera,
            &camera_path,
            IfUnspecified::Required("e.g. CAMERA_ID_CAM_F0"),
            v,
        );
        if let Some(id) = id
            && !seen.insert(id)
        {
            v.push(camera_path, format!("{} appears more than once", id.name()));
        }
        let encoding = enums::read::<pb::ImageEncoding, ImageEncoding>(
            c.encoding,
            &format!("{path}.encoding"),
            IfUnspecified::Required("JPEG, PNG or RAW_RGB8"),
            v,
        );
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

/// Poses at `path`, at most `max` of them.
fn bounded_poses(ps: &[pb::Pose2], path: &str, max: usize, v: &mut Violations) -> Vec<Pose> {
    if ps.len() > max {
        v.push(path, format!("at most {max} poses, got {}", ps.len()));
        return Vec::new();
    }
    poses(ps, path, v)
}

fn poses(ps: &[pb::Pose2], path: &str, v: &mut Violations) -> Vec<Pose> {
    ps.iter().enumerate().filter_map(|(i, p)| pose(p, &format!("{path}[{i}]"), v)).collect()
}

fn ring(points: &[pb::Point2], path: &str, max: usize, v: &mut Violations) -> Vec<[f64; 2]> {
    if points.len() < 3 {
        v.push(path, format!("a polygon needs at least 3 points, got {}", points.len()));
    }
    if points.len() > max {
        v.push(path, format!("at most {max} vertices, got {}", points.len()));
        return Vec::new();
    }
    let mut out = Vec::with_capacity(points.len());
    for (i, p) in points.iter().enumerate() {
        if !(p.x.is_finite() && p.y.is_finite()) {
            // the first bad vertex is named; the ring is refused as a whole
            v.check_finite(format!("{path}[{i}].x"), p.x);
            v.check_finite(format!("{path}[{i}].y"), p.y);
            return out;
        }
        out.push([p.x, p.y]);
    }
    out
}

fn layer(raw: i32, path: &str, allowed: &[MapLayer], v: &mut Violations) -> Option<MapLayer> {
    let layer = enums::read::<pb::MapLayer, MapLayer>(raw, path, IfUnspecified::Required("e.g. MAP_LAYER_LANE"), v)?;
    if !allowed.is_empty() && !allowed.contains(&layer) {
        v.push(path, format!("{} is not allowed here", layer.name()));
        return None;
    }
    Some(layer)
}

fn agent_type(raw: i32, path: &str, v: &mut Violations) -> Option<AgentType> {
    enums::read::<pb::AgentType, AgentType>(raw, path, IfUnspecified::Required("e.g. AGENT_TYPE_VEHICLE"), v)
}

/// Heights: 0 means unknown (NAVSIM's scorer does not read them), as the scorer's validator has it.
fn non_negative(value: f64, path: String, v: &mut Violations) -> bool {
    if value.is_finite() && value >= 0.0 {
        true
    } else {
        v.push(path, format!("must be a finite number >= 0, got {value}"));
        false
    }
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
        & non_negative(a.height, format!("{path}.height"), v);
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

fn lane_graph(g: &pb::LaneGraph, path: &str, limits: &Limits, v: &mut Violations) -> LaneGraph {
    let items = g.lanes.len() + g.roadblocks.len() + g.intersections.len() + g.carpark_areas.len();
    if items > limits.max_lane_graph_items {
        v.push(
            path,
            format!("at most {} lanes, roadblocks and areas together, got {items}", limits.max_lane_graph_items),
        );
        return LaneGraph::default();
    }
    let mv = limits.max_polygon_vertices;
    let lanes = g
        .lanes
        .iter()
        .enumerate()
        .filter_map(|(i, l)| {
            let p = format!("{path}.lanes[{i}]");
            let layer = layer(l.layer, &format!("{p}.layer"), &[MapLayer::Lane, MapLayer::LaneConnector], v);
            let polygon = ring(&l.polygon, &format!("{p}.polygon"), mv, v);
            if l.baseline_path.len() < 2 {
                v.push(format!("{p}.baseline_path"), "needs at least 2 poses");
            }
            let baseline_path =
                bounded_poses(&l.baseline_path, &format!("{p}.baseline_path"), limits.max_path_points, v);
            if let Some(s) = l.speed_limit_mps
                && !(s.is_finite() && s > 0.0)
            {
                v.push(format!("{p}.speed_limit_mps"), format!("must be a finite number > 0, got {s}"));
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
                polygon: ring(&r.polygon, &format!("{p}.polygon"), mv, v),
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
                polygon: ring(&a.polygon, &format!("{path}.{name}[{i}].polygon"), mv, v),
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
            let exterior = ring(&p.exterior, &format!("{pp}.exterior"), limits.max_polygon_vertices, v);
            Some(MapPolygon { token: p.token.clone(), layer: layer?, exterior })
        })
        .collect();
    let graph = s.lane_graph.as_ref().map(|g| lane_graph(g, &format!("{path}.lane_graph"), limits, v));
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
            // ids are matched against every polygon: bound them like the graph they name
            for (name, ids) in [("route_lane_ids", &r.route_lane_ids), ("roadblock_ids", &r.roadblock_ids)] {
                if ids.len() > limits.max_lane_graph_items {
                    v.push(
                        format!("{rp}.{name}"),
                        format!("at most {} ids, got {}", limits.max_lane_graph_items, ids.len()),
                    );
                }
            }
            Route {
                centerline: bounded_poses(&r.centerline, &format!("{rp}.centerline"), limits.max_path_points, v),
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
    let epdms = s.epdms.as_ref().map(|e| epdms_context(e, &format!("{path}.epdms"), v)).unwrap_or_default();
    (v.0.len() == before).then_some(ScoringScene { ego, polygons, lane_graph: graph, route, agents, reference, epdms })
}

/// Most past states accepted (NAVSIM sends 3; the history is sampled every 0.1 s from the oldest).
const MAX_PAST_STATES: usize = 64;
/// Oldest past state accepted (s before t = 0).
const MAX_HISTORY_S: f64 = 10.0;
/// Most traffic lights per keyframe.
const MAX_LIGHTS_PER_KEYFRAME: usize = 1_000;

fn epdms_context(e: &pb::EpdmsContext, path: &str, v: &mut Violations) -> EpdmsInputs {
    let scene_type = enums::read::<pb::SceneType, SceneType>(
        e.scene_type,
        &format!("{path}.scene_type"),
        IfUnspecified::Default(SceneType::Original),
        v,
    )
    .unwrap_or_default();
    if e.past_states.len() > MAX_PAST_STATES {
        v.push(format!("{path}.past_states"), format!("at most {MAX_PAST_STATES}, got {}", e.past_states.len()));
    }
    let past_states: Vec<PastEgoState> = e
        .past_states
        .iter()
        .take(MAX_PAST_STATES)
        .enumerate()
        .map(|(i, p)| {
            let pp = format!("{path}.past_states[{i}]");
            for (name, x) in [
                ("t", p.t),
                ("x", p.x),
                ("y", p.y),
                ("heading", p.heading),
                ("vx", p.vx),
                ("vy", p.vy),
                ("ax", p.ax),
                ("ay", p.ay),
            ] {
                v.check_finite(format!("{pp}.{name}"), x);
            }
            if p.t.is_finite() && p.t < -MAX_HISTORY_S {
                v.push(format!("{pp}.t"), format!("at most {MAX_HISTORY_S} s before t = 0, got {}", p.t));
            }
            PastEgoState { t: p.t, x: p.x, y: p.y, heading: p.heading, vx: p.vx, vy: p.vy, ax: p.ax, ay: p.ay }
        })
        .collect();
    let human_trajectory =
        e.human_trajectory.as_ref().and_then(|t| trajectory(t, &format!("{path}.human_trajectory"), v));
    if e.traffic_lights.len() > TRAFFIC_LIGHT_KEYFRAMES {
        v.push(
            format!("{path}.traffic_lights"),
            format!(
                "at most {TRAFFIC_LIGHT_KEYFRAMES} keyframes (t = 0, 0.5, ..., 4 s), got {}",
                e.traffic_lights.len()
            ),
        );
    }
    let traffic_lights = e
        .traffic_lights
        .iter()
        .take(TRAFFIC_LIGHT_KEYFRAMES)
        .enumerate()
        .map(|(k, f)| {
            if f.lights.len() > MAX_LIGHTS_PER_KEYFRAME {
                v.push(
                    format!("{path}.traffic_lights[{k}].lights"),
                    format!("at most {MAX_LIGHTS_PER_KEYFRAME}, got {}", f.lights.len()),
                );
            }
            f.lights
                .iter()
                .take(MAX_LIGHTS_PER_KEYFRAME)
                .map(|l| TrafficLightStatus { lane_connector_id: l.lane_connector_id.clone(), is_red: l.is_red })
                .collect()
        })
        .collect();
    let has_frame = !e.log_name.is_empty() || e.start_time_s != 0.0;
    if has_frame {
        v.check_finite(format!("{path}.start_time_s"), e.start_time_s);
    }
    let frame =
        has_frame.then(|| FrameId { token: String::new(), log_name: e.log_name.clone(), start_time_s: e.start_time_s });
    EpdmsInputs { scene_type, past_states, human_trajectory, traffic_lights, frame }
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

fn epdms_to_pb(e: &EpdmsInputs) -> Option<pb::EpdmsContext> {
    if *e == EpdmsInputs::default() {
        return None;
    }
    Some(pb::EpdmsContext {
        scene_type: enums::raw::<pb::SceneType, _>(e.scene_type),
        past_states: e
            .past_states
            .iter()
            .map(|p| pb::PastEgoState {
                t: p.t,
                x: p.x,
                y: p.y,
                heading: p.heading,
                vx: p.vx,
                vy: p.vy,
                ax: p.ax,
                ay: p.ay,
            })
            .collect(),
        human_trajectory: e.human_trajectory.as_ref().map(trajectory_to_pb),
        traffic_lights: e
            .traffic_lights
            .iter()
            .map(|f| pb::TrafficLightKeyframe {
                lights: f
                    .iter()
                    .map(|l| pb::TrafficLightStatus {
                        lane_connector_id: l.lane_connector_id.clone(),
                        is_red: l.is_red,
                    })
                    .collect(),
            })
            .collect(),
        log_name: e.frame.as_ref().map(|f| f.log_name.clone()).unwrap_or_default(),
        start_time_s: e.frame.as_ref().map_or(0.0, |f| f.start_time_s),
    })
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
                layer: enums::raw::<pb::MapLayer, _>(p.layer),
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
                r#type: enums::raw::<pb::AgentType, _>(a.agent_type),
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
        epdms: epdms_to_pb(&s.epdms),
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
                    layer: enums::raw::<pb::MapLayer, _>(l.layer),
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
                    layer: enums::raw::<pb::MapLayer, _>(r.layer),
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

/// The wire form of the sensor part of a scene (cameras, LiDAR, ego status).
pub fn sensors_to_pb(s: &SensorScene) -> (pb::EgoStatus, Vec<pb::CameraImage>, Option<pb::LidarPointCloud>) {
    let ego = pb::EgoStatus {
        velocity: Some(pb::Vector2 { x: f64::from(s.status.velocity[0]), y: f64::from(s.status.velocity[1]) }),
        acceleration: Some(pb::Vector2 {
            x: f64::from(s.status.acceleration[0]),
            y: f64::from(s.status.acceleration[1]),
        }),
        driving_command: enums::raw::<pb::DrivingCommand, _>(s.status.command),
    };
    let cameras = s
        .cameras
        .iter()
        .map(|c| pb::CameraImage {
            camera: enums::raw::<pb::CameraId, _>(c.camera),
            encoding: enums::raw::<pb::ImageEncoding, _>(c.encoding),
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
