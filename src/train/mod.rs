//! Training DRAMA and its variants: the targets NAVSIM's TransFuser target builder makes, the loss
//! with its Hungarian matching, and the optimiser.
//!
//! The layer sits beside the planners: it may use the network, the scorer and the planners (the
//! expert is PDM-Closed), never the wire layer, the server or the command's glue.

pub mod assignment;
pub mod data;
pub mod loss;
pub mod optim;
pub mod raster;
pub mod targets;
pub mod trainer;

pub use loss::{LossTerms, LossWeights, transfuser_loss};
pub use targets::{SceneTargets, TargetConfig, Targets, scene_targets};
pub use trainer::{EpochMetrics, StepReport, TrainConfig, Trainer};

#[cfg(test)]
mod tests;
