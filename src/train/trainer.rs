//! The training loop: epochs of shuffled batches through the network in training mode (dropout, feature
//! state dropout, BatchNorm batch statistics with the running ones updated), TransFuser's loss, AdamW with
//! the cosine schedule per epoch; after each epoch the validation loss and PDMS, a checkpoint, the metrics
//! and a plot in the run directory. A run resumes from its directory exactly where its last epoch ended.
//! With [`TrainConfig::freeze_trunks`] the steps run the decoder side alone on fused features computed
//! once, and [`TrainConfig::trajectory_loss`] picks the trajectory term the steps differentiate.
//!
//! The run directory holds `config.json` (this run's [`TrainConfig`]), `model.safetensors` (the weights with
//! the official names, servable as they are), `model-config.json`, `optimizer.safetensors`, `state.json`,
//! `metrics.csv`, `metrics.json` and `curves.png`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use serde::{Deserialize, Serialize};

use crate::features::{STATUS_ACCELERATION, STATUS_LEN};
use crate::model::weights::{self, Prng};
use crate::model::{ConvBackend, DramaModel, ModelConfig, ModelOutput, Precision, rng};
use crate::render::chart;
use crate::scene::context::Trajectory;
use crate::train::data::{Batch, Sample, load_batch};
use crate::train::loss::{LossWeights, TrajectoryLoss, check_objective, decoder_loss, objective, transfuser_loss};
use crate::train::optim::{AdamW, AdamWConfig, cosine_lr};
use crate::train::targets::Targets;

/// Everything that defines a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    /// The network.
    pub model: ModelConfig,
    /// Epochs in all (a resumed run may raise it).
    pub epochs: usize,
    /// Samples per step.
    pub batch_size: usize,
    /// At most this many steps per epoch (`None`: the whole training set).
    pub steps_per_epoch: Option<usize>,
    /// AdamW.
    pub optimizer: AdamWConfig,
    /// The cosine schedule's `T_max` in epochs (DRAMA: 128).
    pub t_max: usize,
    /// Seeds the initialisation, the sample order and the dropout / FSD masks.
    pub seed: u64,
    /// Loss weights.
    pub loss_weights: LossWeights,
    /// Train the decoder side only (BEV downscale, status encoding, embeddings, decoder, trajectory and
    /// agent heads). The trunks, the fusion, the FPN and the BEV semantic head stay as initialised, and
    /// the fused features they produce are computed once per training sample in inference mode, which
    /// makes a step far cheaper than a full one. The BEV semantic term is then constant and left out.
    #[serde(default)]
    pub freeze_trunks: bool,
    /// What the trajectory term of the differentiated objective measures (official: L1). The reported
    /// terms are always NAVSIM's.
    #[serde(default)]
    pub trajectory_loss: TrajectoryLoss,
    /// The quantile of the expert's `x` that the trajectory term aims at (see [`objective`]): 0.5, the
    /// median, is NAVSIM's L1; below it a plan ahead of the expert costs more than one behind it.
    #[serde(default = "median")]
    pub x_quantile: f64,
    /// With initial weights: take only the frozen side (trunks, fusion, FPN, BEV semantic head) from
    /// them and start the decoder side from the seeded initialisation, as if it had never trained. A
    /// decoder trained with the status masked half the time (official FSD) has learned to plan without
    /// it; retraining that decoder with the status always present keeps its lateral output near zero,
    /// where a fresh one learns to follow a curve (README, "Plans that follow the road").
    #[serde(default)]
    pub seed_decoder: bool,
    /// The probability, per training sample and step, of zeroing the status's acceleration (a_x, a_y)
    /// before the network reads it (0: never). A status whose acceleration already says that the driver
    /// brakes or turns lets the decoder plan without looking; zeroing it in some samples asks the network
    /// to find the lead vehicle and the road's bend in the sensors, as it must when a client sends a zero
    /// acceleration. On frozen trunks the decoder alone does not manage it (README, "A status that does
    /// not say it all"). Inference never masks.
    #[serde(default)]
    pub accel_dropout: f64,
}

fn median() -> f64 {
    0.5
}

impl TrainConfig {
    /// DRAMA's recipe for `model`: AdamW 1e-4 / 0.01, cosine with `T_max` 128, the official loss weights.
    pub fn new(model: ModelConfig, epochs: usize, batch_size: usize, seed: u64) -> Self {
        Self {
            model,
            epochs,
            batch_size,
            steps_per_epoch: None,
            optimizer: AdamWConfig::default(),
            t_max: 128,
            seed,
            loss_weights: LossWeights::default(),
            freeze_trunks: false,
            trajectory_loss: TrajectoryLoss::L1,
            x_quantile: 0.5,
            seed_decoder: false,
            accel_dropout: 0.0,
        }
    }
}

/// Mean loss terms over an epoch or a validation pass: trajectory, agent_class, agent_box, bev_semantic,
/// total.
pub type Terms = [f64; 5];

/// One epoch's figures.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochMetrics {
    /// Epoch index (0-based).
    pub epoch: usize,
    /// Optimiser steps after this epoch.
    pub step: u64,
    /// Learning rate used in this epoch.
    pub lr: f64,
    /// Mean training terms (training mode, as the steps saw them).
    pub train: Terms,
    /// Mean validation terms (inference mode); `None` without a validation set.
    pub val: Option<Terms>,
    /// Mean PDMS of the model's plans on the validation scenes that can be scored.
    pub val_pdms: Option<f64>,
    /// How many validation scenes were scored.
    pub val_scored: usize,
    /// Training samples per second in this epoch.
    pub samples_per_s: f64,
    /// Wall time of the epoch, validation included.
    pub seconds: f64,
}

/// What a step reports to the progress display.
#[derive(Debug, Clone, Copy)]
pub struct StepReport {
    /// Epoch (0-based) and the run's epochs.
    pub epoch: usize,
    /// Epochs in all.
    pub epochs: usize,
    /// Step within the epoch (1-based) and the epoch's steps.
    pub step: usize,
    /// Steps in this epoch.
    pub steps: usize,
    /// This step's weighted loss.
    pub loss: f64,
    /// Samples per second so far in this epoch.
    pub samples_per_s: f64,
}

/// What is saved between epochs besides weights and optimiser.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct RunState {
    epochs_done: usize,
    step: u64,
    mask_rng: u64,
    metrics: Vec<EpochMetrics>,
}

/// A training run bound to its directory.
pub struct Trainer {
    cfg: TrainConfig,
    dir: PathBuf,
    varmap: VarMap,
    model: DramaModel,
    opt: AdamW,
    state: RunState,
}

const TRAINABLE_EXCLUDED: [&str; 3] = ["running_mean", "running_var", "num_batches_tracked"];

impl Trainer {
    /// Starts a run in `dir` (created; refused if it already holds a run) from the seeded initialisation,
    /// or from `init` (a weights file with the official names) when given.
    pub fn create(cfg: TrainConfig, dir: &Path, init: Option<&Path>) -> Result<Self> {
        cfg.model.validate()?;
        if cfg.batch_size == 0 || cfg.epochs == 0 {
            bail!("batch size and epochs must be at least 1");
        }
        check_objective(cfg.trajectory_loss, cfg.x_quantile)?;
        check_accel_dropout(cfg.accel_dropout, cfg.model.status_dim)?;
        if dir.join("state.json").exists() {
            bail!("{} already holds a run: resume it, or pick another directory", dir.display());
        }
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        if cfg.seed_decoder && init.is_none() {
            bail!("seeding the decoder side needs initial weights for the rest (--init)");
        }
        let tensors = match init {
            Some(p) => {
                let mut t = weights::read_tensors(p)?;
                weights::check_tensors(&cfg.model, &t).with_context(|| format!("initial weights {}", p.display()))?;
                if cfg.seed_decoder {
                    for (k, v) in weights::init(&cfg.model, cfg.seed)? {
                        if !is_frozen_side(&k) {
                            t.insert(k, v);
                        }
                    }
                }
                t
            }
            None => weights::init(&cfg.model, cfg.seed)?,
        };
        let varmap = weights::to_varmap(&tensors, &Device::Cpu)?;
        let model = DramaModel::new(&cfg.model, VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu))?;
        let opt = AdamW::new(trainable(&varmap, cfg.freeze_trunks)?, cfg.optimizer)?;
        let state = RunState { epochs_done: 0, step: 0, mask_rng: cfg.seed ^ 0x6d61_736b, metrics: Vec::new() };
        let t = Self { cfg, dir: dir.to_path_buf(), varmap, model, opt, state };
        std::fs::write(dir.join("config.json"), serde_json::to_vec_pretty(&t.cfg)?)?;
        Ok(t)
    }

    /// Reopens the run in `dir` after its last finished epoch; `epochs` raises (or lowers) the total.
    pub fn resume(dir: &Path, epochs: Option<usize>) -> Result<Self> {
        let read = |name: &str| -> Result<Vec<u8>> {
            std::fs::read(dir.join(name))
                .with_context(|| format!("{} is not a run directory (no {name})", dir.display()))
        };
        let mut cfg: TrainConfig = serde_json::from_slice(&read("config.json")?)?;
        let state: RunState = serde_json::from_slice(&read("state.json")?)?;
        if let Some(e) = epochs {
            cfg.epochs = e;
        }
        let mut varmap = weights::to_varmap(&weights::init(&cfg.model, cfg.seed)?, &Device::Cpu)?;
        varmap.load(dir.join("model.safetensors")).context("restoring the weights")?;
        let model = DramaModel::new(&cfg.model, VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu))?;
        let mut opt = AdamW::new(trainable(&varmap, cfg.freeze_trunks)?, cfg.optimizer)?;
        opt.load(&dir.join("optimizer.safetensors"))?;
        if opt.step != state.step {
            bail!("optimizer.safetensors is at step {}, state.json at {}", opt.step, state.step);
        }
        std::fs::write(dir.join("config.json"), serde_json::to_vec_pretty(&cfg)?)?;
        Ok(Self { cfg, dir: dir.to_path_buf(), varmap, model, opt, state })
    }

    /// The network being trained (usable for inference with `forward_t(.., false)`).
    pub fn model(&self) -> &DramaModel {
        &self.model
    }

    /// The run's configuration.
    pub fn config(&self) -> &TrainConfig {
        &self.cfg
    }

    /// The metrics of every finished epoch.
    pub fn metrics(&self) -> &[EpochMetrics] {
        &self.state.metrics
    }

    /// Number of trainable parameters (elements).
    pub fn parameter_count(&self) -> usize {
        self.opt.parameter_count()
    }

    /// Runs the remaining epochs over `train`, validating on `val` after each.
    pub fn run(&mut self, train: &[Sample], val: &[Sample], mut progress: impl FnMut(&StepReport)) -> Result<()> {
        if train.is_empty() {
            bail!("the training set is empty");
        }
        let dev = Device::Cpu;
        let cache = if self.cfg.freeze_trunks { Some(self.fused_features(train)?) } else { None };
        rng::seed(self.state.mask_rng);
        while self.state.epochs_done < self.cfg.epochs {
            let epoch = self.state.epochs_done;
            let t0 = Instant::now();
            let lr = cosine_lr(self.cfg.optimizer.lr, epoch, self.cfg.t_max);
            self.opt.cfg.lr = lr;
            let order = shuffled(train.len(), self.cfg.seed, epoch);
            let mut batches: Vec<&[usize]> = order.chunks(self.cfg.batch_size).collect();
            if let Some(n) = self.cfg.steps_per_epoch {
                batches.truncate(n.max(1));
            }
            let steps = batches.len();
            let (mut sums, mut seen) = ([0.0; 5], 0usize);
            for (i, idx) in batches.iter().enumerate() {
                let w = &self.cfg.loss_weights;
                let (terms, traj, target) = match &cache {
                    Some(cache) => {
                        let b = Fused::batch(cache, idx)?;
                        let status = mask_acceleration(&b.status, self.cfg.accel_dropout)?;
                        let (traj, states, logits) = self.model.forward_from_fused(&b.fused, &status, true)?;
                        (decoder_loss(&traj, &states, &logits, &b.targets, w)?, traj, b.targets.trajectory)
                    }
                    None => {
                        let paths: Vec<&Path> = idx.iter().map(|&k| train[k].path.as_path()).collect();
                        let b = load_batch(&paths, &dev)?;
                        let status = mask_acceleration(&b.status, self.cfg.accel_dropout)?;
                        let out = self.model.forward_t(&b.camera, &b.lidar, &status, true)?;
                        (transfuser_loss(&out, &b.targets, w)?, out.trajectory, b.targets.trajectory)
                    }
                };
                let grads =
                    objective(&terms, &traj, &target, w, self.cfg.trajectory_loss, self.cfg.x_quantile)?.backward()?;
                self.opt.step(&grads)?;
                let v = terms.values()?;
                if !v[4].is_finite() {
                    bail!("the loss is not finite at epoch {epoch}, step {} ({v:?})", i + 1);
                }
                for k in 0..5 {
                    sums[k] += v[k] * idx.len() as f64;
                }
                seen += idx.len();
                progress(&StepReport {
                    epoch,
                    epochs: self.cfg.epochs,
                    step: i + 1,
                    steps,
                    loss: v[4],
                    samples_per_s: seen as f64 / t0.elapsed().as_secs_f64().max(1e-9),
                });
            }
            let samples_per_s = seen as f64 / t0.elapsed().as_secs_f64().max(1e-9);
            let train_terms = sums.map(|s| s / seen.max(1) as f64);
            let (val_terms, val_pdms, val_scored) = self.validate(val)?;
            self.state.step = self.opt.step;
            self.state.epochs_done += 1;
            self.state.mask_rng = rng::state();
            self.state.metrics.push(EpochMetrics {
                epoch,
                step: self.opt.step,
                lr,
                train: train_terms,
                val: val_terms,
                val_pdms,
                val_scored,
                samples_per_s,
                seconds: t0.elapsed().as_secs_f64(),
            });
            self.save()?;
        }
        Ok(())
    }

    /// The fused feature of every training sample, from the trunks in inference mode on the packed NHWC
    /// backend (a copy of the model: the trainer's own keeps the candle path, whose decoder changes).
    fn fused_features(&self, train: &[Sample]) -> Result<Vec<Fused>> {
        let fast = self.model.clone().with_conv_backend(ConvBackend::Nhwc, Precision::Fp32)?;
        let mut out = Vec::with_capacity(train.len());
        for chunk in train.chunks(self.cfg.batch_size.max(8)) {
            let paths: Vec<&Path> = chunk.iter().map(|s| s.path.as_path()).collect();
            let b = load_batch(&paths, &Device::Cpu)?;
            let fused = fast.forward_fused(&b.camera, &b.lidar)?;
            for i in 0..chunk.len() {
                let one = |t: &Tensor| t.narrow(0, i, 1)?.contiguous();
                out.push(Fused {
                    fused: one(&fused)?,
                    status: one(&b.status)?,
                    targets: Targets {
                        trajectory: one(&b.targets.trajectory)?,
                        agent_states: one(&b.targets.agent_states)?,
                        agent_labels: one(&b.targets.agent_labels)?,
                        bev_semantic_map: Tensor::zeros((1, 0, 0), DType::U32, &Device::Cpu)?,
                    },
                });
            }
        }
        Ok(out)
    }

    /// Validation loss (inference mode) and the mean PDMS of the planned trajectories.
    fn validate(&self, val: &[Sample]) -> Result<(Option<Terms>, Option<f64>, usize)> {
        if val.is_empty() {
            return Ok((None, None, 0));
        }
        let (mut sums, mut pdms, mut scored) = ([0.0; 5], 0.0, 0usize);
        for chunk in val.chunks(self.cfg.batch_size) {
            let paths: Vec<&Path> = chunk.iter().map(|s| s.path.as_path()).collect();
            let b: Batch = load_batch(&paths, &Device::Cpu)?;
            let out: ModelOutput = self.model.forward_t(&b.camera, &b.lidar, &b.status, false)?;
            let v = transfuser_loss(&out, &b.targets, &self.cfg.loss_weights)?.values()?;
            for k in 0..5 {
                sums[k] += v[k] * chunk.len() as f64;
            }
            let traj: Vec<Vec<Vec<f32>>> = out.trajectory.to_vec3()?;
            for (s, poses) in chunk.iter().zip(traj) {
                let Some(scene) = &s.scoring else { continue };
                let plan = Trajectory {
                    poses: poses.iter().map(|p| [f64::from(p[0]), f64::from(p[1]), f64::from(p[2])]).collect(),
                };
                if let Ok(r) = crate::pdm::score(scene, &plan) {
                    pdms += r.score;
                    scored += 1;
                }
            }
        }
        let mean = sums.map(|s| s / val.len() as f64);
        Ok((Some(mean), (scored > 0).then(|| pdms / scored as f64), scored))
    }

    /// Writes the checkpoint, the state, the metrics and the plot.
    fn save(&self) -> Result<()> {
        let d = &self.dir;
        // Write then rename, so that an interrupted save leaves the previous checkpoint whole.
        let tmp = d.join("model.safetensors.tmp");
        self.varmap.save(&tmp)?;
        std::fs::rename(&tmp, d.join("model.safetensors"))?;
        std::fs::write(d.join("model-config.json"), serde_json::to_vec_pretty(&self.cfg.model)?)?;
        let tmp = d.join("optimizer.safetensors.tmp");
        self.opt.save(&tmp)?;
        std::fs::rename(&tmp, d.join("optimizer.safetensors"))?;
        std::fs::write(d.join("state.json"), serde_json::to_vec_pretty(&self.state)?)?;
        std::fs::write(d.join("metrics.json"), serde_json::to_vec_pretty(&self.state.metrics)?)?;
        let mut csv = String::from(
            "epoch,step,lr,train_trajectory,train_agent_class,train_agent_box,train_bev_semantic,train_total,\
             val_trajectory,val_agent_class,val_agent_box,val_bev_semantic,val_total,val_pdms,val_scored,samples_per_s,seconds\n",
        );
        for m in &self.state.metrics {
            let val = m.val.map_or_else(|| ",,,,".to_string(), |v| v.map(|x| format!("{x:.6}")).join(","));
            let pdms = m.val_pdms.map_or_else(String::new, |p| format!("{p:.6}"));
            csv.push_str(&format!(
                "{},{},{:e},{},{val},{pdms},{},{:.3},{:.1}\n",
                m.epoch,
                m.step,
                m.lr,
                m.train.map(|x| format!("{x:.6}")).join(","),
                m.val_scored,
                m.samples_per_s,
                m.seconds
            ));
        }
        std::fs::write(d.join("metrics.csv"), csv)?;
        std::fs::write(d.join("curves.png"), curves_png(&self.state.metrics).map_err(anyhow::Error::msg)?)?;
        Ok(())
    }
}

/// One training sample with frozen trunks: its fused feature `[1, C, h, w]`, status and decoder targets
/// (the BEV map left empty).
struct Fused {
    fused: Tensor,
    status: Tensor,
    targets: Targets,
}

impl Fused {
    /// The samples `idx` of `cache` stacked along the batch.
    fn batch(cache: &[Fused], idx: &[usize]) -> Result<Fused> {
        let cat = |f: &dyn Fn(&Fused) -> &Tensor| -> Result<Tensor> {
            Ok(Tensor::cat(&idx.iter().map(|&k| f(&cache[k])).collect::<Vec<_>>(), 0)?)
        };
        Ok(Fused {
            fused: cat(&|c| &c.fused)?,
            status: cat(&|c| &c.status)?,
            targets: Targets {
                trajectory: cat(&|c| &c.targets.trajectory)?,
                agent_states: cat(&|c| &c.targets.agent_states)?,
                agent_labels: cat(&|c| &c.targets.agent_labels)?,
                bev_semantic_map: Tensor::zeros((idx.len(), 0, 0), DType::U32, &Device::Cpu)?,
            },
        })
    }
}

/// Refuses an acceleration dropout outside [0, 1) or on a status without NAVSIM's 8 values.
pub(super) fn check_accel_dropout(p: f64, status_dim: usize) -> Result<()> {
    if !(0.0..1.0).contains(&p) {
        bail!("the acceleration dropout must lie in [0, 1), got {p}");
    }
    if p > 0.0 && status_dim != STATUS_LEN {
        bail!("the acceleration dropout needs NAVSIM's {STATUS_LEN}-value status, the model has {status_dim}");
    }
    Ok(())
}

/// `status` `[B, 8]` with the acceleration of each row zeroed with probability `p` (a draw per row from
/// the mask generator, so a run replays; nothing is drawn at `p` = 0, so runs without it are unchanged).
pub(super) fn mask_acceleration(status: &Tensor, p: f64) -> Result<Tensor> {
    if p <= 0.0 {
        return Ok(status.clone());
    }
    let b = status.dim(0)?;
    let keep = rng::uniform((b, 1), status.device())?.ge(p)?.to_dtype(status.dtype())?;
    let (start, len) = (STATUS_ACCELERATION.start, STATUS_ACCELERATION.len());
    let accel = status.narrow(1, start, len)?.broadcast_mul(&keep)?;
    Ok(Tensor::cat(&[status.narrow(1, 0, start)?, accel], 1)?)
}

/// Names of the parts that frozen trunks keep fixed: the trunks, fusion and FPN, and the BEV semantic head.
const FROZEN_PREFIXES: [&str; 2] = ["_backbone.", "_bev_semantic_head."];

/// Whether tensor `name` belongs to the side that `freeze_trunks` keeps fixed.
pub(super) fn is_frozen_side(name: &str) -> bool {
    FROZEN_PREFIXES.iter().any(|p| name.starts_with(p))
}

/// The variables AdamW updates: everything but BatchNorm's buffers, and with `freeze_trunks` only the
/// decoder side.
fn trainable(varmap: &VarMap, freeze_trunks: bool) -> Result<Vec<(String, Var)>> {
    let data = varmap.data().lock().map_err(|_| anyhow::anyhow!("variable map poisoned"))?;
    Ok(data
        .iter()
        .filter(|(k, _)| !TRAINABLE_EXCLUDED.iter().any(|x| k.ends_with(x)))
        .filter(|(k, _)| !freeze_trunks || !is_frozen_side(k))
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect())
}

/// The sample order of `epoch`: a Fisher–Yates shuffle seeded by the run's seed and the epoch.
fn shuffled(n: usize, seed: u64, epoch: usize) -> Vec<usize> {
    let mut rng = Prng::new(seed.wrapping_mul(0x9E37_79B9).wrapping_add(epoch as u64 + 1));
    let mut v: Vec<usize> = (0..n).collect();
    for i in (1..n).rev() {
        v.swap(i, (rng.next_u64() % (i as u64 + 1)) as usize);
    }
    v
}

/// The plot of a run: total loss (train and validation), each validation term, and the validation PDMS.
pub fn curves_png(metrics: &[EpochMetrics]) -> Result<Vec<u8>, String> {
    let pts = |f: &dyn Fn(&EpochMetrics) -> Option<f64>| -> Vec<(f64, f64)> {
        metrics.iter().filter_map(|m| f(m).map(|y| (m.epoch as f64, y))).collect()
    };
    let names = ["trajectory", "agent_class", "agent_box", "bev_semantic"];
    let colours = [[31, 119, 180], [255, 127, 14], [44, 160, 44], [148, 103, 189]];
    let total = chart::Panel {
        title: "weighted loss".into(),
        series: vec![
            chart::Series { label: "train".into(), rgb: [214, 39, 40], points: pts(&|m| Some(m.train[4])) },
            chart::Series { label: "validation".into(), rgb: [31, 119, 180], points: pts(&|m| m.val.map(|v| v[4])) },
        ],
        y_range: None,
    };
    let terms = chart::Panel {
        title: "validation terms (unweighted)".into(),
        series: (0..4)
            .map(|k| chart::Series { label: names[k].into(), rgb: colours[k], points: pts(&|m| m.val.map(|v| v[k])) })
            .collect(),
        y_range: None,
    };
    let pdms = chart::Panel {
        title: "validation PDMS".into(),
        series: vec![chart::Series { label: "PDMS".into(), rgb: [44, 160, 44], points: pts(&|m| m.val_pdms) }],
        y_range: Some((0.0, 1.0)),
    };
    chart::png(&[total, terms, pdms])
}
