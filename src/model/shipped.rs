//! Trained models committed under `models/` and compiled into the binary, so that `drama serve` plans
//! with trained weights out of the box, in a container as on a laptop, with no file to mount.
//!
//! Each shipped model is three files: `<name>.json` (its [`ModelConfig`]), `<name>.safetensors` (the
//! weights, official parameter names, BatchNorm unfolded) and `<name>.card.json` (the weights' SHA-256
//! and one paragraph on how they were trained, which `GetModelInfo` reports). A test checks that the
//! embedded weights hash to the card's checksum, so a retrained file cannot land without its card.

use std::collections::HashMap;

use anyhow::Context as _;
use candle_core::{Device, Tensor};
use sha2::{Digest, Sha256};

use super::ModelConfig;

/// A model compiled into the binary.
pub struct ShippedModel {
    /// Its name: the `--model-variant` that selects it, and the planner's name.
    pub name: &'static str,
    config_json: &'static str,
    weights: &'static [u8],
    card_json: &'static str,
}

/// What `<name>.card.json` says.
#[derive(Debug, Clone, serde::Deserialize)]
pub struct ModelCard {
    /// Hex SHA-256 of the safetensors file.
    pub sha256: String,
    /// How the weights were trained (data, recipe, held-out results), one paragraph for people.
    pub training: String,
}

/// The default model of `drama serve`: a small DRAMA trained on the project's synthetic scenes.
pub const DRAMA_MINI: ShippedModel = ShippedModel {
    name: "drama-mini",
    config_json: include_str!("../../models/drama-mini.json"),
    weights: include_bytes!("../../models/drama-mini.safetensors"),
    card_json: include_str!("../../models/drama-mini.card.json"),
};

/// Every shipped model.
pub const ALL: &[&ShippedModel] = &[&DRAMA_MINI];

/// The shipped model called `name`, if there is one.
pub fn find(name: &str) -> Option<&'static ShippedModel> {
    ALL.iter().copied().find(|m| m.name == name)
}

impl ShippedModel {
    /// Its configuration.
    pub fn config(&self) -> anyhow::Result<ModelConfig> {
        serde_json::from_str(self.config_json).with_context(|| format!("models/{}.json", self.name))
    }

    /// Its card.
    pub fn card(&self) -> anyhow::Result<ModelCard> {
        serde_json::from_str(self.card_json).with_context(|| format!("models/{}.card.json", self.name))
    }

    /// The weights file's bytes.
    pub fn weights_bytes(&self) -> &'static [u8] {
        self.weights
    }

    /// Hex SHA-256 of the embedded weights.
    pub fn sha256(&self) -> String {
        hex::encode(Sha256::digest(self.weights))
    }

    /// The weights as tensors, by their official names.
    pub fn tensors(&self, device: &Device) -> anyhow::Result<HashMap<String, Tensor>> {
        candle_core::safetensors::load_buffer(self.weights, device)
            .with_context(|| format!("reading the embedded models/{}.safetensors", self.name))
    }

    /// Where the weights came from, as `GetModelInfo` reports it.
    pub fn source(&self) -> String {
        format!("shipped:models/{}.safetensors", self.name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every shipped model's weights hash to its card's checksum, its config is valid and its weights
    /// build that config's network with nothing missing or left over.
    #[test]
    fn shipped_models_match_their_cards_and_configs() {
        for m in ALL {
            let card = m.card().unwrap();
            assert_eq!(m.sha256(), card.sha256, "{}: retrained weights need a new card", m.name);
            assert!(!card.training.trim().is_empty(), "{}: the card says how it was trained", m.name);
            let cfg = m.config().unwrap();
            cfg.validate().unwrap();
            assert_eq!(cfg.variant, m.name);
            let tensors = m.tensors(&Device::Cpu).unwrap();
            super::super::weights::model_from_tensors(
                &cfg,
                &tensors,
                super::super::BatchNormMode::Folded,
                &Device::Cpu,
            )
            .unwrap();
            assert!(find(m.name).is_some());
        }
        assert_eq!(super::super::parameter_count(&DRAMA_MINI.config().unwrap()).unwrap(), 539_217);
        assert!(find("drama").is_none(), "the full-size variants are not shipped");
    }
}
