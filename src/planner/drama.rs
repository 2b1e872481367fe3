//! The learned planners (DRAMA, TransFuser and the ablations): the candle network behind the planner trait.
//! One forward pass per batch; the immutable weights are shared by every worker thread.

use std::{path::Path, sync::Arc};

use anyhow::Context as _;

use candle_core::{Device, Tensor};
use sha2::{Digest, Sha256};

use super::{ModelDescription, PlanError, PlanInput, Planner, PlannerInfo, PlannerNeeds};
use crate::{
    features::{CAMERA_HEIGHT, CAMERA_WIDTH, LIDAR_SIZE, STATUS_LEN},
    model::{BatchNormMode, ConvBackend, DramaModel, ModelConfig, Precision, shipped::ShippedModel, weights},
    scene::{
        context::{PLAN_POSES, Trajectory},
        sensors::{DrivingCommand, EgoStatus},
    },
};

/// How the network's trunks run (see [`DramaModel::set_conv_backend`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Runtime {
    /// Convolution implementation.
    pub conv_backend: ConvBackend,
    /// Requested precision.
    pub precision: Precision,
}

/// A model variant served as a planner named after the variant.
pub struct ModelPlanner {
    model: Arc<DramaModel>,
    desc: ModelDescription,
    device: Device,
}

impl ModelPlanner {
    /// Builds the planner for `cfg` from a weights file (safetensors or an official PyTorch/Lightning
    /// checkpoint), or from the seeded initialisation when none is given. BatchNorm is folded for inference and the
    /// trunks are set up as `runtime` asks.
    pub fn load(cfg: ModelConfig, weights_path: Option<&Path>, seed: u64, runtime: Runtime) -> anyhow::Result<Self> {
        check_inputs(&cfg)?;
        let device = Device::Cpu;
        let (model, weights_source, weights_sha256) = match weights_path {
            Some(path) => {
                let loaded = weights::load(&cfg, path, &device)?;
                (loaded.model, loaded.source, loaded.sha256)
            }
            None => {
                let tensors = weights::init(&cfg, seed)?;
                let sha = tensors_sha256(&tensors)?;
                let model = weights::model_from_tensors(&cfg, &tensors, BatchNormMode::Folded, &device)?;
                (model, format!("seeded-init:{seed}"), sha)
            }
        };
        Self::finish(cfg, model, weights_source, weights_sha256, String::new(), runtime)
    }

    /// Builds the planner for a model compiled into the binary (`models/`), with its trained weights; the
    /// description carries its card's training note.
    pub fn shipped(shipped: &'static ShippedModel, runtime: Runtime) -> anyhow::Result<Self> {
        let cfg = shipped.config()?;
        check_inputs(&cfg)?;
        let card = shipped.card()?;
        let sha = shipped.sha256();
        anyhow::ensure!(
            sha == card.sha256,
            "the embedded models/{}.safetensors hashes to {sha}, but its card says {}",
            shipped.name,
            card.sha256
        );
        let device = Device::Cpu;
        let tensors = shipped.tensors(&device)?;
        let model = weights::model_from_tensors(&cfg, &tensors, BatchNormMode::Folded, &device)
            .with_context(|| format!("loading the shipped model {}", shipped.name))?;
        Self::finish(cfg, model, shipped.source(), sha, card.training, runtime)
    }

    fn finish(
        cfg: ModelConfig,
        model: DramaModel,
        weights_source: String,
        weights_sha256: String,
        training: String,
        runtime: Runtime,
    ) -> anyhow::Result<Self> {
        let parameters = weights::parameter_count(&cfg)?;
        let model = model.with_conv_backend(runtime.conv_backend, runtime.precision)?;
        let rt = model.trunk_runtime();
        tracing::info!(
            conv_backend = %rt.conv_backend,
            precision = %rt.precision,
            kernel = rt.isa,
            conv3x3 = %rt.conv3x3,
            "model trunks"
        );
        let desc = ModelDescription {
            variant: cfg.variant.clone(),
            parameters,
            weights_source,
            weights_sha256,
            config_json: serde_json::to_string(&cfg)?,
            precision: rt.precision.to_string(),
            conv_backend: rt.conv_backend.to_string(),
            kernel: rt.isa.to_string(),
            conv3x3: rt.conv3x3.to_string(),
            training,
        };
        Ok(Self { model: Arc::new(model), desc, device: Device::Cpu })
    }

    /// The model configuration.
    pub fn config(&self) -> &ModelConfig {
        self.model.config()
    }

    /// The LiDAR raster channels the network reads (2 with NAVSIM's ground plane).
    pub fn lidar_channels(&self) -> usize {
        self.model.config().lidar_channels
    }

    fn forward(&self, inputs: &[PlanInput]) -> Result<Vec<Trajectory>, PlanError> {
        let b = inputs.len();
        let c = self.lidar_channels();
        let cam_len = 3 * CAMERA_HEIGHT * CAMERA_WIDTH;
        let lidar_len = c * LIDAR_SIZE * LIDAR_SIZE;
        let mut camera = Vec::with_capacity(b * cam_len);
        let mut lidar = Vec::with_capacity(b * lidar_len);
        let mut status = Vec::with_capacity(b * STATUS_LEN);
        for (i, input) in inputs.iter().enumerate() {
            let f = input
                .features
                .as_ref()
                .ok_or_else(|| PlanError::Internal(format!("input {i} of the batch has no features")))?;
            if f.camera.len() != cam_len || f.lidar.len() != lidar_len {
                return Err(PlanError::Internal(format!(
                    "input {i}: features of {} / {} floats, the network reads {cam_len} / {lidar_len}",
                    f.camera.len(),
                    f.lidar.len()
                )));
            }
            camera.extend_from_slice(&f.camera);
            lidar.extend_from_slice(&f.lidar);
            status.extend_from_slice(&f.status);
        }
        let internal = |e: candle_core::Error| PlanError::Internal(format!("model: {e}"));
        let camera = Tensor::from_vec(camera, (b, 3, CAMERA_HEIGHT, CAMERA_WIDTH), &self.device).map_err(internal)?;
        let lidar = Tensor::from_vec(lidar, (b, c, LIDAR_SIZE, LIDAR_SIZE), &self.device).map_err(internal)?;
        let status = Tensor::from_vec(status, (b, STATUS_LEN), &self.device).map_err(internal)?;
        // Only the trajectory: the BEV map and agent heads are not part of a plan.
        let trajectory = self.model.forward_trajectory(&camera, &lidar, &status).map_err(internal)?;
        let rows: Vec<Vec<Vec<f32>>> = trajectory.to_vec3().map_err(internal)?;
        rows.into_iter()
            .map(|poses| {
                if poses.len() != PLAN_POSES {
                    return Err(PlanError::Internal(format!("the network gave {} poses", poses.len())));
                }
                Ok(Trajectory {
                    poses: poses.iter().map(|p| [f64::from(p[0]), f64::from(p[1]), f64::from(p[2])]).collect(),
                })
            })
            .collect()
    }
}

/// The network must read NAVSIM's feature sizes, and a LiDAR raster of one or two channels.
fn check_inputs(cfg: &ModelConfig) -> anyhow::Result<()> {
    anyhow::ensure!(
        (cfg.camera_height, cfg.camera_width, cfg.lidar_height, cfg.lidar_width)
            == (CAMERA_HEIGHT, CAMERA_WIDTH, LIDAR_SIZE, LIDAR_SIZE),
        "the model config expects camera {}x{} and LiDAR {}x{}, but NAVSIM's features are {CAMERA_HEIGHT}x\
         {CAMERA_WIDTH} and {LIDAR_SIZE}x{LIDAR_SIZE}",
        cfg.camera_height,
        cfg.camera_width,
        cfg.lidar_height,
        cfg.lidar_width
    );
    anyhow::ensure!(matches!(cfg.lidar_channels, 1 | 2), "lidar_channels must be 1, or 2 with the ground plane");
    Ok(())
}

/// SHA-256 over the tensors sorted by name (name, shape, little-endian values), the checksum of weights
/// that exist only in memory (the seeded initialisation).
fn tensors_sha256(tensors: &std::collections::HashMap<String, Tensor>) -> anyhow::Result<String> {
    let mut names: Vec<&String> = tensors.keys().collect();
    names.sort();
    let mut h = Sha256::new();
    for name in names {
        let t = &tensors[name];
        h.update(name.as_bytes());
        for d in t.dims() {
            h.update((*d as u64).to_le_bytes());
        }
        let flat = t.flatten_all()?;
        match t.dtype() {
            candle_core::DType::I64 => flat.to_vec1::<i64>()?.iter().for_each(|v| h.update(v.to_le_bytes())),
            _ => {
                flat.to_dtype(candle_core::DType::F32)?.to_vec1::<f32>()?.iter().for_each(|v| h.update(v.to_le_bytes()))
            }
        }
    }
    Ok(hex::encode(h.finalize()))
}

impl Planner for ModelPlanner {
    fn info(&self) -> PlannerInfo {
        PlannerInfo {
            name: self.desc.variant.clone(),
            description: format!(
                "{} network ({} parameters; trunks {} {} on {})",
                self.desc.variant, self.desc.parameters, self.desc.conv_backend, self.desc.precision, self.desc.kernel
            ),
            needs: PlannerNeeds { sensors: true, scoring: false, lidar_ground_plane: self.lidar_channels() == 2 },
            model: Some(self.desc.clone()),
            batches: true,
        }
    }

    fn plan(&self, input: &PlanInput) -> Result<Trajectory, PlanError> {
        self.forward(std::slice::from_ref(input))?.pop().ok_or_else(|| PlanError::Internal("empty batch".into()))
    }

    fn plan_batch(&self, inputs: &[PlanInput]) -> Vec<Result<Trajectory, PlanError>> {
        match self.forward(inputs) {
            Ok(v) => v.into_iter().map(Ok).collect(),
            Err(e) => inputs.iter().map(|_| Err(e.clone())).collect(),
        }
    }

    fn warmup_input(&self) -> Option<PlanInput> {
        let status = EgoStatus { command: DrivingCommand::Straight, velocity: [5.0, 0.0], acceleration: [0.0, 0.0] };
        let features = crate::features::Features {
            camera: vec![0.0; 3 * CAMERA_HEIGHT * CAMERA_WIDTH],
            lidar: vec![0.0; self.lidar_channels() * LIDAR_SIZE * LIDAR_SIZE],
            lidar_channels: self.lidar_channels(),
            status: [0.0, 1.0, 0.0, 0.0, 5.0, 0.0, 0.0, 0.0],
            degraded: Vec::new(),
            timings: Default::default(),
        };
        Some(PlanInput { status, features: Some(Arc::new(features)), scoring: None })
    }
}

/// A configuration of `variant`'s code with small widths at NAVSIM's full input resolution: what the tests
/// serve, so a real network runs in milliseconds.
pub fn small_serving_config(variant: &str) -> anyhow::Result<ModelConfig> {
    let mut cfg = ModelConfig::small(variant)?;
    cfg.camera_height = CAMERA_HEIGHT;
    cfg.camera_width = CAMERA_WIDTH;
    cfg.lidar_height = LIDAR_SIZE;
    cfg.lidar_width = LIDAR_SIZE;
    cfg.img_anchors = (8, 32);
    cfg.lidar_anchors = (8, 8);
    cfg.validate()?;
    Ok(cfg)
}
