//! Training settings and the `--config` file (`{"model": {...}, "training": {...}}`).

use crate::policy::ModelConfig;
use crate::policy::spec::{DataSpec, ObservationKind};
use anyhow::{Context, ensure};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Settings of `skilldiffuser train`. Defaults are ours (the public code's training loop is
/// commented out; see docs/method.md), sized for a CPU.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// Optimiser steps.
    pub steps: u64,
    /// H-windows per step.
    pub batch_size: usize,
    /// Learning rate of the skill predictor + diffusion optimiser.
    pub lr: f64,
    /// Learning rate of the inverse-dynamics optimiser.
    pub inverse_lr: f64,
    /// AdamW weight decay.
    pub weight_decay: f64,
    /// Linear learning-rate warm-up steps.
    pub warmup_steps: u64,
    /// Where the learning rates end, as a fraction of their start: after the warm-up both
    /// follow a cosine from 1 to this at `steps` (1: constant, the default).
    pub lr_final_fraction: f64,
    /// Global gradient-norm clip of the main optimiser (0 = off).
    pub grad_clip: f64,
    /// λ in L_VQ + λ·L_diff. Only the skill predictor feels it (Adam normalises the U-Net's
    /// gradient scale away), so it sets how hard the diffusion loss pulls skills apart against
    /// the commitment loss; at 1 the synthetic left/right test never separates its two skills.
    pub diffusion_loss_weight: f64,
    /// Decay of the EMA copy of the U-Net.
    pub ema_decay: f64,
    /// Steps between EMA updates.
    pub ema_every: u64,
    /// Before this step the EMA is a plain copy.
    pub ema_start: u64,
    /// Steps between checkpoints (0 = only at the end).
    pub checkpoint_every: u64,
    /// Also keep every checkpoint as `training/checkpoints/step-N/` (for choosing the best one
    /// on validation episodes; `scripts/select_checkpoint.py`).
    pub keep_checkpoints: bool,
    /// Steps between log lines.
    pub log_every: u64,
    /// Seed of initialisation, data order, noise and dropout.
    pub seed: u64,
    /// Train on failed demonstrations too.
    pub include_failed: bool,
    /// Threads a step runs on: the batch is split into this many shards, each forward and
    /// backward on its own thread, and the gradients averaged (`train::parallel`). Results are
    /// reproducible for a fixed seed and thread count; 1 and 2 threads give different runs.
    pub threads: usize,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            steps: 20_000,
            batch_size: 64,
            lr: 3e-4,
            inverse_lr: 1e-3,
            weight_decay: 1e-4,
            warmup_steps: 200,
            lr_final_fraction: 1.0,
            grad_clip: 1.0,
            diffusion_loss_weight: 10.0,
            ema_decay: 0.995,
            ema_every: 10,
            ema_start: 2000,
            checkpoint_every: 2000,
            keep_checkpoints: false,
            log_every: 50,
            seed: 0,
            include_failed: false,
            threads: 1,
        }
    }
}

impl TrainConfig {
    /// Learning-rate multipliers at `step` (0-based): (warm-up × decay for the main optimiser,
    /// decay for the inverse dynamics, which has no warm-up).
    pub fn lr_scales(&self, step: u64) -> (f64, f64) {
        let warm = ((step + 1) as f64 / self.warmup_steps.max(1) as f64).min(1.0);
        let decay = if self.lr_final_fraction >= 1.0 || step < self.warmup_steps {
            1.0
        } else {
            let span = self.steps.saturating_sub(self.warmup_steps).max(1) as f64;
            let progress = ((step - self.warmup_steps) as f64 / span).min(1.0);
            let cosine = 0.5 * (1.0 + (std::f64::consts::PI * progress).cos());
            self.lr_final_fraction + (1.0 - self.lr_final_fraction) * cosine
        };
        (warm * decay, decay)
    }

    /// Checks the settings, naming the first bad field.
    pub fn validate(&self) -> anyhow::Result<()> {
        ensure!(self.steps >= 1, "training.steps must be at least 1");
        ensure!(
            self.batch_size >= 1,
            "training.batch_size must be at least 1"
        );
        ensure!(
            self.lr > 0.0 && self.inverse_lr > 0.0,
            "training.lr and training.inverse_lr must be positive"
        );
        ensure!(
            (0.0..=1.0).contains(&self.lr_final_fraction),
            "training.lr_final_fraction must be in [0, 1]"
        );
        ensure!(
            (0.0..1.0).contains(&self.ema_decay),
            "training.ema_decay must be in [0, 1)"
        );
        ensure!(self.ema_every >= 1, "training.ema_every must be at least 1");
        ensure!(self.log_every >= 1, "training.log_every must be at least 1");
        ensure!(
            (1..=self.batch_size).contains(&self.threads),
            "training.threads must be between 1 and training.batch_size"
        );
        Ok(())
    }
}

/// The parsed `--config` file.
#[derive(Debug, Clone)]
pub struct TrainFile {
    /// The model, with observation and action filled in from the dataset where omitted.
    pub model: ModelConfig,
    /// The training settings.
    pub training: TrainConfig,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawFile {
    #[serde(default)]
    model: serde_json::Map<String, serde_json::Value>,
    #[serde(default)]
    training: Option<TrainConfig>,
}

impl TrainFile {
    /// Reads `path` (or the defaults when `None`) against the dataset's spec: fields the file
    /// leaves out (`observation`, `action_dim`, bounds) come from the data; fields it sets must
    /// match the data.
    pub fn load(path: Option<&Path>, data: &DataSpec) -> anyhow::Result<Self> {
        let raw: RawFile = match path {
            Some(p) => {
                let text = std::fs::read_to_string(p)
                    .with_context(|| format!("reading {}", p.display()))?;
                serde_json::from_str(&text)
                    .with_context(|| format!("{} is not a valid training config", p.display()))?
            }
            None => RawFile {
                model: Default::default(),
                training: None,
            },
        };
        let mut m = raw.model;
        let shape = &data.observation.shape;
        let obs = match data.observation.kind {
            ObservationKind::State => serde_json::json!({"kind": "state", "dim": shape[0]}),
            ObservationKind::Image => {
                serde_json::json!({"kind": "image", "height": shape[0], "width": shape[1]})
            }
        };
        m.entry("observation").or_insert(obs);
        m.entry("action_dim").or_insert(data.action.shape[0].into());
        m.entry("action_low")
            .or_insert(serde_json::to_value(&data.action.low)?);
        m.entry("action_high")
            .or_insert(serde_json::to_value(&data.action.high)?);
        let model: ModelConfig =
            serde_json::from_value(serde_json::Value::Object(m)).context("config: model")?;
        model.validate()?;
        check_against_data(&model, data)?;
        let training = raw.training.unwrap_or_default();
        training.validate()?;
        Ok(Self { model, training })
    }
}

/// Refuses a dataset whose observation or action spec does not match the model, naming the field.
pub fn check_against_data(model: &ModelConfig, data: &DataSpec) -> anyhow::Result<()> {
    let want = model.observation.shape();
    ensure!(
        data.observation.kind == model.observation.kind(),
        "dataset observation.kind is {} but config model.observation.kind is {}",
        data.observation.kind.name(),
        model.observation.kind().name()
    );
    ensure!(
        data.observation.shape == want,
        "dataset observation.shape is {:?} but config model.observation needs {:?}",
        data.observation.shape,
        want
    );
    ensure!(
        data.action.shape == [model.action_dim],
        "dataset action.shape is {:?} but config model.action_dim is {}",
        data.action.shape,
        model.action_dim
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn learning_rate_warms_up_then_follows_the_cosine_to_its_final_fraction() {
        let constant = TrainConfig {
            steps: 1000,
            warmup_steps: 100,
            ..Default::default()
        };
        assert_eq!(constant.lr_scales(49), (0.5, 1.0));
        assert_eq!(constant.lr_scales(999), (1.0, 1.0));
        let cosine = TrainConfig {
            lr_final_fraction: 0.1,
            ..constant
        };
        assert_eq!(cosine.lr_scales(49), (0.5, 1.0));
        let (_, mid) = cosine.lr_scales(550);
        assert!((mid - 0.55).abs() < 1e-9, "{mid}");
        let (main, end) = cosine.lr_scales(1000);
        assert!((main - 0.1).abs() < 1e-9 && (end - 0.1).abs() < 1e-9);
    }
}
