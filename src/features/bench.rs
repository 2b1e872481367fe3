//! `drama bench features`: the whole feature path on a realistic bundle, generated in code (three 1920×1080
//! JPEGs of about 1 MB each, 4:2:0 like camera JPEGs, and ~100k LiDAR points of 6 floats as nuPlan's sweeps),
//! timed per stage on the calling thread.

use std::time::{Duration, Instant};

use bytes::Bytes;
use serde_json::json;

use crate::scene::sensors::{
    CameraId, CameraImage, DrivingCommand, EgoStatus, ImageEncoding, LidarPointCloud, SensorScene,
};

use super::{FeatureBuilder, FeatureConfig};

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
fn synth_frame(seed: u32) -> Vec<u8> {
    let (w, h) = (1920usize, 1080usize);
    let mut px = vec![0u8; w * h * 3];
    for y in 0..h {
        for x in 0..w {
            let i = (y * w + x) as u32;
            let n = hash(i, seed);
            let noise = (n & 63) as i32 - 32;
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
            px[o + 1] = (g + noise / 2 + ((n >> 8) & 15) as i32 - 8).clamp(0, 255) as u8;
            px[o + 2] = (b + noise / 2 + ((n >> 12) & 15) as i32 - 8).clamp(0, 255) as u8;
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
pub fn synth_sweep(n: usize) -> LidarPointCloud {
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

/// The benchmark scene: three JPEG cameras (the stitched ones) and a 100k-point sweep.
pub fn synth_scene() -> SensorScene {
    let cameras = [(CameraId::L0, 11), (CameraId::F0, 12), (CameraId::R0, 13)]
        .into_iter()
        .map(|(camera, seed)| CameraImage {
            camera,
            encoding: ImageEncoding::Jpeg,
            data: Bytes::from(jpeg(&synth_frame(seed), 90)),
            width: 1920,
            height: 1080,
        })
        .collect();
    SensorScene {
        cameras,
        lidar: Some(synth_sweep(100_000)),
        status: EgoStatus { command: DrivingCommand::Straight, velocity: [8.0, 0.1], acceleration: [0.3, 0.0] },
    }
}

/// Writes the benchmark scene for `tools/features/bench_navsim.py` (NAVSIM's Python path on the same data, and
/// a bit-for-bit comparison): `cam_l0.jpg`, `cam_f0.jpg`, `cam_r0.jpg`, `lidar_f32le_stride6.bin`, and this
/// builder's `camera_feature_f32.bin` [3, 256, 1024] and `lidar_feature_f32.bin` [1, 256, 256] (raw f32 LE).
pub fn dump(dir: &std::path::Path) -> std::io::Result<()> {
    std::fs::create_dir_all(dir)?;
    let scene = synth_scene();
    for c in &scene.cameras {
        std::fs::write(dir.join(format!("{}.jpg", c.camera.name())), &c.data)?;
    }
    if let Some(l) = &scene.lidar {
        std::fs::write(dir.join("lidar_f32le_stride6.bin"), &l.data)?;
    }
    let f = FeatureBuilder::default().build(&scene).map_err(|v| std::io::Error::other(format!("{v:?}")))?;
    let raw = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    std::fs::write(dir.join("camera_feature_f32.bin"), raw(&f.camera))?;
    std::fs::write(dir.join("lidar_feature_f32.bin"), raw(&f.lidar))
}

fn stats(mut v: Vec<Duration>) -> serde_json::Value {
    v.sort();
    let ms = |d: Duration| (d.as_secs_f64() * 1e3 * 1000.0).round() / 1000.0;
    let mean = v.iter().sum::<Duration>() / v.len().max(1) as u32;
    json!({ "median": ms(v[v.len() / 2]), "mean": ms(mean), "min": ms(v[0]), "max": ms(v[v.len() - 1]) })
}

/// Builds the features of [`synth_scene`] `iterations` times (after one warm-up) on the calling thread and
/// reports milliseconds per scene for decode, stitch + resize, LiDAR and the whole call; then the same with
/// the three decodes on a pool of up to 3 threads, if the machine has more than one core.
pub fn run(iterations: usize) -> serde_json::Value {
    let iterations = iterations.max(1);
    let scene = synth_scene();
    let builder = FeatureBuilder::new(FeatureConfig::default());
    let time = |f: &dyn Fn() -> super::Features| {
        let _ = f();
        let mut t = [Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new()];
        for _ in 0..iterations {
            let start = Instant::now();
            let feats = f();
            t[4].push(start.elapsed());
            t[0].push(feats.timings.decode);
            t[1].push(feats.timings.stitch_resize);
            t[2].push(feats.timings.lidar);
            t[3].push(feats.timings.total);
        }
        let [decode, resize, lidar, total, wall] = t;
        json!({ "decode": stats(decode), "stitch_resize": stats(resize), "lidar": stats(lidar), "build": stats(total), "wall": stats(wall) })
    };
    let single = time(&|| builder.build(&scene).expect("the benchmark scene is valid"));
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let parallel = (cores > 1).then(|| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(cores.min(3)).build().expect("a rayon pool");
        json!({ "threads": cores.min(3), "ms": time(&|| builder.build_in(&scene, &pool).expect("valid")) })
    });
    json!({
        "iterations": iterations,
        "scene": {
            "cameras": "3 × 1920×1080 JPEG (4:2:0, quality 90)",
            "jpeg_bytes": scene.cameras.iter().map(|c| c.data.len()).collect::<Vec<_>>(),
            "lidar_points": scene.lidar.as_ref().map(|l| l.num_points()),
        },
        "single_thread_ms": single,
        "parallel_decode": parallel,
    })
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_benchmark_scene_is_valid_and_realistic() {
        let s = super::synth_scene();
        for c in &s.cameras {
            assert!((500_000..2_000_000).contains(&c.data.len()), "{} bytes", c.data.len());
        }
        let f = super::FeatureBuilder::default().build(&s).unwrap();
        assert!(f.lidar.contains(&1.0));
    }
}
