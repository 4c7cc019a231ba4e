//! The SkillDiffuser model: every module, built from one parameter store.
//!
//! Weight names: `obs_encoder.*`, `skill_predictor.*`, `vq.*`, `unet.*` (trained weights),
//! `ema_unet.*` (their EMA, used for sampling), `inverse_dynamics.*`,
//! `normalizer.{latent,action,delta}.*`.

use super::config::ModelConfig;
use super::encoders::ObservationEncoder;
use super::inverse_dynamics::InverseDynamics;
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

/// All modules of the method.
pub struct SkillDiffuser {
    /// The configuration it was built from.
    pub cfg: ModelConfig,
    /// Observation → latent.
    pub encoder: ObservationEncoder,
    /// Language + history → continuous skill.
    pub skill_predictor: SkillPredictor,
    /// Continuous skill → discrete code.
    pub vq: VectorQuantizer,
    /// The ε-model.
    pub unet: TemporalUnet,
    /// Latent pair → action.
    pub inverse_dynamics: InverseDynamics,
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
    /// Builds (or loads, if `vb` holds the weights) every module.
    pub fn new(vb: VarBuilder, cfg: &ModelConfig, unet: UnetWeights) -> Result<Self> {
        let d = cfg.observation.latent_dim();
        let s = cfg.skill_predictor.skill_dim;
        Ok(Self {
            cfg: cfg.clone(),
            encoder: ObservationEncoder::new(&cfg.observation, vb.pp("obs_encoder"))?,
            skill_predictor: SkillPredictor::new(
                cfg.language.hidden_size,
                d,
                &cfg.skill_predictor,
                vb.pp("skill_predictor"),
            )?,
            vq: VectorQuantizer::new(s, &cfg.vq, vb.pp("vq"))?,
            unet: TemporalUnet::new(d, s, &cfg.unet, vb.pp(unet.prefix()))?,
            inverse_dynamics: InverseDynamics::new(
                d,
                cfg.action_dim,
                &cfg.inverse_dynamics,
                vb.pp("inverse_dynamics"),
            )?,
            latent_norm: LimitsNormalizer::new(d, vb.pp("normalizer.latent"))?,
            action_norm: LimitsNormalizer::new(cfg.action_dim, vb.pp("normalizer.action"))?,
            delta_norm: LimitsNormalizer::new(d, vb.pp("normalizer.delta"))?,
            schedule: Schedule::new(&cfg.diffusion.schedule),
        })
    }

    /// Replaces the U-Net by its forward-only twin over packed weights (what planning runs;
    /// see [`TemporalUnet::frozen`]). Training must not use the model afterwards.
    pub fn freeze_unet(&mut self, precision: WeightPrecision) -> Result<()> {
        self.unet = self.unet.frozen(precision)?;
        Ok(())
    }
}
