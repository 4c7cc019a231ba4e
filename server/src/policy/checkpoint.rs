//! Checkpoints: a directory with `config.json` and `model.safetensors`.
//!
//! `config.json` holds the model and training configuration, the data spec, the dataset
//! fingerprint, the code revision and the language encoder's identity; `model.safetensors`
//! holds the weights, their EMA, the normaliser statistics and the codebook, under the names
//! listed in [`super::model`]. Both are readable from Python (`json`, `safetensors`).

use super::config::ModelConfig;
use super::model::{SkillDiffuser, UnetWeights, names};
use super::params::ParamStore;
use super::spec::DataSpec;
use anyhow::{Context, bail};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};

/// Version of the checkpoint layout.
pub const FORMAT_VERSION: u32 = 1;

/// The language encoder a model was trained with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EncoderIdentity {
    /// Model name.
    pub name: String,
    /// sha256 of its weights file.
    pub sha256: String,
}

/// Contents of `config.json`: the model's config and where it came from.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CheckpointConfig {
    /// [`FORMAT_VERSION`] when written.
    pub format_version: u32,
    /// The model.
    pub model: ModelConfig,
    /// Everything else (flattened: the file keeps one level).
    #[serde(flatten)]
    pub provenance: Provenance,
}

/// What a checkpoint was trained on and with; a loaded model keeps this beside its config.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Provenance {
    /// The training settings it was trained with (kept as JSON: the trainer owns their type).
    pub training: serde_json::Value,
    /// What it was trained on.
    pub data: DataSpec,
    /// Fingerprint of the dataset's manifest.
    pub dataset_fingerprint: String,
    /// `git describe` of the code that trained it.
    pub code_revision: String,
    /// The frozen language encoder.
    pub language_encoder: EncoderIdentity,
    /// Optimiser steps taken.
    pub steps: u64,
    /// The training instructions (for inspection and the skill heatmap).
    pub instructions: Vec<String>,
}

/// File names inside a checkpoint directory.
pub fn config_path(dir: &Path) -> PathBuf {
    dir.join("config.json")
}

/// See [`config_path`].
pub fn weights_path(dir: &Path) -> PathBuf {
    dir.join("model.safetensors")
}

/// Reads and checks `config.json`.
pub fn read_config(dir: &Path) -> anyhow::Result<CheckpointConfig> {
    let path = config_path(dir);
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let cfg: CheckpointConfig = serde_json::from_str(&text)
        .with_context(|| format!("{} is not a valid checkpoint config", path.display()))?;
    if cfg.format_version != FORMAT_VERSION {
        bail!(
            "{}: format_version {} (this build reads {FORMAT_VERSION})",
            path.display(),
            cfg.format_version
        );
    }
    cfg.model
        .validate()
        .with_context(|| format!("{}", path.display()))?;
    Ok(cfg)
}

/// Writes `config.json` (atomically) and the store's tensors.
pub fn save(dir: &Path, cfg: &CheckpointConfig, store: &ParamStore) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    store.save(&weights_path(dir))?;
    let tmp = dir.join("config.json.tmp");
    std::fs::write(&tmp, serde_json::to_string_pretty(cfg)? + "\n")?;
    std::fs::rename(&tmp, config_path(dir))?;
    Ok(())
}

/// A model loaded for planning, with what identifies it.
pub struct LoadedModel {
    /// The model (sampling with the EMA U-Net).
    pub model: SkillDiffuser,
    /// Its `config.json` but the model's config (which the model holds: `model.cfg`).
    pub provenance: Provenance,
    /// sha256 of `model.safetensors`.
    pub sha256: String,
}

/// Loads a checkpoint for planning: checks the config, then every tensor's name and shape.
pub fn load(dir: &Path) -> anyhow::Result<LoadedModel> {
    let config = read_config(dir)?;
    let weights = weights_path(dir);
    let bytes =
        std::fs::read(&weights).with_context(|| format!("reading {}", weights.display()))?;
    let sha256 = super::language::hex(&Sha256::digest(&bytes));
    // One read, one build: the store holds the weights before the model is built on it (the
    // trained U-Net is not needed for planning, only its EMA). Checking afterwards names every
    // tensor the config and the file disagree on.
    let trained_unet = names::all_of(names::UNET);
    let store = ParamStore::new(0);
    store.preload_bytes(&bytes, &weights, &[&trained_unet])?;
    let model = SkillDiffuser::new(store.var_builder(), &config.model, UnetWeights::Ema)
        .with_context(|| format!("{} does not match its config", weights.display()))?;
    store
        .load_bytes(&bytes, &weights, &[&trained_unet])
        .context("loading the checkpoint weights")?;
    if let Some(vq) = model.vq()
        && !vq.is_initialized()?
    {
        bail!(
            "{}: the codebook was never initialised (a checkpoint saved before training?)",
            weights.display()
        );
    }
    Ok(LoadedModel {
        model,
        provenance: config.provenance,
        sha256,
    })
}
