//! The planners behind one trait, so the server, the CLI and the batcher call DRAMA, PDM-Closed and the
//! baselines the same way.

pub mod constant_velocity;
pub mod drama;
pub mod pdm_closed;

use std::{collections::BTreeMap, sync::Arc};

use crate::features::Features;
use crate::scene::{
    context::{ScoringScene, Trajectory},
    sensors::EgoStatus,
};

/// What a planner reads from a scene, so requests that lack it are refused before any work.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct PlannerNeeds {
    /// Cameras and LiDAR.
    pub sensors: bool,
    /// `scene.scoring` (map, route, agents).
    pub scoring: bool,
    /// Whether the LiDAR raster keeps NAVSIM's ground-plane channel (2 channels).
    pub lidar_ground_plane: bool,
}

/// A learned planner's model: variant, size, weights.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ModelDescription {
    /// The variant name (`drama`, `transfuser`, ...).
    pub variant: String,
    /// Exact parameter count.
    pub parameters: u64,
    /// Where the weights came from (`seeded-init:<seed>` or a path).
    pub weights_source: String,
    /// SHA-256 of the weights, hex.
    pub weights_sha256: String,
    /// The model config as JSON.
    pub config_json: String,
    /// Precision the trunks run at (`fp32`, `bf16`).
    pub precision: String,
    /// Trunk convolution implementation (`nhwc`, `candle`).
    pub conv_backend: String,
    /// Kernel instruction set of the trunks (`amx`, `amx-bf16x3`, `avx512-bf16`, `avx512`, `avx2`, `portable`, `candle`).
    pub kernel: String,
    /// How the 3×3 stride-1 convolutions of the trunks run (`winograd`, `direct`).
    pub conv3x3: String,
    /// How the weights were trained, for a shipped model (its card's note); empty otherwise.
    pub training: String,
}

/// What a planner says about itself.
#[derive(Debug, Clone, PartialEq)]
pub struct PlannerInfo {
    /// Name clients put in `options.planner`.
    pub name: String,
    /// One line for people.
    pub description: String,
    /// What it reads.
    pub needs: PlannerNeeds,
    /// The model, for learned planners.
    pub model: Option<ModelDescription>,
    /// Whether batches larger than one run faster per sample (model planners); rule-based ones get batch 1.
    pub batches: bool,
}

/// One scene, as a planner sees it.
#[derive(Debug, Clone)]
pub struct PlanInput {
    /// Ego status (velocity, acceleration, command).
    pub status: EgoStatus,
    /// The network's input tensors, for planners that read the sensors (built before queueing).
    pub features: Option<Arc<Features>>,
    /// The scoring part, for planners that need the map (PDM-Closed).
    pub scoring: Option<Arc<ScoringScene>>,
}

/// A planner's failure on one scene or one batch.
#[derive(Debug, Clone, thiserror::Error)]
pub enum PlanError {
    /// The scene cannot be planned (e.g. no route); the client's fault.
    #[error("{0}")]
    Unplannable(String),
    /// Something broke inside the planner.
    #[error("{0}")]
    Internal(String),
}

/// A planner. Implementations are immutable and shared by every worker thread.
pub trait Planner: Send + Sync + 'static {
    /// Name, needs and model description.
    fn info(&self) -> PlannerInfo;

    /// Plans one scene.
    fn plan(&self, input: &PlanInput) -> Result<Trajectory, PlanError>;

    /// Plans a batch; answer `i` belongs to input `i`. Model planners override this to run one forward pass.
    fn plan_batch(&self, inputs: &[PlanInput]) -> Vec<Result<Trajectory, PlanError>> {
        inputs.iter().map(|i| self.plan(i)).collect()
    }

    /// An input for the warm-up batch run before the server reports ready.
    fn warmup_input(&self) -> Option<PlanInput> {
        Some(PlanInput {
            status: EgoStatus {
                command: crate::scene::sensors::DrivingCommand::Straight,
                velocity: [5.0, 0.0],
                acceleration: [0.0, 0.0],
            },
            features: None,
            scoring: None,
        })
    }
}

/// A loaded planner with what it said about itself, asked once at registration (the request path reads it
/// for every request).
#[derive(Clone)]
pub struct Registered {
    /// The planner.
    pub planner: Arc<dyn Planner>,
    /// Its [`Planner::info`].
    pub info: PlannerInfo,
}

/// The planners a server or CLI run can use, by name, with a default.
#[derive(Clone)]
pub struct Planners {
    by_name: BTreeMap<String, Registered>,
    default: String,
}

impl Planners {
    /// A registry of `planners` whose default is `default` (which must be one of them).
    pub fn new(planners: Vec<Arc<dyn Planner>>, default: &str) -> anyhow::Result<Self> {
        let by_name: BTreeMap<_, _> = planners
            .into_iter()
            .map(|planner| {
                let info = planner.info();
                (info.name.clone(), Registered { planner, info })
            })
            .collect();
        anyhow::ensure!(
            by_name.contains_key(default),
            "default planner {default:?} is not loaded (have: {})",
            by_name.keys().cloned().collect::<Vec<_>>().join(", ")
        );
        Ok(Self { by_name, default: default.to_string() })
    }

    /// The built-in planners that need no model weights.
    pub fn builtin() -> Vec<Arc<dyn Planner>> {
        vec![Arc::new(constant_velocity::ConstantVelocity), Arc::new(pdm_closed::PdmClosed)]
    }

    /// The planners `drama serve` runs with `cfg`: the model variant (unless `--model-variant none`), then
    /// PDM-Closed and constant-velocity; the default is `--default-planner`, else the model, else
    /// constant-velocity.
    pub fn from_config(cfg: &crate::config::ServeConfig) -> anyhow::Result<Self> {
        let mut planners = Self::builtin();
        let mut default = "constant-velocity".to_string();
        crate::kernels::select_f32_kernel(cfg.fp32_kernel);
        crate::model::nhwc::select_conv3x3(cfg.conv3x3);
        if cfg.model_variant != "none" {
            let runtime = drama::Runtime { conv_backend: cfg.conv_backend, precision: cfg.precision };
            let started = std::time::Instant::now();
            // A shipped variant (models/) brings its config, and its trained weights unless others are given.
            let shipped = crate::model::shipped::find(&cfg.model_variant);
            let model = match (&cfg.model_config, &cfg.weights, shipped) {
                (None, None, Some(m)) => drama::ModelPlanner::shipped(m, runtime)?,
                _ => {
                    let model_cfg = match (&cfg.model_config, shipped) {
                        (Some(path), _) => {
                            let text = std::fs::read_to_string(path)
                                .map_err(|e| anyhow::anyhow!("--model-config {}: {e}", path.display()))?;
                            serde_json::from_str(&text)
                                .map_err(|e| anyhow::anyhow!("--model-config {}: {e}", path.display()))?
                        }
                        (None, Some(m)) => m.config()?,
                        (None, None) => crate::model::ModelConfig::variant(&cfg.model_variant)?,
                    };
                    drama::ModelPlanner::load(model_cfg, cfg.weights.as_deref(), cfg.seed, runtime)?
                }
            };
            let info = model.info();
            tracing::info!(
                planner = %info.name,
                parameters = info.model.as_ref().map_or(0, |m| m.parameters),
                seconds = started.elapsed().as_secs_f64(),
                "model loaded"
            );
            default = info.name;
            planners.insert(0, Arc::new(model));
        }
        if !cfg.default_planner.is_empty() {
            default = cfg.default_planner.clone();
        }
        Self::new(planners, &default)
    }

    /// Resolves a requested name (empty = default) to the planner, or says which ones there are.
    pub fn resolve(&self, name: &str) -> Result<&Registered, String> {
        let key = if name.is_empty() { self.default.as_str() } else { name };
        self.by_name.get(key).ok_or_else(|| {
            format!(
                "unknown planner {key:?}; available: {}",
                self.by_name.keys().cloned().collect::<Vec<_>>().join(", ")
            )
        })
    }

    /// The default planner's name.
    pub fn default_name(&self) -> &str {
        &self.default
    }

    /// All planners, by name.
    pub fn iter(&self) -> impl Iterator<Item = &Registered> {
        self.by_name.values()
    }
}
