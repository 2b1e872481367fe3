//! `drama bench features`: the whole feature path on a realistic bundle, generated in code (three 1920×1080
//! JPEGs of about 1 MB each, 4:2:0 like camera JPEGs, and ~100k LiDAR points of 6 floats as nuPlan's sweeps),
//! timed per stage on the calling thread.

use std::path::Path;
use std::time::{Duration, Instant};

use serde_json::json;

use crate::cli::synth::{SynthOptions, sensor_scene};
use crate::features::{FeatureBuilder, FeatureConfig, Features};

fn stats(mut v: Vec<Duration>) -> serde_json::Value {
    v.sort();
    let ms = |d: Duration| (d.as_secs_f64() * 1e3 * 1000.0).round() / 1000.0;
    let mean = v.iter().sum::<Duration>() / v.len().max(1) as u32;
    json!({ "median": ms(v[v.len() / 2]), "mean": ms(mean), "min": ms(v[0]), "max": ms(v[v.len() - 1]) })
}

/// Builds the features of the benchmark scene ([`SynthOptions::benchmark`]), or of the sensors of `request` (a
/// proto3-JSON `PlanRequest` file), `iterations` times (after one warm-up) on the calling thread and reports
/// milliseconds per scene for decode, stitch + resize, LiDAR and the whole call; then the same with the three
/// decodes on a pool of up to 3 threads, if the machine has more than one core.
pub fn run(iterations: usize, request: Option<&Path>) -> anyhow::Result<serde_json::Value> {
    let iterations = iterations.max(1);
    let scene = match request {
        Some(path) => crate::cli::train::read_request(path)?.sensors,
        None => sensor_scene(&SynthOptions::benchmark()),
    };
    // A request the features stage refuses is reported once, not at every iteration.
    FeatureBuilder::new(FeatureConfig::default()).build(&scene).map_err(|v| {
        let list: Vec<String> = v.iter().map(ToString::to_string).collect();
        anyhow::anyhow!("the scene's features do not build: {}", list.join("; "))
    })?;
    let builder = FeatureBuilder::new(FeatureConfig::default());
    let time = |f: &dyn Fn() -> Features| {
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
    let single = time(&|| builder.build(&scene).expect("checked above"));
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let parallel = (cores > 1).then(|| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(cores.min(3)).build().expect("a rayon pool");
        json!({ "threads": cores.min(3), "ms": time(&|| builder.build_in(&scene, &pool).expect("valid")) })
    });
    Ok(json!({
        "iterations": iterations,
        "scene": {
            "source": request.map_or_else(|| "built in: 3 × 1920×1080 JPEG (4:2:0, quality 90)".to_string(), |p| p.display().to_string()),
            "jpeg_bytes": scene.cameras.iter().map(|c| c.data.len()).collect::<Vec<_>>(),
            "lidar_points": scene.lidar.as_ref().map(|l| l.num_points()),
        },
        "jpeg_simd": crate::features::jpeg_simd::available(),
        "single_thread_ms": single,
        "parallel_decode": parallel,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_benchmark_scene_is_valid_and_realistic() {
        let s = sensor_scene(&SynthOptions::benchmark());
        for c in &s.cameras {
            assert!((500_000..2_000_000).contains(&c.data.len()), "{} bytes", c.data.len());
        }
        let f = FeatureBuilder::default().build(&s).unwrap();
        assert!(f.lidar.contains(&1.0));
    }
}
