//! The paper's baselines' head: an MLP of (mean-pooled language tokens ⊕ current latent).
//!
//! `lang_diffuser` uses it in place of the skill predictor + codebook: its output is the
//! diffusion planner's condition. `flat_bc` uses it as the whole policy: its output is the
//! (normalised) action. Both read the same frozen language tokens and latents as SkillDiffuser,
//! so the comparison isolates the skill abstraction (docs/images.md).

use super::layers::{Mlp2, masked_mean};
use super::skill_predictor::SkillInputs;
use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

/// Which policy a model is (`model.planner`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PlannerKind {
    /// The method: skill predictor → VQ codebook → conditioned diffusion → inverse dynamics.
    #[default]
    SkillDiffuser,
    /// Ablation: the same diffusion planner conditioned on [`LanguageMlp`] instead of skills.
    LangDiffuser,
    /// Baseline: [`LanguageMlp`] straight to the action, no planning.
    FlatBc,
}

impl PlannerKind {
    /// `"skill_diffuser"`, `"lang_diffuser"` or `"flat_bc"`.
    pub fn name(self) -> &'static str {
        match self {
            Self::SkillDiffuser => "skill_diffuser",
            Self::LangDiffuser => "lang_diffuser",
            Self::FlatBc => "flat_bc",
        }
    }
}

/// `[mean(language tokens); latent] → Linear → Mish → Linear`.
#[derive(Debug, Clone)]
pub struct LanguageMlp {
    mlp: Mlp2,
}

impl LanguageMlp {
    /// `lang_dim + latent_dim → hidden → d_out`, weights under `mlp`.
    pub fn new(
        lang_dim: usize,
        latent_dim: usize,
        hidden: usize,
        d_out: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        Ok(Self {
            mlp: Mlp2::new(lang_dim + latent_dim, hidden, d_out, vb.pp("mlp"))?,
        })
    }

    /// The skill-predictor inputs' language and newest history latent `(B, D)` → `(B, d_out)`.
    pub fn forward(&self, inputs: &SkillInputs) -> Result<Tensor> {
        self.forward_parts(&inputs.lang, &inputs.lang_mask, &inputs.current()?)
    }

    /// `lang (B, L, H)`, `mask (B, L)`, `latent (B, D)` → `(B, d_out)`.
    pub fn forward_parts(&self, lang: &Tensor, mask: &Tensor, latent: &Tensor) -> Result<Tensor> {
        let pooled = masked_mean(lang, mask)?;
        self.mlp.forward(&Tensor::cat(&[&pooled, latent], 1)?)
    }
}
