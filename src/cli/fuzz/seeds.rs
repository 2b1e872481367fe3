//! Valid inputs to start each target from: made in code (small cameras, a short sweep, a scoring context from
//! the dense synthetic scene), plus every NAVSIM case file under the seed folder (the repository's
//! `tests/data/pdms` by default), turned into requests for the request targets.

use std::path::Path;

use bytes::Bytes;
use prost::Message;

use super::Target;
use crate::{
    api::{convert, pb},
    pdm,
    scene::{
        context::{ScoringScene, Trajectory},
        sensors::{CameraId, CameraImage, DrivingCommand, EgoStatus, ImageEncoding, LidarPointCloud, SensorScene},
    },
};

/// A small picture (`w`×`h`) with some structure, so the JPEG and PNG encoders make real streams.
fn picture(w: usize, h: usize) -> Vec<u8> {
    (0..w * h * 3).map(|i| ((i * 7 + i / (w * 3) * 13) % 251) as u8).collect()
}

fn jpeg(w: u16, h: u16) -> Vec<u8> {
    let mut out = Vec::new();
    let enc = jpeg_encoder::Encoder::new(&mut out, 80);
    let _ = enc.encode(&picture(w.into(), h.into()), w, h, jpeg_encoder::ColorType::Rgb);
    out
}

fn png(w: u32, h: u32) -> Vec<u8> {
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, w, h);
        enc.set_color(png::ColorType::Rgb);
        if let Ok(mut writer) = enc.write_header() {
            let _ = writer.write_image_data(&picture(w as usize, h as usize));
        }
    }
    out
}

fn sweep(n: usize) -> LidarPointCloud {
    let mut data = Vec::with_capacity(n * 16);
    for i in 0..n {
        let a = i as f32 * 0.37;
        for v in [a.cos() * (5.0 + i as f32 % 30.0), a.sin() * 12.0, (i % 7) as f32 * 0.3 - 0.5, 0.5] {
            data.extend_from_slice(&v.to_le_bytes());
        }
    }
    LidarPointCloud { data: Bytes::from(data), stride_floats: 4, xyz_offsets: [0, 1, 2] }
}

/// Three small cameras (one of each encoding) and a short sweep.
fn small_sensors() -> SensorScene {
    let cam = |camera, encoding, data: Vec<u8>, w, h| CameraImage {
        camera,
        encoding,
        data: Bytes::from(data),
        width: w,
        height: h,
    };
    SensorScene {
        status: EgoStatus { command: DrivingCommand::Straight, velocity: [5.0, 0.0], acceleration: [0.0, 0.0] },
        cameras: vec![
            cam(CameraId::L0, ImageEncoding::Jpeg, jpeg(64, 36), 0, 0),
            cam(CameraId::F0, ImageEncoding::Png, png(64, 36), 64, 36),
            cam(CameraId::R0, ImageEncoding::RawRgb8, picture(64, 36), 64, 36),
        ],
        lidar: Some(sweep(200)),
    }
}

/// The scenes to start from: every case file under `dir` (with its plan), else the dense synthetic scene.
fn scenes(dir: Option<&Path>) -> Vec<(ScoringScene, Trajectory)> {
    let mut out: Vec<_> = case_files(dir)
        .iter()
        .filter_map(|(_, text)| pdm::case::parse(text).ok())
        .filter_map(|c| Some((c.scene, c.trajectory?)))
        .collect();
    if out.is_empty() {
        out.push(pdm::synthetic::dense_scene());
    }
    out
}

/// The NAVSIM case files under `dir` (two levels), as text.
fn case_files(dir: Option<&Path>) -> Vec<(std::path::PathBuf, String)> {
    let mut out = Vec::new();
    let mut stack: Vec<(std::path::PathBuf, usize)> = dir.map(|d| (d.to_path_buf(), 0)).into_iter().collect();
    while let Some((d, depth)) = stack.pop() {
        let Ok(rd) = std::fs::read_dir(&d) else { continue };
        let mut entries: Vec<_> = rd.flatten().map(|e| e.path()).collect();
        entries.sort();
        for p in entries {
            if p.is_dir() && depth < 2 {
                stack.push((p, depth + 1));
            } else if p.extension().is_some_and(|e| e == "json")
                && let Ok(text) = std::fs::read_to_string(&p)
            {
                out.push((p, text));
            }
        }
    }
    out
}

fn plan_request(scene: Option<&ScoringScene>) -> pb::PlanRequest {
    let (ego, cameras, lidar) = convert::sensors_to_pb(&small_sensors());
    pb::PlanRequest {
        request_id: "seed".into(),
        scene: Some(pb::SceneBundle {
            scene_id: "seed".into(),
            ego: Some(ego),
            cameras,
            lidar,
            scoring: scene.map(convert::scoring_to_pb),
        }),
        options: Some(pb::PlanOptions { score: scene.is_some(), ..Default::default() }),
    }
}

fn score_request(scene: &ScoringScene, plan: &Trajectory, metric: pb::ScoreMetric) -> pb::ScoreRequest {
    pb::ScoreRequest {
        request_id: "seed".into(),
        scene: Some(pb::SceneBundle { scoring: Some(convert::scoring_to_pb(scene)), ..Default::default() }),
        trajectory: Some(convert::trajectory_to_pb(plan)),
        metric: metric as i32,
        ..Default::default()
    }
}

/// The seeds of `target`.
pub fn seeds(target: Target, dir: Option<&Path>) -> Vec<Vec<u8>> {
    match target {
        Target::PlanProto | Target::PlanJson => {
            let scenes = scenes(dir);
            let mut reqs = vec![plan_request(None)];
            reqs.extend(scenes.iter().take(8).map(|(s, _)| plan_request(Some(s))));
            // two that ask for the picture, with and without a map
            for scene in [None, scenes.first().map(|(s, _)| s)] {
                let mut r = plan_request(scene);
                r.options.get_or_insert_with(Default::default).render = true;
                reqs.push(r);
            }
            reqs.iter()
                .map(|r| match target {
                    Target::PlanProto => r.encode_to_vec(),
                    _ => serde_json::to_vec(r).unwrap_or_default(),
                })
                .collect()
        }
        Target::ScoreProto => scenes(dir)
            .iter()
            .flat_map(|(s, t)| {
                [pb::ScoreMetric::Pdms, pb::ScoreMetric::Epdms].map(|m| score_request(s, t, m).encode_to_vec())
            })
            .collect(),
        Target::ScoreBatchProto => {
            let scenes = scenes(dir);
            let items: Vec<pb::ScoreBatchItem> = scenes
                .iter()
                .take(6)
                .map(|(s, t)| pb::ScoreBatchItem {
                    scene: Some(pb::SceneBundle { scoring: Some(convert::scoring_to_pb(s)), ..Default::default() }),
                    trajectory: Some(convert::trajectory_to_pb(t)),
                })
                .collect();
            [pb::ScoreMetric::Pdms, pb::ScoreMetric::Epdms]
                .map(|m| {
                    pb::ScoreBatchRequest { items: items.clone(), metric: m as i32, ..Default::default() }
                        .encode_to_vec()
                })
                .to_vec()
        }
        Target::Image => {
            let with = |enc: u8, w: u16, h: u16, data: Vec<u8>| {
                let mut v = vec![enc | 0x80];
                v.extend_from_slice(&w.to_le_bytes());
                v.extend_from_slice(&h.to_le_bytes());
                v.extend(data);
                v
            };
            vec![
                with(0, 0, 0, jpeg(48, 27)),
                with(1, 40, 30, png(40, 30)),
                with(2, 16, 9, picture(16, 9)),
                with(0, 0, 0, jpeg(8, 8)),
            ]
        }
        Target::Lidar => [50usize, 500]
            .iter()
            .map(|&n| {
                let mut v = vec![4, 0, 1, 2];
                v.extend_from_slice(&sweep(n).data);
                v
            })
            .collect(),
        Target::NavsimCase => {
            let mut out: Vec<Vec<u8>> = case_files(dir).into_iter().map(|(_, t)| t.into_bytes()).collect();
            out.push(
                br#"{"ego_initial_state": {"x": 0, "y": 0, "heading": 0}, "trajectory": {"poses": [[1, 0, 0]]}}"#
                    .to_vec(),
            );
            out
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every target starts from inputs that get all the way through (so mutations start deep).
    #[test]
    fn every_target_has_seeds_that_are_used() {
        let dir = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/pdms"));
        for t in Target::ALL {
            let seeds = seeds(t, Some(dir));
            let used = seeds.iter().filter(|s| t.run(s) == super::super::targets::Depth::Used).count();
            assert!(used > 0, "{}: none of {} seeds is used", t.name(), seeds.len());
        }
    }
}
