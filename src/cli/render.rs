//! `drama render --navsim-case`: the picture of a NAVSIM case file (no sensors: map, route, agents, ego), its
//! `trajectory` or PDM-Closed's plan, the reference it is scored against and its PDM sub-scores. The request
//! form (`--request`) runs through the service like `drama plan` and lives in `main.rs`.

use std::path::Path;

use anyhow::Context;

use crate::{
    pdm,
    render::{self, Drawing},
    scene::context::Trajectory,
    serve::service::score::{self, Scored},
};

/// Draws `case` (planned by `planner` when given: only `pdm-closed` plans a case) into `out` (PNG); returns
/// the sub-scores it printed in the panel.
pub fn navsim_case(case: &Path, planner: Option<&str>, out: &Path) -> anyhow::Result<Vec<(String, f64)>> {
    let c = pdm::case::load_case(case).map_err(|e| anyhow::anyhow!("{}: {e}", case.display()))?;
    let (plan, title) = match planner {
        Some("pdm-closed") => {
            let p = pdm::closed::plan(&c.scene).map_err(|e| anyhow::anyhow!("pdm-closed: {e}"))?;
            (Trajectory { poses: p.poses }, "pdm-closed".to_string())
        }
        Some(other) => anyhow::bail!(
            "--navsim-case is planned by pdm-closed only (a case has no sensors for {other}); leave --planner out \
             to draw the case's own trajectory"
        ),
        None => {
            let t =
                c.trajectory.clone().context("the case has no `trajectory`: pass --planner pdm-closed to plan it")?;
            (t, "case trajectory".to_string())
        }
    };
    let scored = score::score(&c.scene, &plan).map(Scored::Pdms).map_err(|e| anyhow::anyhow!("scoring: {e}"))?;
    let reference = pdm::reference_poses(&c.scene).map_err(|e| anyhow::anyhow!("reference: {e}"))?;
    let name = case.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    let scores = scored.labelled();
    let drawing = Drawing {
        title,
        scene: Some(&c.scene),
        plan: Some(&plan.poses),
        reference: Some(&reference),
        scores: scores.clone(),
        notes: vec![name, format!("agents: {}, map polygons: {}", c.scene.agents.len(), c.scene.polygons.len())],
        ..Default::default()
    };
    let png = render::png(&drawing)?;
    std::fs::write(out, png).with_context(|| format!("writing {}", out.display()))?;
    Ok(scores)
}
