//! The training targets of a batch, with NAVSIM's names and shapes, and their safetensors form.

use std::collections::HashMap;
use std::path::Path;

use anyhow::{Context, Result, bail};
use candle_core::{DType, Device, Tensor};

/// The targets of one batch, with NAVSIM's names.
#[derive(Clone, Debug)]
pub struct Targets {
    /// `[B, 8, 3]` expert poses (x, y, heading), f32.
    pub trajectory: Tensor,
    /// `[B, N, 5]` boxes (x, y, heading, length, width), f32.
    pub agent_states: Tensor,
    /// `[B, N]` 1 where a box slot holds a vehicle, 0 otherwise, f32.
    pub agent_labels: Tensor,
    /// `[B, H, W]` class per BEV pixel, u32.
    pub bev_semantic_map: Tensor,
}

impl Targets {
    /// Reads `trajectory`, `agent_states`, `agent_labels` and `bev_semantic_map` from a safetensors
    /// file as torch writes them (labels as bool, u8 or float; the map as int64 or any integer type).
    pub fn load(path: &Path, dev: &Device) -> Result<Self> {
        let mut all = read_safetensors(path)?;
        let mut take = |name: &str| -> Result<Tensor> {
            all.remove(name).with_context(|| format!("targets file {} lacks tensor {name:?}", path.display()))
        };
        let trajectory = take("trajectory")?.to_dtype(DType::F32)?.to_device(dev)?;
        let agent_states = take("agent_states")?.to_dtype(DType::F32)?.to_device(dev)?;
        let agent_labels = take("agent_labels")?.to_dtype(DType::F32)?.to_device(dev)?;
        let map = take("bev_semantic_map")?;
        if map.dtype().is_float() {
            bail!("targets tensor \"bev_semantic_map\" must hold integer classes, not {:?}", map.dtype());
        }
        // Negative classes would wrap in the u32 cast: refuse them first.
        if map.to_dtype(DType::I64)?.min_all()?.to_scalar::<i64>()? < 0 {
            bail!("targets tensor \"bev_semantic_map\" holds a negative class");
        }
        let bev_semantic_map = map.to_dtype(DType::U32)?.to_device(dev)?;
        Ok(Self { trajectory, agent_states, agent_labels, bev_semantic_map })
    }

    /// Writes the targets (labels as u8, the map as int64, as NAVSIM stores them).
    pub fn save(&self, path: &Path) -> Result<()> {
        let mut m: HashMap<String, Tensor> = HashMap::new();
        m.insert("trajectory".into(), self.trajectory.clone());
        m.insert("agent_states".into(), self.agent_states.clone());
        m.insert("agent_labels".into(), self.agent_labels.to_dtype(DType::U8)?);
        m.insert("bev_semantic_map".into(), self.bev_semantic_map.to_dtype(DType::I64)?);
        candle_core::safetensors::save(&m, path).with_context(|| format!("writing {}", path.display()))
    }
}

/// Every tensor of a safetensors file on the CPU; `bool` tensors (which candle does not read) come back
/// as u8.
pub fn read_safetensors(path: &Path) -> Result<HashMap<String, Tensor>> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let st = safetensors::SafeTensors::deserialize(&bytes).with_context(|| format!("parsing {}", path.display()))?;
    let mut out = HashMap::new();
    for (name, view) in st.tensors() {
        let t = if view.dtype() == safetensors::Dtype::BOOL {
            let v: Vec<u8> = view.data().iter().map(|&b| u8::from(b != 0)).collect();
            Tensor::from_vec(v, view.shape(), &Device::Cpu)?
        } else {
            candle_core::safetensors::Load::load(&view, &Device::Cpu)
                .with_context(|| format!("tensor {name:?} of {}", path.display()))?
        };
        out.insert(name, t);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_torch_style_bool_and_int64_and_round_trips() {
        let dir = std::env::temp_dir().join(format!("drama-targets-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("t.safetensors");
        // A file as torch's safetensors writer makes it: bool labels, int64 map.
        let traj = vec![0.5f32; 8 * 3];
        let states = vec![1.0f32; 2 * 5];
        let labels = [1u8, 0u8];
        let map: Vec<i64> = vec![0, 1, 6, 3];
        let f32b = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        let i64b = map.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        let (tb, sb) = (f32b(&traj), f32b(&states));
        let views = vec![
            ("trajectory", safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![1, 8, 3], &tb).unwrap()),
            ("agent_states", safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![1, 2, 5], &sb).unwrap()),
            ("agent_labels", safetensors::tensor::TensorView::new(safetensors::Dtype::BOOL, vec![1, 2], &labels).unwrap()),
            ("bev_semantic_map", safetensors::tensor::TensorView::new(safetensors::Dtype::I64, vec![1, 2, 2], &i64b).unwrap()),
        ];
        safetensors::serialize_to_file(views, None, &p).unwrap();
        let t = Targets::load(&p, &Device::Cpu).unwrap();
        assert_eq!(t.agent_labels.to_vec2::<f32>().unwrap(), vec![vec![1.0, 0.0]]);
        assert_eq!(t.bev_semantic_map.flatten_all().unwrap().to_vec1::<u32>().unwrap(), vec![0, 1, 6, 3]);
        let q = dir.join("q.safetensors");
        t.save(&q).unwrap();
        let u = Targets::load(&q, &Device::Cpu).unwrap();
        assert_eq!(u.agent_labels.to_vec2::<f32>().unwrap(), vec![vec![1.0, 0.0]]);
        assert_eq!(u.trajectory.to_vec3::<f32>().unwrap(), t.trajectory.to_vec3::<f32>().unwrap());
        // Missing and float-typed maps are named.
        let mut m = read_safetensors(&q).unwrap();
        m.insert("bev_semantic_map".into(), Tensor::zeros((1, 2, 2), DType::F32, &Device::Cpu).unwrap());
        candle_core::safetensors::save(&m, &q).unwrap();
        let e = Targets::load(&q, &Device::Cpu).unwrap_err().to_string();
        assert!(e.contains("bev_semantic_map"), "{e}");
        m.remove("trajectory");
        candle_core::safetensors::save(&m, &q).unwrap();
        let e = Targets::load(&q, &Device::Cpu).unwrap_err().to_string();
        assert!(e.contains("trajectory"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
