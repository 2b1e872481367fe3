//! `drama bench render`: the bird's-eye picture of a busy scene (PDM-Closed's dense warm-up scene: many agents
//! and polygons, its plan scored, the reference drawn) with the benchmark bundle's ~100k LiDAR points and camera
//! strip, timed as drawing alone and as drawing plus PNG encoding, on the calling thread.

use std::time::{Duration, Instant};

use serde_json::json;

use crate::{
    cli::synth::{SynthOptions, sensor_scene},
    features::{FeatureBuilder, FeatureConfig},
    pdm,
    render::{self, Drawing},
};

fn ms(mut v: Vec<Duration>) -> serde_json::Value {
    v.sort();
    let f = |d: Duration| (d.as_secs_f64() * 1e6).round() / 1e3;
    json!({ "median": f(v[v.len() / 2]), "min": f(v[0]), "max": f(v[v.len() - 1]) })
}

/// Draws the scene `iterations` times (after one warm-up) and reports milliseconds per picture.
pub fn run(iterations: usize) -> anyhow::Result<serde_json::Value> {
    let iterations = iterations.max(1);
    let sensors = sensor_scene(&SynthOptions::benchmark());
    let features = FeatureBuilder::new(FeatureConfig::default())
        .build(&sensors)
        .map_err(|v| anyhow::anyhow!("the benchmark bundle is invalid: {v:?}"))?;
    let (scene, plan) = pdm::synthetic::dense_scene();
    let scored = pdm::score(&scene, &plan)?;
    let reference = pdm::reference_poses(&scene)?;
    let drawing = Drawing {
        title: "bench".into(),
        scene: Some(&scene),
        lidar: sensors.lidar.as_ref(),
        camera: Some(&features.camera),
        plan: Some(&plan.poses),
        reference: Some(&reference),
        scores: vec![("NC".into(), scored.no_at_fault_collisions), ("PDMS".into(), scored.score)],
        notes: vec!["benchmark".into()],
    };
    let png = render::png(&drawing)?;
    let (mut draw, mut encode) = (Vec::new(), Vec::new());
    for _ in 0..iterations {
        let t = Instant::now();
        let pm = render::render(&drawing)?;
        draw.push(t.elapsed());
        let t = Instant::now();
        let _ = pm.encode_png().map_err(|e| anyhow::anyhow!("{e}"))?;
        encode.push(t.elapsed());
    }
    let total: Vec<Duration> = draw.iter().zip(&encode).map(|(a, b)| *a + *b).collect();
    Ok(json!({
        "iterations": iterations,
        "scene": {
            "agents": scene.agents.len(),
            "polygons": scene.polygons.len(),
            "lidar_points": sensors.lidar.as_ref().map(|l| l.num_points()),
            "png_bytes": png.len(),
        },
        "draw_ms": ms(draw),
        "png_encode_ms": ms(encode),
        "total_ms": ms(total),
    }))
}
