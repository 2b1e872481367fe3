//! Single-thread throughput of the scorer (one scene = two proposals; EPDMS adds the expert for the human
//! filter) and of PDM-Closed, on the shared cases and on a synthetic dense scene (100 agents, 200 polygons).

use crate::pdm::synthetic::dense_scene;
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
        let Ok((scene, plan)) = crate::pdm::case::load(f) else { continue };
        let s = time_it(iterations, || {
            let _ = crate::pdm::score(&scene, &plan);
        });
        let e = time_it(iterations, || {
            let _ = crate::pdm::epdms::score_frame(&scene, &plan, crate::pdm::epdms::NavsimVersion::V2_2);
        });
        epdms_total += e;
        let p = time_it(iterations, || {
            let _ = crate::pdm::closed::plan(&scene);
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
        let _ = crate::pdm::epdms::score_batch(&items, crate::pdm::epdms::NavsimVersion::V2_2);
    });
    let (dense, dense_plan) = dense_scene();
    let ds = time_it(iterations, || {
        let _ = crate::pdm::score(&dense, &dense_plan);
    });
    let dp = time_it(iterations, || {
        let _ = crate::pdm::closed::plan(&dense);
    });
    // EPDMS on the dense scene with a 1.5 s history and the plan as the expert (so the human filter runs)
    let mut dense_v2 = dense.clone();
    dense_v2.epdms.human_trajectory = Some(dense_plan.clone());
    dense_v2.epdms.past_states = [-1.5, -1.0, -0.5]
        .iter()
        .map(|&t| crate::scene::context::PastEgoState {
            t,
            x: dense.ego.x + dense.ego.vx * t,
            y: dense.ego.y,
            heading: dense.ego.heading,
            vx: dense.ego.vx,
            ..Default::default()
        })
        .collect();
    let de = time_it(iterations, || {
        let _ = crate::pdm::epdms::score_frame(&dense_v2, &dense_plan, crate::pdm::epdms::NavsimVersion::V2_2);
    });
    let mut no_ref = dense.clone();
    no_ref.reference = None;
    let dsr = time_it(iterations, || {
        let _ = crate::pdm::score(&no_ref, &dense_plan);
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bench_runs() {
        let v = run(std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/pdms")), 1);
        assert!(v["shared_cases"]["count"].as_u64().unwrap() >= 19);
        assert!(v["dense_scene"]["score_ms"].as_f64().unwrap() > 0.0);
    }
}
