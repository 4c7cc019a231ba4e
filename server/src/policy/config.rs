//! The whole model's configuration: one section per module, each defaulting to the paper.

use super::diffusion::DiffusionConfig;
use super::encoders::ObservationConfig;
use super::inverse_dynamics::InverseDynamicsConfig;
use super::language_mlp::PlannerKind;
use super::skill_predictor::SkillPredictorConfig;
use super::unet1d::UNetConfig;
use super::vq::VqConfig;
use serde::{Deserialize, Serialize};

/// Language encoder settings (the encoder itself is frozen and not part of the checkpoint).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LanguageConfig {
    /// Width of a token from the encoder (384 for all-MiniLM-L6-v2).
    pub hidden_size: usize,
    /// Longest instruction, in tokens.
    pub max_tokens: usize,
    /// Plan an instruction the model was not trained on as its nearest training instruction
    /// (`grounding.rs`); an inference setting, off by default.
    pub ground_to_training: bool,
}

impl Default for LanguageConfig {
    fn default() -> Self {
        Self {
            hidden_size: 384,
            max_tokens: 64,
            ground_to_training: false,
        }
    }
}

/// SkillDiffuser with the instruction in the low level too (`model.low_level_language`): the
/// U-Net's condition is the skill code plus the language MLP's output (pooled instruction ⊕
/// current latent), so the code refines the Lang Diffuser's condition instead of replacing it.
/// A departure from the paper (docs/low-level-condition.md).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LowLevelLanguageConfig {
    /// Share of training samples whose language term is zeroed, so that the code alone must
    /// carry their plans. 0 by default: at 0.5 the plans under a code stopped following the
    /// state (docs/low-level-condition.md).
    pub dropout: f64,
}

/// Every setting of a SkillDiffuser model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelConfig {
    /// The method or one of its baselines (same data, same code paths; docs/images.md).
    pub planner: PlannerKind,
    /// Hidden width of the baselines' language MLP.
    pub language_mlp_hidden: usize,
    /// What the policy observes.
    pub observation: ObservationConfig,
    /// Action size.
    pub action_dim: usize,
    /// Lower action bounds (actions are clipped to them).
    pub action_low: Vec<f32>,
    /// Upper action bounds.
    pub action_high: Vec<f32>,
    /// Planning horizon H: latents per plan, the current one included.
    pub horizon: usize,
    /// Environment steps between replans. A plan of H latents has H−1 transitions, so at most
    /// H−1 (the public code's evaluation also replans every H−1 = 7 steps).
    pub replan_every: usize,
    /// Language encoder settings.
    pub language: LanguageConfig,
    /// High-level skill predictor.
    pub skill_predictor: SkillPredictorConfig,
    /// Skill codebook.
    pub vq: VqConfig,
    /// Low-level ε-model.
    pub unet: UNetConfig,
    /// Diffusion process and samplers.
    pub diffusion: DiffusionConfig,
    /// Inverse dynamics.
    pub inverse_dynamics: InverseDynamicsConfig,
    /// SkillDiffuser only: the instruction in the U-Net's condition as well (off: the paper).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub low_level_language: Option<LowLevelLanguageConfig>,
}

impl Default for ModelConfig {
    fn default() -> Self {
        Self {
            planner: PlannerKind::SkillDiffuser,
            language_mlp_hidden: 256,
            observation: ObservationConfig::default(),
            action_dim: 5,
            action_low: vec![-1.0; 5],
            action_high: vec![1.0; 5],
            horizon: 8,
            replan_every: 7,
            language: LanguageConfig::default(),
            skill_predictor: SkillPredictorConfig::default(),
            vq: VqConfig::default(),
            unet: UNetConfig::default(),
            diffusion: DiffusionConfig::default(),
            inverse_dynamics: InverseDynamicsConfig::default(),
            low_level_language: None,
        }
    }
}

impl ModelConfig {
    /// Number of discrete skills: the codebook's size for SkillDiffuser, 0 for the baselines.
    pub fn num_skills(&self) -> usize {
        match self.planner {
            PlannerKind::SkillDiffuser => self.vq.num_codes,
            PlannerKind::LangDiffuser | PlannerKind::FlatBc => 0,
        }
    }

    /// Checks the settings fit together, naming the first field that does not.
    pub fn validate(&self) -> anyhow::Result<()> {
        use anyhow::ensure;
        ensure!(
            self.horizon >= 2,
            "model.horizon must be at least 2, got {}",
            self.horizon
        );
        ensure!(
            (1..self.horizon).contains(&self.replan_every),
            "model.replan_every must be in 1..={} (horizon − 1), got {}",
            self.horizon - 1,
            self.replan_every
        );
        ensure!(
            self.unet.observation_history < self.skill_predictor.context,
            "model.unet.observation_history must be below model.skill_predictor.context = {} \
             (the latents an episode keeps), got {}",
            self.skill_predictor.context,
            self.unet.observation_history
        );
        ensure!(
            self.inverse_dynamics.history < self.skill_predictor.context,
            "model.inverse_dynamics.history must be below model.skill_predictor.context = {} (the \
             latents an episode keeps), got {}",
            self.skill_predictor.context,
            self.inverse_dynamics.history
        );
        self.validate_actions()?;
        ensure!(
            self.observation.latent_dim() > 0,
            "model.observation has no dimensions"
        );
        ensure!(
            self.skill_predictor.context >= 1,
            "model.skill_predictor.context must be at least 1"
        );
        ensure!(
            self.skill_predictor.max_timestep >= 1,
            "model.skill_predictor.max_timestep must be at least 1"
        );
        ensure!(
            self.vq.num_codes >= 1,
            "model.vq.num_codes must be at least 1"
        );
        ensure!(
            self.diffusion.schedule.timesteps >= 1,
            "model.diffusion.schedule.timesteps must be at least 1"
        );
        ensure!(
            (0.0..1.0).contains(&self.diffusion.condition_dropout),
            "model.diffusion.condition_dropout must be in [0, 1)"
        );
        if let Some(l) = &self.low_level_language {
            ensure!(
                self.planner == PlannerKind::SkillDiffuser,
                "model.low_level_language is for the skill_diffuser planner, not {}",
                self.planner.name()
            );
            ensure!(
                (0.0..1.0).contains(&l.dropout),
                "model.low_level_language.dropout must be in [0, 1), got {}",
                l.dropout
            );
        }
        self.unet
            .validate(self.horizon)
            .map_err(|e| anyhow::anyhow!("model.{e}"))?;
        Ok(())
    }

    /// The action settings: size, bounds and the inference-time gain.
    fn validate_actions(&self) -> anyhow::Result<()> {
        use anyhow::ensure;
        ensure!(self.action_dim > 0, "model.action_dim must be positive");
        ensure!(
            self.action_low.len() == self.action_dim && self.action_high.len() == self.action_dim,
            "model.action_low/action_high must have action_dim = {} values",
            self.action_dim
        );
        let gain = &self.inverse_dynamics.gain;
        ensure!(
            gain.is_empty() || gain.len() == self.action_dim,
            "model.inverse_dynamics.gain must be empty or have action_dim = {} values, got {}",
            self.action_dim,
            gain.len()
        );
        ensure!(
            gain.iter().all(|g| g.is_finite() && *g > 0.0),
            "model.inverse_dynamics.gain must be positive and finite, got {gain:?}"
        );
        ensure!(
            self.action_low
                .iter()
                .zip(&self.action_high)
                .all(|(l, h)| l < h),
            "model.action_low must be below model.action_high"
        );
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_action_gain_needs_one_positive_value_per_action_dimension() {
        let with_gain = |gain: Vec<f32>| {
            let mut cfg = ModelConfig::default();
            cfg.inverse_dynamics.gain = gain;
            cfg.validate()
        };
        assert!(with_gain(Vec::new()).is_ok());
        assert!(with_gain(vec![4.0, 4.0, 4.0, 1.0, 1.0]).is_ok());
        let short = with_gain(vec![4.0]).unwrap_err().to_string();
        assert!(short.contains("model.inverse_dynamics.gain"), "{short}");
        assert!(with_gain(vec![4.0, 4.0, 4.0, 1.0, 0.0]).is_err());
        assert!(with_gain(vec![4.0, 4.0, 4.0, 1.0, f32::NAN]).is_err());
    }
}
