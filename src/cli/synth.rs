//! Synthetic scenes: street-like camera frames (JPEG), LiDAR sweeps and complete requests, generated in code and
//! deterministic, for the benchmarks, the load generator, the tests and `examples/plan_request.json`.

use std::path::Path;

use bytes::Bytes;

use crate::{
    api::{convert, pb},
    scene::sensors::{CameraId, CameraImage, DrivingCommand, EgoStatus, ImageEncoding, LidarPointCloud, SensorScene},
};

/// How big and how noisy a synthetic scene is.
#[derive(Debug, Clone)]
pub struct SynthOptions {
    /// JPEG quality (1..=100).
    pub jpeg_quality: u8,
    /// Per-pixel noise amplitude (0..=64); real camera frames compress like amplitude ~32.
    pub noise: i32,
    /// LiDAR points.
    pub lidar_points: usize,
}

impl SynthOptions {
    /// The benchmark bundle: ~1 MB JPEGs like real 1080p camera frames and a 100k-point sweep.
    pub fn benchmark() -> Self {
        Self { jpeg_quality: 90, noise: 32, lidar_points: 100_000 }
    }

    /// A small but complete bundle (~55 KB JPEGs, 30k points) for example files and tests.
    pub fn compact() -> Self {
        Self { jpeg_quality: 75, noise: 2, lidar_points: 30_000 }
    }
}

/// A deterministic integer hash (the same family as the test images), for noise without an RNG crate.
fn hash(i: u32, seed: u32) -> u32 {
    let mut h = i.wrapping_mul(0x9E37_79B1).wrapping_add(seed.wrapping_mul(0x85EB_CA77));
    h ^= h >> 15;
    h = h.wrapping_mul(0x2C1B_3C6D);
    h ^= h >> 12;
    h = h.wrapping_mul(0x297A_2D39);
    h ^ (h >> 15)
}

/// A street-like 1920×1080 RGB picture: sky and road gradients, blocky "buildings" and fine texture noise,
/// so a JPEG of it at quality 90 is about the size of a real camera frame.
fn frame(seed: u32, noise_amplitude: i32) -> Vec<u8> {
    let (w, h) = (1920usize, 1080usize);
    let mut px = vec![0u8; w * h * 3];
    for y in 0..h {
        for x in 0..w {
            let i = (y * w + x) as u32;
            let n = hash(i, seed);
            let noise =
                if noise_amplitude == 0 { 0 } else { (n % (2 * noise_amplitude as u32)) as i32 - noise_amplitude };
            let block = hash((x / 48 + 97 * (y / 36)) as u32, seed ^ 0x5bd1) as i32;
            let (r, g, b) = if y < 420 {
                (110 + y as i32 / 6, 150 + y as i32 / 8, 220 - y as i32 / 10)
            } else if y < 640 {
                ((block & 127) + 60, ((block >> 8) & 127) + 50, ((block >> 16) & 127) + 40)
            } else {
                let lane = if (x as i32 - 960).abs() % 400 < 12 && (y / 40) % 2 == 0 { 120 } else { 0 };
                (80 + lane + (y as i32 - 640) / 8, 80 + lane + (y as i32 - 640) / 8, 85 + lane)
            };
            let o = (y * w + x) * 3;
            px[o] = (r + noise).clamp(0, 255) as u8;
            px[o + 1] = (g + noise / 2).clamp(0, 255) as u8;
            px[o + 2] = (b + noise / 2).clamp(0, 255) as u8;
        }
    }
    px
}

fn jpeg(rgb: &[u8], quality: u8) -> Vec<u8> {
    let mut out = Vec::new();
    let mut enc = jpeg_encoder::Encoder::new(&mut out, quality);
    enc.set_sampling_factor(jpeg_encoder::SamplingFactor::F_2_2);
    enc.encode(rgb, 1920, 1080, jpeg_encoder::ColorType::Rgb).expect("encoding a generated frame");
    out
}

/// A ~100k-point sweep, 6 floats per point (x, y, z, intensity, ring, lidar id), out to 80 m, mostly near the
/// ground, some higher, a few outside the raster.
pub fn sweep(n: usize) -> LidarPointCloud {
    let mut data = Vec::with_capacity(n * 24);
    for i in 0..n as u32 {
        let u = |k: u32| hash(i, k) as f32 / u32::MAX as f32;
        let r = 2.0 + 78.0 * u(1) * u(1);
        let a = std::f32::consts::TAU * u(2);
        let z = if u(3) < 0.6 { -0.1 + 0.4 * u(4) } else { 3.0 * u(4) * u(4) * 4.0 };
        for v in [r * a.cos(), r * a.sin(), z, 255.0 * u(5), (i % 64) as f32, 0.0] {
            data.extend_from_slice(&v.to_le_bytes());
        }
    }
    LidarPointCloud { data: Bytes::from(data), stride_floats: 6, xyz_offsets: [0, 1, 2] }
}

/// Three 1920×1080 JPEG cameras (cam_l0, cam_f0, cam_r0) and a sweep of 6-float points.
pub fn sensor_scene(opts: &SynthOptions) -> SensorScene {
    let cameras = [(CameraId::L0, 11), (CameraId::F0, 12), (CameraId::R0, 13)]
        .into_iter()
        .map(|(camera, seed)| CameraImage {
            camera,
            encoding: ImageEncoding::Jpeg,
            data: Bytes::from(jpeg(&frame(seed, opts.noise.clamp(0, 64)), opts.jpeg_quality.clamp(1, 100))),
            width: 1920,
            height: 1080,
        })
        .collect();
    SensorScene {
        cameras,
        lidar: Some(sweep(opts.lidar_points)),
        status: EgoStatus { command: DrivingCommand::Straight, velocity: [8.0, 0.1], acceleration: [0.3, 0.0] },
    }
}

/// A complete plan request: the synthetic sensors, and, from a NAVSIM case file, the ego status and the
/// scoring part (map, route, agents, reference), with scoring asked for.
pub fn plan_request(opts: &SynthOptions, case: Option<&Path>, planner: &str) -> anyhow::Result<pb::PlanRequest> {
    let mut sensors = sensor_scene(opts);
    let scoring = match case {
        Some(path) => {
            let case = crate::pdm::case::load_case(path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
            let scene = case.scene;
            sensors.status.velocity = [scene.ego.vx as f32, scene.ego.vy as f32];
            sensors.status.acceleration = [scene.ego.ax as f32, scene.ego.ay as f32];
            Some(convert::scoring_to_pb(&scene))
        }
        None => None,
    };
    let (ego, cameras, lidar) = convert::sensors_to_pb(&sensors);
    Ok(pb::PlanRequest {
        request_id: "example-1".into(),
        scene: Some(pb::SceneBundle {
            scene_id: case.and_then(|p| p.file_stem()).map_or("synthetic".into(), |s| s.to_string_lossy().into_owned()),
            ego: Some(ego),
            cameras,
            lidar,
            scoring: scoring.clone(),
        }),
        options: Some(pb::PlanOptions { planner: planner.into(), score: scoring.is_some(), ..Default::default() }),
    })
}

/// How `drama synth --count` makes a data set.
#[derive(Debug, Clone)]
pub struct DatasetOptions {
    /// Scenes to write.
    pub count: usize,
    /// Split seed: scene `k` of the set is generated from `seed · 1_000_000 + attempt`, so different seeds give
    /// disjoint splits.
    pub seed: u64,
    /// JPEG quality of the rendered cameras.
    pub jpeg_quality: u8,
}

/// One scene of a data set: its name and what it is, for the summary.
#[derive(Debug, Clone, serde::Serialize)]
pub struct DatasetEntry {
    /// File stem (`s<seed>_<attempt>`).
    pub name: String,
    /// The generator's seed.
    pub scene_seed: u64,
    /// Layout (straight, curve, intersection-left, ...).
    pub layout: &'static str,
    /// The expert's (PDM-Closed's) PDMS on the scene.
    pub expert_pdms: f64,
}

/// Makes one scene of a data set, or says why the seed was skipped: the world, PDM-Closed's plan as the
/// expert (kept only when it neither collides nor leaves the drivable area), the rendered sensors, the
/// features and targets (written as `<name>.sample.safetensors`) and the request (`<name>.request.json`).
fn dataset_scene(scene_seed: u64, opts: &DatasetOptions, out: &Path) -> anyhow::Result<Option<DatasetEntry>> {
    use crate::features::{FeatureBuilder, FeatureConfig};
    use crate::synth::{sensors, world};
    use crate::train::{TargetConfig, data, scene_targets};
    let w = world::generate(scene_seed);
    let Ok(plan) = crate::pdm::closed::plan(&w.scene) else { return Ok(None) };
    let expert = crate::scene::context::Trajectory { poses: plan.poses.clone() };
    let score = crate::pdm::score(&w.scene, &expert).map_err(|e| anyhow::anyhow!("scoring the expert: {e}"))?;
    if score.no_at_fault_collisions < 1.0 || score.drivable_area_compliance < 1.0 {
        return Ok(None);
    }
    let sensors = sensors::sensor_scene(&w, opts.jpeg_quality);
    let feats = FeatureBuilder::new(FeatureConfig::default())
        .build(&sensors)
        .map_err(|v| anyhow::anyhow!("features of scene {scene_seed}: {v:?}"))?;
    let full = crate::model::ModelConfig::transfuser();
    let tc = TargetConfig::for_model(&full);
    let targets = scene_targets(&w.scene, &plan.poses, &tc);
    let dev = candle_core::Device::Cpu;
    let cam = candle_core::Tensor::from_vec(feats.camera, (3, full.camera_height, full.camera_width), &dev)?;
    let lid =
        candle_core::Tensor::from_vec(feats.lidar, (feats.lidar_channels, full.lidar_height, full.lidar_width), &dev)?;
    let status = candle_core::Tensor::new(&feats.status, &dev)?;
    let name = format!("s{}_{:07}", opts.seed, scene_seed % 1_000_000);
    data::write_sample(&out.join(format!("{name}{}", data::SAMPLE_SUFFIX)), &cam, &lid, &status, &targets, &tc)?;
    let scoring = convert::scoring_to_pb(&w.scene);
    let (ego, cameras, lidar) = convert::sensors_to_pb(&sensors);
    let req = pb::PlanRequest {
        request_id: name.clone(),
        scene: Some(pb::SceneBundle { scene_id: name.clone(), ego: Some(ego), cameras, lidar, scoring: Some(scoring) }),
        options: Some(pb::PlanOptions { score: true, ..Default::default() }),
    };
    std::fs::write(out.join(format!("{name}{}", crate::cli::train::REQUEST_SUFFIX)), serde_json::to_vec(&req)?)?;
    Ok(Some(DatasetEntry { name, scene_seed, layout: w.layout, expert_pdms: score.score }))
}

/// `drama synth --count N --seed S --out DIR`: `N` scenes with rendered sensors, their features and targets
/// for training and the requests for evaluation; also `DIR/index.json` listing them. Scenes whose expert
/// collides or leaves the map are skipped (and counted).
pub fn dataset(opts: &DatasetOptions, out: &Path) -> anyhow::Result<serde_json::Value> {
    use rayon::prelude::*;
    std::fs::create_dir_all(out)?;
    let base = opts.seed.checked_mul(1_000_000).ok_or_else(|| anyhow::anyhow!("--seed is too large"))?;
    let (mut entries, mut skipped, mut attempt) = (Vec::new(), 0usize, 0u64);
    let t0 = std::time::Instant::now();
    while entries.len() < opts.count {
        if attempt >= 1_000_000 {
            anyhow::bail!("a split holds at most 1,000,000 attempts");
        }
        // A wave of attempts in parallel; results are taken in attempt order, so the set is deterministic.
        let wave = ((opts.count - entries.len()) * 5 / 4 + 1).min(1_000_000 - attempt as usize) as u64;
        let results: Vec<anyhow::Result<Option<DatasetEntry>>> =
            (attempt..attempt + wave).into_par_iter().map(|a| dataset_scene(base + a, opts, out)).collect();
        for r in results {
            match r? {
                Some(e) if entries.len() < opts.count => entries.push(e),
                Some(e) => {
                    // Past the count: remove the extra files this wave wrote.
                    for suffix in [crate::train::data::SAMPLE_SUFFIX, crate::cli::train::REQUEST_SUFFIX] {
                        let _ = std::fs::remove_file(out.join(format!("{}{suffix}", e.name)));
                    }
                }
                None => skipped += 1,
            }
        }
        attempt += wave;
        eprintln!(
            "synth: {}/{} scenes ({skipped} skipped) in {:.0} s",
            entries.len(),
            opts.count,
            t0.elapsed().as_secs_f64()
        );
    }
    let mut layouts: std::collections::BTreeMap<&str, usize> = Default::default();
    for e in &entries {
        *layouts.entry(e.layout).or_default() += 1;
    }
    let mean_expert = entries.iter().map(|e| e.expert_pdms).sum::<f64>() / entries.len().max(1) as f64;
    let summary = serde_json::json!({
        "out": out.display().to_string(),
        "scenes": entries.len(),
        "seed": opts.seed,
        "skipped": skipped,
        "layouts": layouts,
        "expert_mean_pdms": mean_expert,
        "seconds": t0.elapsed().as_secs_f64(),
    });
    std::fs::write(
        out.join("index.json"),
        serde_json::to_vec_pretty(&serde_json::json!({"summary": summary, "scenes": entries}))?,
    )?;
    Ok(summary)
}

/// `drama synth --case FILE --out F` with rendered sensors: the case's map, agents and ego drawn into the
/// three cameras and the LiDAR sweep, with the case's scoring part; a complete request.
pub fn rendered_case_request(case: &Path, jpeg_quality: u8, planner: &str) -> anyhow::Result<pb::PlanRequest> {
    let c = crate::pdm::case::load_case(case).map_err(|e| anyhow::anyhow!("{}: {e}", case.display()))?;
    let w = crate::synth::world_from_scene(&c.scene);
    let sensors = crate::synth::sensors::sensor_scene(&w, jpeg_quality);
    let (ego, cameras, lidar) = convert::sensors_to_pb(&sensors);
    let name = case.file_stem().map_or("case".into(), |s| s.to_string_lossy().into_owned());
    Ok(pb::PlanRequest {
        request_id: name.clone(),
        scene: Some(pb::SceneBundle {
            scene_id: name,
            ego: Some(ego),
            cameras,
            lidar,
            scoring: Some(convert::scoring_to_pb(&c.scene)),
        }),
        options: Some(pb::PlanOptions { planner: planner.into(), score: true, ..Default::default() }),
    })
}
