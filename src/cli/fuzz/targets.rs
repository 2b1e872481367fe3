//! The fuzz targets: every decoder a client reaches, followed by what the service does with what decodes.
//! Each takes arbitrary bytes, must not panic, and returns how deep the input got ([`Depth`]), which the
//! runner uses to keep inputs that reach further. The cargo-fuzz targets in `fuzz/` call the same functions.

use std::time::{Duration, Instant};

use bytes::Bytes;
use prost::Message;

use crate::{
    api::{Limits, convert, json, pb},
    features::{FeatureConfig, camera, lidar},
    pdm,
    planner::PlannerNeeds,
    render,
    scene::{
        Violations,
        context::{ScoringScene, Trajectory},
        sensors::{CameraId, CameraImage, ImageEncoding, LidarPointCloud, SensorScene},
    },
    serve::service::score,
};

/// How far an input got.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Depth {
    /// Refused by the decoder.
    Undecoded = 0,
    /// Decoded, refused by validation.
    Decoded = 1,
    /// Valid, and run through the work behind it (features, scoring, planning).
    Used = 2,
}

/// Each long computation stops here (PDM-Closed's route search checks it), so one input cannot hang the run.
const WORK_BUDGET: Duration = Duration::from_secs(2);

/// Every planner exists and needs everything, so validation checks everything.
fn resolve(_name: &str) -> Result<(String, PlannerNeeds), String> {
    Ok(("fuzz".into(), PlannerNeeds { sensors: true, scoring: false, lidar_ground_plane: false }))
}

/// A straight plan at the ego's speed: what a planner might answer, for scoring.
fn straight_plan(scene: &ScoringScene) -> Trajectory {
    let v = scene.ego.vx.clamp(0.0, 40.0);
    Trajectory { poses: (1..=8).map(|i| [v * 0.5 * i as f64, 0.0, 0.0]).collect() }
}

fn score_scene(scene: &ScoringScene, plan: &Trajectory) {
    if pdm::validate::validate(scene, Some(plan)).is_empty() {
        let _ = pdm::closed::budget::within(Instant::now() + WORK_BUDGET, || pdm::score(scene, plan));
    }
}

fn sensors(s: &SensorScene) {
    let cfg = FeatureConfig::default();
    for img in &s.cameras {
        let _ = camera::decode_image(img, cfg.max_image_pixels);
    }
    if let Some(l) = &s.lidar {
        let _ = lidar::lidar_feature(l, &cfg, &mut Violations::new());
    }
}

fn plan(req: pb::PlanRequest) -> Depth {
    let Ok(valid) = convert::plan_request(req, &Limits::default(), resolve) else { return Depth::Decoded };
    sensors(&valid.sensors);
    let plan = valid.scoring.as_ref().map(straight_plan);
    if let (Some(scene), Some(plan)) = (&valid.scoring, &plan) {
        score_scene(scene, plan);
    }
    // the picture, as `options.render` asks the service for it (the map, LiDAR and plan; no cameras: their
    // decoding is fuzzed above)
    if valid.render {
        let drawing = render::Drawing {
            scene: valid.scoring.as_ref(),
            lidar: valid.sensors.lidar.as_ref(),
            plan: plan.as_ref().map(|p| p.poses.as_slice()),
            ..Default::default()
        };
        let _ = pdm::closed::budget::within(Instant::now() + WORK_BUDGET, || render::png(&drawing));
    }
    Depth::Used
}

/// `PlanRequest` as protobuf bytes (gRPC).
pub fn plan_proto(data: &[u8]) -> Depth {
    match pb::PlanRequest::decode(data) {
        Ok(req) => plan(req),
        Err(_) => Depth::Undecoded,
    }
}

/// `PlanRequest` as proto3 JSON (REST).
pub fn plan_json(data: &[u8]) -> Depth {
    match json::parse::<pb::PlanRequest>(data) {
        Ok(req) => plan(req),
        Err(_) => Depth::Undecoded,
    }
}

/// `ScoreRequest` as protobuf bytes, scored with the metric it names (PDMS or EPDMS).
pub fn score_proto(data: &[u8]) -> Depth {
    let Ok(req) = pb::ScoreRequest::decode(data) else { return Depth::Undecoded };
    let Ok(valid) = convert::score_request(req, &Limits::default()) else { return Depth::Decoded };
    if score::validate(&valid.scoring, Some(&valid.trajectory)).is_empty() {
        let _ = pdm::closed::budget::within(Instant::now() + WORK_BUDGET, || {
            score::score_with(&valid.scoring, &valid.trajectory, valid.metric, valid.previous_frame.as_ref())
        });
    }
    Depth::Used
}

/// `ScoreBatchRequest` as protobuf bytes.
pub fn score_batch_proto(data: &[u8]) -> Depth {
    let Ok(req) = pb::ScoreBatchRequest::decode(data) else { return Depth::Undecoded };
    let Ok(valid) = convert::score_batch_request(req, &Limits::default()) else { return Depth::Decoded };
    let items: Vec<(&ScoringScene, &Trajectory)> = valid
        .items
        .iter()
        .filter_map(|i| i.as_ref().ok())
        .filter(|(s, t)| score::validate(s, Some(t)).is_empty())
        .map(|(s, t)| (s, t))
        .collect();
    let _ = pdm::closed::budget::within(Instant::now() + WORK_BUDGET, || score::score_batch(&items, valid.metric));
    Depth::Used
}

/// One camera image: the first byte picks the encoding (JPEG, PNG, raw RGB8), the next four the stated
/// width and height, the rest is the data.
pub fn image(data: &[u8]) -> Depth {
    let Some((&head, rest)) = data.split_first() else { return Depth::Undecoded };
    let (dims, body) = rest.split_at(rest.len().min(4));
    let dim = |i: usize| dims.get(i).copied().map_or(0, u32::from) | dims.get(i + 1).copied().map_or(0, u32::from) << 8;
    let encoding = [ImageEncoding::Jpeg, ImageEncoding::Png, ImageEncoding::RawRgb8][usize::from(head & 0x7F) % 3];
    let (width, height) = if head & 0x80 != 0 { (dim(0), dim(2)) } else { (0, 0) };
    let img = CameraImage { camera: CameraId::F0, encoding, data: Bytes::copy_from_slice(body), width, height };
    match camera::decode_image(&img, FeatureConfig::default().max_image_pixels) {
        Ok(_) => Depth::Used,
        Err(e) => {
            if std::env::var_os("DRAMA_FUZZ_DEBUG").is_some() {
                eprintln!("{e:?}");
            }
            Depth::Decoded
        }
    }
}

/// A LiDAR sweep: the first byte is the floats per point, the next three the x, y, z offsets, the rest the
/// packed little-endian records.
pub fn lidar(data: &[u8]) -> Depth {
    if data.len() < 4 {
        return Depth::Undecoded;
    }
    let stride = usize::from(data[0] % 12);
    let offsets = [usize::from(data[1] % 12), usize::from(data[2] % 12), usize::from(data[3] % 12)];
    let pc = LidarPointCloud { data: Bytes::copy_from_slice(&data[4..]), stride_floats: stride, xyz_offsets: offsets };
    let mut v = Violations::new();
    match lidar::lidar_feature(&pc, &FeatureConfig::default(), &mut v) {
        Some(_) => Depth::Used,
        None => Depth::Decoded,
    }
}

/// A NAVSIM case file (`drama score --navsim-case`, `drama plan --navsim-case`): parsed, validated, scored
/// when it has a plan, planned by PDM-Closed otherwise.
pub fn navsim_case(data: &[u8]) -> Depth {
    let Ok(text) = std::str::from_utf8(data) else { return Depth::Undecoded };
    let Ok(case) = pdm::case::parse(text) else { return Depth::Undecoded };
    match &case.trajectory {
        Some(t) => {
            if !pdm::validate::validate(&case.scene, Some(t)).is_empty() {
                return Depth::Decoded;
            }
            score_scene(&case.scene, t);
        }
        None => {
            if !pdm::validate::validate(&case.scene, None).is_empty() {
                return Depth::Decoded;
            }
            let _ = pdm::closed::budget::within(Instant::now() + WORK_BUDGET, || pdm::closed::plan(&case.scene));
        }
    }
    Depth::Used
}
