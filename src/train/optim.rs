//! AdamW as torch implements it (decoupled weight decay on every parameter, bias-corrected moments), with
//! its state saved beside a checkpoint so that a resumed run continues exactly; and the cosine schedule
//! DRAMA steps once per epoch.

use std::collections::HashMap;
use std::path::Path;

use anyhow::{Context, Result, bail};
use candle_core::backprop::GradStore;
use candle_core::{DType, Tensor, Var};

/// AdamW's settings (torch's defaults, DRAMA's learning rate and weight decay).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AdamWConfig {
    /// Learning rate at epoch 0 (1e-4).
    pub lr: f64,
    /// β₁ (0.9).
    pub beta1: f64,
    /// β₂ (0.999).
    pub beta2: f64,
    /// ε (1e-8).
    pub eps: f64,
    /// Decoupled weight decay (0.01).
    pub weight_decay: f64,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        Self { lr: 1e-4, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.01 }
    }
}

/// `CosineAnnealingLR(T_max, eta_min = 0)` evaluated at `epoch`: `lr₀ · (1 + cos(π · epoch / T_max)) / 2`.
pub fn cosine_lr(lr0: f64, epoch: usize, t_max: usize) -> f64 {
    let t = epoch as f64 / t_max.max(1) as f64;
    lr0 * (1.0 + (std::f64::consts::PI * t).cos()) / 2.0
}

/// One parameter and its moments.
struct Slot {
    name: String,
    var: Var,
    m: Var,
    v: Var,
}

/// The optimiser over named parameters.
pub struct AdamW {
    slots: Vec<Slot>,
    /// Steps taken (torch's `state["step"]`).
    pub step: u64,
    /// Settings; `lr` is what the next step uses.
    pub cfg: AdamWConfig,
}

impl AdamW {
    /// An optimiser over `params` (name, variable), moments at zero.
    pub fn new(mut params: Vec<(String, Var)>, cfg: AdamWConfig) -> Result<Self> {
        params.sort_by(|a, b| a.0.cmp(&b.0));
        let slots = params
            .into_iter()
            .map(|(name, var)| {
                let z = || Var::zeros(var.shape(), DType::F32, var.device());
                Ok(Slot { m: z()?, v: z()?, name, var })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { slots, step: 0, cfg })
    }

    /// Number of parameters (elements) it updates.
    pub fn parameter_count(&self) -> usize {
        self.slots.iter().map(|s| s.var.elem_count()).sum()
    }

    /// One update from `grads`; a parameter without a gradient is left alone (torch skips parameters
    /// whose `.grad` is None, decay included).
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        self.step += 1;
        let c = self.cfg;
        let bc1 = 1.0 - c.beta1.powi(self.step as i32);
        let bc2 = 1.0 - c.beta2.powi(self.step as i32);
        let step_size = c.lr / bc1;
        for s in &self.slots {
            let Some(g) = grads.get(s.var.as_tensor()) else { continue };
            let m = ((s.m.as_tensor() * c.beta1)? + (g * (1.0 - c.beta1))?)?;
            let v = ((s.v.as_tensor() * c.beta2)? + (g.sqr()? * (1.0 - c.beta2))?)?;
            let denom = ((v.sqrt()? / bc2.sqrt())? + c.eps)?;
            let p = (s.var.as_tensor() * (1.0 - c.lr * c.weight_decay))?;
            let p = (p - (m.div(&denom)? * step_size)?)?;
            s.m.set(&m)?;
            s.v.set(&v)?;
            s.var.set(&p)?;
        }
        Ok(())
    }

    /// Writes the moments and the step count (`m.<name>`, `v.<name>`, `step`).
    pub fn save(&self, path: &Path) -> Result<()> {
        let mut t: HashMap<String, Tensor> = HashMap::new();
        for s in &self.slots {
            t.insert(format!("m.{}", s.name), s.m.as_tensor().clone());
            t.insert(format!("v.{}", s.name), s.v.as_tensor().clone());
        }
        t.insert("step".into(), Tensor::new(&[self.step as i64], &candle_core::Device::Cpu)?);
        candle_core::safetensors::save(&t, path).with_context(|| format!("writing {}", path.display()))
    }

    /// Restores what [`save`](Self::save) wrote; every parameter must be there with its shape.
    pub fn load(&mut self, path: &Path) -> Result<()> {
        let t = candle_core::safetensors::load(path, &candle_core::Device::Cpu)
            .with_context(|| format!("reading optimiser state {}", path.display()))?;
        for s in &self.slots {
            for (key, dst) in [(format!("m.{}", s.name), &s.m), (format!("v.{}", s.name), &s.v)] {
                let src = t.get(&key).with_context(|| format!("optimiser state {} lacks {key}", path.display()))?;
                if src.dims() != dst.dims() {
                    bail!("optimiser state {key} has shape {:?}, the parameter {:?}", src.dims(), dst.dims());
                }
                dst.set(&src.to_dtype(DType::F32)?)?;
            }
        }
        let step = t.get("step").with_context(|| format!("optimiser state {} lacks step", path.display()))?;
        self.step = step.to_vec1::<i64>()?.first().copied().unwrap_or(0).max(0) as u64;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use candle_core::Device;

    use super::*;

    /// Two steps on f(p) = Σ p², against torch.optim.AdamW's update written out by hand.
    #[test]
    fn matches_torchs_update() {
        let p0 = [1.0f64, -2.0, 0.5];
        let var = Var::new(&[1.0f32, -2.0, 0.5], &Device::Cpu).unwrap();
        let cfg = AdamWConfig { lr: 0.1, ..Default::default() };
        let mut opt = AdamW::new(vec![("p".into(), var.clone())], cfg).unwrap();
        let (mut p, mut m, mut v) = (p0, [0.0; 3], [0.0; 3]);
        for t in 1..=2 {
            let loss = var.as_tensor().sqr().unwrap().sum_all().unwrap();
            opt.step(&loss.backward().unwrap()).unwrap();
            for i in 0..3 {
                let g = 2.0 * p[i];
                p[i] *= 1.0 - cfg.lr * cfg.weight_decay;
                m[i] = cfg.beta1 * m[i] + (1.0 - cfg.beta1) * g;
                v[i] = cfg.beta2 * v[i] + (1.0 - cfg.beta2) * g * g;
                let bc1 = 1.0 - cfg.beta1.powi(t);
                let bc2 = 1.0 - cfg.beta2.powi(t);
                p[i] -= cfg.lr / bc1 * m[i] / (v[i].sqrt() / bc2.sqrt() + cfg.eps);
            }
        }
        let got = var.as_tensor().to_vec1::<f32>().unwrap();
        for i in 0..3 {
            assert!((f64::from(got[i]) - p[i]).abs() < 1e-6, "{got:?} vs {p:?}");
        }
        assert_eq!(opt.step, 2);
    }

    #[test]
    fn state_round_trips_and_a_resumed_optimiser_continues_identically() {
        let dir = std::env::temp_dir().join(format!("drama-adamw-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let run = |steps: usize, a: &Var, opt: &mut AdamW| {
            for _ in 0..steps {
                let loss = (a.as_tensor() - 3.0).unwrap().sqr().unwrap().sum_all().unwrap();
                opt.step(&loss.backward().unwrap()).unwrap();
            }
        };
        let a = Var::new(&[0.0f32, 1.0], &Device::Cpu).unwrap();
        let mut o = AdamW::new(vec![("a".into(), a.clone())], AdamWConfig { lr: 0.05, ..Default::default() }).unwrap();
        run(5, &a, &mut o);
        // Split: 2 steps, save, a fresh optimiser on a copy restores and runs 3 more.
        let b = Var::new(&[0.0f32, 1.0], &Device::Cpu).unwrap();
        let mut o1 = AdamW::new(vec![("a".into(), b.clone())], AdamWConfig { lr: 0.05, ..Default::default() }).unwrap();
        run(2, &b, &mut o1);
        let path = dir.join("opt.safetensors");
        o1.save(&path).unwrap();
        let c = Var::from_tensor(&b.as_tensor().copy().unwrap()).unwrap();
        let mut o2 = AdamW::new(vec![("a".into(), c.clone())], AdamWConfig { lr: 0.05, ..Default::default() }).unwrap();
        o2.load(&path).unwrap();
        assert_eq!(o2.step, 2);
        run(3, &c, &mut o2);
        assert_eq!(a.as_tensor().to_vec1::<f32>().unwrap(), c.as_tensor().to_vec1::<f32>().unwrap());
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn cosine_schedule() {
        assert_eq!(cosine_lr(1e-4, 0, 128), 1e-4);
        assert!((cosine_lr(1e-4, 64, 128) - 5e-5).abs() < 1e-12);
        assert!(cosine_lr(1e-4, 128, 128).abs() < 1e-12);
        // DRAMA's 30 epochs of T_max 128 end near 0.87e-4.
        assert!((cosine_lr(1e-4, 30, 128) - 0.87e-4).abs() < 0.005e-4);
    }
}
