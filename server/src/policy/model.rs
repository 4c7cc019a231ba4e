//! The SkillDiffuser model (or one of its baselines): every module, built from one store.
//!
//! Weight names: `obs_encoder.*`, `skill_predictor.*`, `vq.*` (SkillDiffuser) or
//! `language_mlp.*` (the baselines), `unet.*` (trained weights), `ema_unet.*` (their EMA, used
//! for sampling), `inverse_dynamics.*`, `normalizer.{latent,action,delta}.*`.

use super::config::ModelConfig;
use super::encoders::ObservationEncoder;
use super::inverse_dynamics::InverseDynamics;
use super::language_mlp::{LanguageMlp, PlannerKind};
use super::normalizer::LimitsNormalizer;
use super::packed::WeightPrecision;
use super::schedule::Schedule;
use super::skill_predictor::SkillPredictor;
use super::unet1d::TemporalUnet;
use super::vq::VectorQuantizer;
use candle_core::Result;
use candle_nn::VarBuilder;

/// Which copy of the U-Net weights to build.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum UnetWeights {
    /// `unet.*`, the weights the optimiser trains.
    Trained,
    /// `ema_unet.*`, their moving average (what the planner samples with).
    Ema,
}

impl UnetWeights {
    /// The name prefix of this copy.
    pub fn prefix(self) -> &'static str {
        match self {
            Self::Trained => "unet",
            Self::Ema => "ema_unet",
        }
    }
}

/// What the diffusion planner is conditioned on.
#[allow(clippy::large_enum_variant)] // one per model, built once and never moved
pub enum Condition {
    /// SkillDiffuser: language + history → continuous skill → discrete code.
    Skills {
        /// Language + history → continuous skill.
        predictor: SkillPredictor,
        /// Continuous skill → discrete code.
        vq: VectorQuantizer,
    },
    /// Lang Diffuser: an MLP of language + the current latent.
    Language(LanguageMlp),
}

/// The low level: a conditioned diffusion planner, or none at all.
#[allow(clippy::large_enum_variant)] // one per model, built once and never moved
pub enum Policy {
    /// Condition → diffusion over latent plans → inverse dynamics.
    Planner {
        /// What the plans are conditioned on.
        condition: Condition,
        /// The ε-model.
        unet: TemporalUnet,
        /// Latent pair → action.
        inverse_dynamics: InverseDynamics,
    },
    /// Flat behaviour cloning: language + current latent → action.
    Flat(LanguageMlp),
}

/// All modules of the method.
pub struct SkillDiffuser {
    /// The configuration it was built from.
    pub cfg: ModelConfig,
    /// Observation → latent.
    pub encoder: ObservationEncoder,
    /// The policy proper.
    pub policy: Policy,
    /// Latent statistics.
    pub latent_norm: LimitsNormalizer,
    /// Action statistics.
    pub action_norm: LimitsNormalizer,
    /// Scale of plan displacements: plans are diffused as `(s_{t+k} − s_t) / m` per dimension,
    /// stored as min = −m, max = +m (see docs/method.md).
    pub delta_norm: LimitsNormalizer,
    /// Precomputed noise schedule.
    pub schedule: Schedule,
}

impl SkillDiffuser {
    /// Builds (or loads, if `vb` holds the weights) every module `cfg.planner` needs.
    pub fn new(vb: VarBuilder, cfg: &ModelConfig, unet: UnetWeights) -> Result<Self> {
        let d = cfg.observation.latent_dim();
        let s = cfg.skill_predictor.skill_dim;
        let language_mlp = |out| {
            LanguageMlp::new(
                cfg.language.hidden_size,
                d,
                cfg.language_mlp_hidden,
                out,
                vb.pp("language_mlp"),
            )
        };
        let planner = |condition| -> Result<Policy> {
            Ok(Policy::Planner {
                condition,
                unet: TemporalUnet::new(d, s, &cfg.unet, vb.pp(unet.prefix()))?,
                inverse_dynamics: InverseDynamics::new(
                    d,
                    cfg.action_dim,
                    &cfg.inverse_dynamics,
                    vb.pp("inverse_dynamics"),
                )?,
            })
        };
        let policy = match cfg.planner {
            PlannerKind::SkillDiffuser => planner(Condition::Skills {
                predictor: SkillPredictor::new(
                    cfg.language.hidden_size,
                    d,
                    &cfg.skill_predictor,
                    vb.pp("skill_predictor"),
                )?,
                vq: VectorQuantizer::new(s, &cfg.vq, vb.pp("vq"))?,
            })?,
            PlannerKind::LangDiffuser => planner(Condition::Language(language_mlp(s)?))?,
            PlannerKind::FlatBc => Policy::Flat(language_mlp(cfg.action_dim)?),
        };
        Ok(Self {
            cfg: cfg.clone(),
            encoder: ObservationEncoder::new(&cfg.observation, vb.pp("obs_encoder"))?,
            policy,
            latent_norm: LimitsNormalizer::new(d, vb.pp("normalizer.latent"))?,
            action_norm: LimitsNormalizer::new(cfg.action_dim, vb.pp("normalizer.action"))?,
            delta_norm: LimitsNormalizer::new(d, vb.pp("normalizer.delta"))?,
            schedule: Schedule::new(&cfg.diffusion.schedule),
        })
    }

    /// The skill codebook, if this model has one.
    pub fn vq(&self) -> Option<&VectorQuantizer> {
        match &self.policy {
            Policy::Planner {
                condition: Condition::Skills { vq, .. },
                ..
            } => Some(vq),
            _ => None,
        }
    }

    /// The ε-model, if this model plans.
    pub fn unet(&self) -> Option<&TemporalUnet> {
        match &self.policy {
            Policy::Planner { unet, .. } => Some(unet),
            Policy::Flat(_) => None,
        }
    }

    /// Number of discrete skills (0 for the baselines).
    pub fn num_skills(&self) -> usize {
        self.cfg.num_skills()
    }

    /// Replaces the U-Net by its forward-only twin over packed weights (what planning runs;
    /// see [`TemporalUnet::frozen`]). Training must not use the model afterwards.
    pub fn freeze_unet(&mut self, precision: WeightPrecision) -> Result<()> {
        if let Policy::Planner { unet, .. } = &mut self.policy {
            *unet = unet.frozen(precision)?;
        }
        Ok(())
    }
}
