//! Single-thread throughput of the scorer (one scene = two proposals; EPDMS adds the expert for the human
//! filter) and of PDM-Closed, on the shared cases and on a synthetic dense scene (100 agents, 200 polygons).

use crate::scene::scoring::{
    AGENT_KEYFRAMES, Agent, AgentKeyframe, AgentType, EgoState, MapLayer, MapPolygon, Pose, ReferenceTrajectory, Route,
    ScoringScene, Trajectory,
};
use serde_json::{Value, json};
use std::path::Path;
use std::time::Instant;

/// Mean seconds per call: the best of 5 batches of `iterations` calls after a warm-up (the minimum is the
/// figure least disturbed by other processes on a shared machine).
fn time_it<F: FnMut()>(iterations: usize, mut f: F) -> f64 {
    f(); // warm-up
    let n = iterations.max(1);
    let mut best = f64::INFINITY;
    for _ in 0..5 {
        let t = Instant::now();
        for _ in 0..n {
            f();
        }
        best = best.min(t.elapsed().as_secs_f64() / n as f64);
    }
    best
}

fn collect_cases(dir: &Path, out: &mut Vec<std::path::PathBuf>, depth: usize) {
    let Ok(rd) = std::fs::read_dir(dir) else { return };
    let mut entries: Vec<_> = rd.flatten().map(|e| e.path()).collect();
    entries.sort();
    for p in entries {
        if p.is_dir() && depth > 0 {
            collect_cases(&p, out, depth - 1);
        } else if p.extension().is_some_and(|x| x == "json") {
            out.push(p);
        }
    }
}

/// A synthetic dense scene: a 400 m straight road cut into 50 roadblocks (each with 2 lanes and a matching
/// opposite roadblock: 200 polygons), 100 agents (vehicles, pedestrians, cones) moving or parked around
/// the ego, and a reference that follows the lane at the ego speed.
pub fn dense_scene() -> (ScoringScene, Trajectory) {
    let mut polygons = Vec::new();
    for i in 0..50 {
        let x0 = -100.0 + 8.0 * i as f64;
        let x1 = x0 + 8.0;
        let rect = |y0: f64, y1: f64| vec![[x0, y1], [x1, y1], [x1, y0], [x0, y0]];
        polygons.push(MapPolygon { token: format!("rb_{i}"), layer: MapLayer::Roadblock, exterior: rect(-1.75, 5.25) });
        polygons.push(MapPolygon { token: format!("lane_{i}_r"), layer: MapLayer::Lane, exterior: rect(-1.75, 1.75) });
        polygons.push(MapPolygon { token: format!("lane_{i}_l"), layer: MapLayer::Lane, exterior: rect(1.75, 5.25) });
        polygons.push(MapPolygon {
            token: format!("rb_{i}_opp"),
            layer: MapLayer::Roadblock,
            exterior: rect(5.25, 8.75),
        });
    }
    let route_lane_ids: Vec<String> = (0..50).flat_map(|i| [format!("lane_{i}_r"), format!("lane_{i}_l")]).collect();
    let centerline: Vec<Pose> = (0..=800).map(|k| [-100.0 + 0.5 * k as f64, 0.0, 0.0]).collect();
    let mut agents = Vec::new();
    for i in 0..100 {
        let (agent_type, len, wid) = match i % 5 {
            0..=2 => (AgentType::Vehicle, 4.8, 2.0),
            3 => (AgentType::Pedestrian, 0.6, 0.6),
            _ => (AgentType::TrafficCone, 0.5, 0.5),
        };
        let lane_y = [0.0, 3.5, 7.0, -4.0, 10.0][i % 5];
        let x = -60.0 + 3.7 * i as f64;
        let v = match agent_type {
            AgentType::Vehicle => 4.0 + (i % 7) as f64,
            AgentType::Pedestrian => 1.2,
            _ => 0.0,
        };
        let dir = if lane_y == 7.0 { -1.0 } else { 1.0 };
        let keyframes: Vec<Option<AgentKeyframe>> = (0..AGENT_KEYFRAMES)
            .map(|m| {
                let t = m as f64 * 0.5;
                Some(AgentKeyframe {
                    x: x + dir * v * t,
                    y: lane_y,
                    heading: if dir < 0.0 { std::f64::consts::PI } else { 0.0 },
                    vx: dir * v,
                    vy: 0.0,
                })
            })
            .collect();
        agents.push(Agent { token: format!("agent_{i}"), agent_type, length: len, width: wid, height: 1.5, keyframes });
    }
    let ego = EgoState { vx: 10.0, ..Default::default() };
    let reference = ReferenceTrajectory {
        states: (0..=40).map(|k| [k as f64 * 0.1, k as f64, 0.0, 0.0]).collect(),
        replace_first_with_ego: true,
    };
    let plan = Trajectory { poses: (1..=8).map(|i| [5.0 * i as f64, 0.0, 0.0]).collect() };
    let scene = ScoringScene {
        ego,
        polygons,
        lane_graph: None,
        route: Route { centerline, route_lane_ids, speed_limit_mps: Some(13.4112), roadblock_ids: Vec::new() },
        agents,
        reference: Some(reference),
        epdms: Default::default(),
    };
    (scene, plan)
}

/// Runs the benchmark: every `*.json` case under `cases_dir` (one level of subfolders) and the dense scene,
/// best of 5 batches of `iterations` calls each after one warm-up, on the calling thread. Returns per-scene and aggregate
/// figures (mean seconds per call, calls per second).
pub fn run(cases_dir: &Path, iterations: usize) -> Value {
    let mut files = Vec::new();
    collect_cases(cases_dir, &mut files, 1);
    let mut per_case = Vec::new();
    let (mut score_total, mut score_n, mut plan_total, mut plan_n) = (0.0, 0usize, 0.0, 0usize);
    let mut epdms_total = 0.0;
    let mut loaded = Vec::new();
    for f in &files {
        let Ok((scene, plan)) = super::case::load(f) else { continue };
        let s = time_it(iterations, || {
            let _ = super::score(&scene, &plan);
        });
        let e = time_it(iterations, || {
            let _ = super::epdms::score_frame(&scene, &plan, super::epdms::NavsimVersion::V2_2);
        });
        epdms_total += e;
        let p = time_it(iterations, || {
            let _ = super::closed::plan(&scene);
        });
        score_total += s;
        score_n += 1;
        plan_total += p;
        plan_n += 1;
        per_case.push(json!({
            "case": f.file_name().map(|n| n.to_string_lossy().to_string()),
            "score_ms": s * 1e3,
            "epdms_ms": e * 1e3,
            "human_filter": scene.epdms.human_trajectory.is_some(),
            "pdm_closed_ms": p * 1e3,
        }));
        loaded.push((scene, plan));
    }
    // the whole set as one navtest batch: every frame, then the pairing and extended comfort
    let items: Vec<_> = loaded.iter().map(|(s, t)| (s, t)).collect();
    let batch = time_it(iterations, || {
        let _ = super::epdms::score_batch(&items, super::epdms::NavsimVersion::V2_2);
    });
    let (dense, dense_plan) = dense_scene();
    let ds = time_it(iterations, || {
        let _ = super::score(&dense, &dense_plan);
    });
    let dp = time_it(iterations, || {
        let _ = super::closed::plan(&dense);
    });
    // EPDMS on the dense scene with a 1.5 s history and the plan as the expert (so the human filter runs)
    let mut dense_v2 = dense.clone();
    dense_v2.epdms.human_trajectory = Some(dense_plan.clone());
    dense_v2.epdms.past_states = [-1.5, -1.0, -0.5]
        .iter()
        .map(|&t| crate::scene::scoring::PastEgoState {
            t,
            x: dense.ego.x + dense.ego.vx * t,
            y: dense.ego.y,
            heading: dense.ego.heading,
            vx: dense.ego.vx,
            ..Default::default()
        })
        .collect();
    let de = time_it(iterations, || {
        let _ = super::epdms::score_frame(&dense_v2, &dense_plan, super::epdms::NavsimVersion::V2_2);
    });
    let mut no_ref = dense.clone();
    no_ref.reference = None;
    let dsr = time_it(iterations, || {
        let _ = super::score(&no_ref, &dense_plan);
    });
    let mean = |t: f64, n: usize| if n > 0 { t / n as f64 } else { f64::NAN };
    json!({
        "threads": 1,
        "timing": "best of 5 batches, mean per call within the batch",
        "iterations": iterations,
        "shared_cases": {
            "count": score_n,
            "score_ms_mean": mean(score_total, score_n) * 1e3,
            "scenes_scored_per_s": 1.0 / mean(score_total, score_n),
            "epdms_ms_mean": mean(epdms_total, score_n) * 1e3,
            "epdms_batch_ms": batch * 1e3,
            "epdms_batch_ms_per_scene": batch * 1e3 / score_n.max(1) as f64,
            "pdm_closed_ms_mean": mean(plan_total, plan_n) * 1e3,
            "pdm_closed_plans_per_s": 1.0 / mean(plan_total, plan_n),
            "per_case": per_case,
        },
        "dense_scene": {
            "agents": dense.agents.len(),
            "polygons": dense.polygons.len(),
            "score_ms": ds * 1e3,
            "scenes_scored_per_s": 1.0 / ds,
            "epdms_ms": de * 1e3,
            "pdm_closed_ms": dp * 1e3,
            "pdm_closed_plans_per_s": 1.0 / dp,
            "score_with_pdm_closed_reference_ms": dsr * 1e3,
        },
    })
}
