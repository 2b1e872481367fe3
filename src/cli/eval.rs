//! `drama eval`: any planner over a directory of scenes (the `*.request.json` files `drama synth` writes, or
//! any proto3-JSON `PlanRequest` with a scoring part), scored with NAVSIM's PDM Score and averaged as
//! NAVSIM's benchmark does.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, Result, bail};

use crate::config::ServeConfig;
use crate::features::{FeatureBuilder, FeatureConfig};
use crate::pdm::{self, PdmResult};
use crate::planner::{PlanInput, Planners};
use crate::scene::context::Pose;
use crate::scene::sensors::EgoStatus;

/// The request files of a directory, sorted.
pub fn request_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("reading {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.ends_with(super::train::REQUEST_SUFFIX)))
        .collect();
    v.sort();
    if v.is_empty() {
        bail!("{} holds no *{} files", dir.display(), super::train::REQUEST_SUFFIX);
    }
    Ok(v)
}

/// One scene's result: its file name, the status the planner read, the plan (none when it could not plan)
/// and the scores.
#[derive(Debug, Clone)]
pub struct SceneRow {
    /// The request file's name.
    pub scene: String,
    /// The ego status of the request.
    pub status: EgoStatus,
    /// The planner's poses (x, y, heading in the ego frame), or none when it failed on this scene.
    pub plan: Option<Vec<Pose>>,
    /// The PDM Score and its parts (zeros when the scene could not be planned or scored).
    pub result: PdmResult,
}

impl SceneRow {
    /// The row as the JSON object of `drama eval --per-scene`.
    pub fn to_json(&self) -> serde_json::Value {
        let s = &self.status;
        serde_json::json!({
            "scene": self.scene,
            "status": {
                "command": format!("{:?}", s.command).to_lowercase(),
                "velocity": s.velocity,
                "acceleration": s.acceleration,
            },
            "plan": self.plan,
            "result": self.result,
        })
    }
}

/// NAVSIM's table for one planner.
#[derive(Debug, Clone, serde::Serialize)]
pub struct EvalTable {
    /// Scenes scored.
    pub scenes: usize,
    /// Mean no-at-fault-collision.
    pub nc: f64,
    /// Mean drivable-area compliance.
    pub dac: f64,
    /// Mean ego progress.
    pub ep: f64,
    /// Mean time to collision.
    pub ttc: f64,
    /// Mean comfort.
    pub comfort: f64,
    /// Mean PDMS.
    pub pdms: f64,
}

/// Plans every scene of `dir` with `planner` (empty: the configuration's default, the model when one is
/// loaded) and scores it. A scene the planner cannot plan scores 0 on every column, as a failed agent does in
/// NAVSIM's benchmark. Returns the planner's name, the table and the per-scene rows.
pub fn evaluate(cfg: &ServeConfig, planner: &str, dir: &Path) -> Result<(String, EvalTable, Vec<SceneRow>)> {
    let planners = Planners::from_config(cfg)?;
    let reg = planners.resolve(planner).map_err(anyhow::Error::msg)?;
    let needs = reg.info.needs;
    let files = request_files(dir)?;
    let builder =
        FeatureBuilder::new(FeatureConfig { lidar_ground_plane: needs.lidar_ground_plane, ..Default::default() });
    let mut rows = Vec::with_capacity(files.len());
    // Batches of 8 so that a network planner runs as it does when served.
    for chunk in files.chunks(8) {
        let mut inputs = Vec::with_capacity(chunk.len());
        let mut scenes = Vec::with_capacity(chunk.len());
        for f in chunk {
            let req = super::train::read_request(f)?;
            let scoring = Arc::new(req.scoring.with_context(|| format!("{} has no scoring part", f.display()))?);
            let features = if needs.sensors {
                Some(Arc::new(builder.build(&req.sensors).map_err(|v| anyhow::anyhow!("{}: {v:?}", f.display()))?))
            } else {
                None
            };
            inputs.push(PlanInput { status: req.sensors.status, features, scoring: Some(scoring.clone()) });
            scenes.push((f.clone(), scoring));
        }
        let plans = reg.planner.plan_batch(&inputs);
        for (((f, scene), input), plan) in scenes.into_iter().zip(&inputs).zip(plans) {
            let name = f.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            let (result, plan) = match plan {
                Ok(t) => (pdm::score(&scene, &t).unwrap_or_else(|_| failed()), Some(t.poses)),
                Err(e) => {
                    eprintln!("{name}: {} could not plan it ({e}); scored 0", reg.info.name);
                    (failed(), None)
                }
            };
            rows.push(SceneRow { scene: name, status: input.status, plan, result });
        }
    }
    let n = rows.len().max(1) as f64;
    let mean = |f: fn(&PdmResult) -> f64| rows.iter().map(|r| f(&r.result)).sum::<f64>() / n;
    let table = EvalTable {
        scenes: rows.len(),
        nc: mean(|r| r.no_at_fault_collisions),
        dac: mean(|r| r.drivable_area_compliance),
        ep: mean(|r| r.ego_progress),
        ttc: mean(|r| r.time_to_collision_within_bound),
        comfort: mean(|r| r.comfort),
        pdms: mean(|r| r.score),
    };
    Ok((reg.info.name.clone(), table, rows))
}

/// A row of zeros for a scene that could not be planned or scored.
fn failed() -> PdmResult {
    PdmResult {
        no_at_fault_collisions: 0.0,
        drivable_area_compliance: 0.0,
        ego_progress: 0.0,
        time_to_collision_within_bound: 0.0,
        comfort: 0.0,
        driving_direction_compliance: 0.0,
        score: 0.0,
        debug: None,
    }
}

/// NAVSIM's table as text.
pub fn format_table(planner: &str, t: &EvalTable) -> String {
    format!(
        "{:<20} {:>6} {:>6} {:>6} {:>6} {:>6} {:>6} {:>6}\n{:<20} {:>6} {:>6.3} {:>6.3} {:>6.3} {:>6.3} {:>6.3} {:>6.3}\n",
        "planner",
        "scenes",
        "NC",
        "DAC",
        "EP",
        "TTC",
        "C",
        "PDMS",
        planner,
        t.scenes,
        t.nc,
        t.dac,
        t.ep,
        t.ttc,
        t.comfort,
        t.pdms
    )
}
