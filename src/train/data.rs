//! Training samples on disk: one safetensors file per scene holding the network's inputs and its
//! targets with NAVSIM's names and a batch dimension of 1 (`camera_feature`, `lidar_feature`,
//! `status_feature`, `trajectory`, `agent_states`, `agent_labels`, `bev_semantic_map`), so that a sample
//! is also a valid `--input` and `--targets` file for `drama model loss`. Beside it, optionally, the
//! scene it was made from (for the validation PDMS); that part is parsed above this layer.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, Result, bail};
use candle_core::{DType, Device, Tensor};

use crate::scene::context::ScoringScene;
use crate::train::targets::{SceneTargets, TargetConfig, Targets, read_safetensors};

/// Suffix of a sample file.
pub const SAMPLE_SUFFIX: &str = ".sample.safetensors";

/// One scene for training or validation.
#[derive(Debug, Clone)]
pub struct Sample {
    /// Its features and targets.
    pub path: PathBuf,
    /// The scene, when it can be scored (validation PDMS).
    pub scoring: Option<Arc<ScoringScene>>,
}

/// The sample files of a directory, sorted by name.
pub fn sample_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut out: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("reading the data directory {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.ends_with(SAMPLE_SUFFIX)))
        .collect();
    out.sort();
    if out.is_empty() {
        bail!("{} holds no *{SAMPLE_SUFFIX} files (make them with `drama synth --count N --out DIR`)", dir.display());
    }
    Ok(out)
}

/// Writes one sample: the three input tensors (`camera` `[C,H,W]`, `lidar` `[C,H,W]`, `status` `[8]`, f32)
/// and the scene's targets, made with `cfg`.
pub fn write_sample(
    path: &Path,
    camera: &Tensor,
    lidar: &Tensor,
    status: &Tensor,
    targets: &SceneTargets,
    cfg: &TargetConfig,
) -> Result<()> {
    let t = Targets::stack(std::slice::from_ref(targets), cfg, &Device::Cpu)?;
    let mut m: HashMap<String, Tensor> = HashMap::new();
    m.insert("camera_feature".into(), camera.unsqueeze(0)?);
    m.insert("lidar_feature".into(), lidar.unsqueeze(0)?);
    m.insert("status_feature".into(), status.unsqueeze(0)?);
    m.insert("trajectory".into(), t.trajectory);
    m.insert("agent_states".into(), t.agent_states);
    m.insert("agent_labels".into(), t.agent_labels.to_dtype(DType::U8)?);
    m.insert("bev_semantic_map".into(), t.bev_semantic_map.to_dtype(DType::I64)?);
    candle_core::safetensors::save(&m, path).with_context(|| format!("writing {}", path.display()))
}

/// A batch read from sample files: inputs and targets concatenated along the batch dimension.
#[derive(Debug, Clone)]
pub struct Batch {
    /// `[B, 3, H, W]`.
    pub camera: Tensor,
    /// `[B, C, H, W]`.
    pub lidar: Tensor,
    /// `[B, 8]`.
    pub status: Tensor,
    /// The targets.
    pub targets: Targets,
}

/// Reads and concatenates the samples at `paths`.
pub fn load_batch(paths: &[&Path], dev: &Device) -> Result<Batch> {
    let mut parts: HashMap<&'static str, Vec<Tensor>> = HashMap::new();
    const NAMES: [&str; 7] = [
        "camera_feature",
        "lidar_feature",
        "status_feature",
        "trajectory",
        "agent_states",
        "agent_labels",
        "bev_semantic_map",
    ];
    for p in paths {
        let mut t = read_safetensors(p)?;
        for name in NAMES {
            let v = t.remove(name).with_context(|| format!("sample {} lacks tensor {name:?}", p.display()))?;
            let v = match name {
                "bev_semantic_map" => v.to_dtype(DType::U32)?,
                _ => v.to_dtype(DType::F32)?,
            };
            parts.entry(name).or_default().push(v);
        }
    }
    let mut cat = |name: &str| -> Result<Tensor> {
        let v = parts.remove(name).unwrap_or_default();
        Tensor::cat(&v, 0)
            .and_then(|t| t.to_device(dev))
            .with_context(|| format!("stacking {name:?} (samples of different sizes?)"))
    };
    Ok(Batch {
        camera: cat("camera_feature")?,
        lidar: cat("lidar_feature")?,
        status: cat("status_feature")?,
        targets: Targets {
            trajectory: cat("trajectory")?,
            agent_states: cat("agent_states")?,
            agent_labels: cat("agent_labels")?,
            bev_semantic_map: cat("bev_semantic_map")?,
        },
    })
}
