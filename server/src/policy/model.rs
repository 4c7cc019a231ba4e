//! The SkillDiffuser model (or one of its baselines): every module, built from one store.
//!
//! Weight names: `obs_encoder.*`, `skill_predictor.*`, `vq.*` (SkillDiffuser) or
//! `language_mlp.*` (the baselines), `unet.*` (trained weights), `ema_unet.*` (their EMA, used
//! for sampling), `inverse_dynamics.*`, `normalizer.{latent,action,delta,language}.*`.

use super::config::ModelConfig;
use super::encoders::ObservationEncoder;
use super::inverse_dynamics::InverseDynamics;
use super::language_mlp::{LanguageMlp, PlannerKind};
use super::normalizer::LimitsNormalizer;
use super::packed::WeightPrecision;
use super::schedule::Schedule;
use super::skill_predictor::{SkillInputs, SkillPredictor};
use super::unet1d::TemporalUnet;
use super::vq::VectorQuantizer;
use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

/// Checkpoint name prefixes, written once: the model builds under them, the trainer groups
/// parameters and keeps the EMA by them, the loader matches them (renaming one breaks every
/// shipped checkpoint; `tests/shipped_models.rs` notices).
pub mod names {
    /// Observation encoder (images: the CNN or EfficientNet + projection).
    pub const OBS_ENCODER: &str = "obs_encoder";
    /// Language + history → continuous skill.
    pub const SKILL_PREDICTOR: &str = "skill_predictor";
    /// The skill codebook and its projections.
    pub const VQ: &str = "vq";
    /// The baselines' language MLP.
    pub const LANGUAGE_MLP: &str = "language_mlp";
    /// The U-Net weights the optimiser trains.
    pub const UNET: &str = "unet";
    /// Their moving average, what the planner samples with.
    pub const EMA_UNET: &str = "ema_unet";
    /// Latent pair → action.
    pub const INVERSE_DYNAMICS: &str = "inverse_dynamics";
    /// Limits of the latents.
    pub const LATENT_LIMITS: &str = "normalizer.latent";
    /// Limits of the actions.
    pub const ACTION_LIMITS: &str = "normalizer.action";
    /// Scale of the plan displacements.
    pub const DELTA_LIMITS: &str = "normalizer.delta";
    /// Spread of the mean language token over the training instructions (mean ± std).
    pub const LANGUAGE_SPREAD: &str = "normalizer.language";

    /// `name` under `prefix`, as the store spells it.
    pub fn under(prefix: &str, name: &str) -> String {
        format!("{prefix}.{name}")
    }

    /// The prefix that selects every parameter under `prefix` (`"unet."`).
    pub fn all_of(prefix: &str) -> String {
        format!("{prefix}.")
    }

    /// The EMA twin of a trained U-Net parameter (`unet.x` → `ema_unet.x`).
    pub fn ema_of(trained: &str) -> String {
        let rest = trained
            .strip_prefix(UNET)
            .expect("an EMA twin exists only for U-Net parameters: this is a bug");
        format!("{EMA_UNET}{rest}")
    }
}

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
            Self::Trained => names::UNET,
            Self::Ema => names::EMA_UNET,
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
        /// The language term added to the code (`model.low_level_language`), if any.
        language: Option<LanguageMlp>,
    },
    /// Lang Diffuser: an MLP of language + the current latent.
    Language(LanguageMlp),
}

impl Condition {
    /// The U-Net's condition `(B, S)` from the quantised codes `(B, S)`: the codes alone, or
    /// with the language term added; `keep (B, 1)` zeroes the term of dropped training rows.
    pub fn skill_condition(
        language: Option<&LanguageMlp>,
        quantized: Tensor,
        inputs: &SkillInputs,
        keep: Option<&Tensor>,
    ) -> Result<Tensor> {
        let Some(mlp) = language else {
            return Ok(quantized);
        };
        let term = mlp.forward(inputs)?;
        let term = match keep {
            Some(keep) => term.broadcast_mul(keep)?,
            None => term,
        };
        quantized + term
    }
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

/// The skill predictor, reading the stored language spread if its config standardises.
fn skill_predictor(cfg: &ModelConfig, vb: &VarBuilder) -> Result<SkillPredictor> {
    let (lang, sp) = (cfg.language.hidden_size, &cfg.skill_predictor);
    let predictor = SkillPredictor::new(
        lang,
        cfg.observation.latent_dim(),
        sp,
        vb.pp(names::SKILL_PREDICTOR),
    )?;
    Ok(if sp.language_skip && sp.standardise_language {
        predictor.with_language_spread(LimitsNormalizer::new(lang, vb.pp(names::LANGUAGE_SPREAD))?)
    } else {
        predictor
    })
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
                vb.pp(names::LANGUAGE_MLP),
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
                    vb.pp(names::INVERSE_DYNAMICS),
                )?,
            })
        };
        let policy = match cfg.planner {
            PlannerKind::SkillDiffuser => planner(Condition::Skills {
                predictor: skill_predictor(cfg, &vb)?,
                vq: VectorQuantizer::new(s, &cfg.vq, vb.pp(names::VQ))?,
                language: match cfg.low_level_language {
                    Some(_) => Some(language_mlp(s)?),
                    None => None,
                },
            })?,
            PlannerKind::LangDiffuser => planner(Condition::Language(language_mlp(s)?))?,
            PlannerKind::FlatBc => Policy::Flat(language_mlp(cfg.action_dim)?),
        };
        Ok(Self {
            cfg: cfg.clone(),
            encoder: ObservationEncoder::new(&cfg.observation, vb.pp(names::OBS_ENCODER))?,
            policy,
            latent_norm: LimitsNormalizer::new(d, vb.pp(names::LATENT_LIMITS))?,
            action_norm: LimitsNormalizer::new(cfg.action_dim, vb.pp(names::ACTION_LIMITS))?,
            delta_norm: LimitsNormalizer::new(d, vb.pp(names::DELTA_LIMITS))?,
            schedule: Schedule::new(&cfg.diffusion.schedule),
        })
    }

    /// Prefixes of what the main optimiser trains (L_VQ + λ·L_diff, or the flat BC loss): the
    /// codebook itself follows its EMA and is not among them.
    pub fn main_prefixes() -> Vec<String> {
        let mut p = vec![
            names::all_of(names::SKILL_PREDICTOR),
            names::all_of(names::LANGUAGE_MLP),
        ];
        p.extend(
            VectorQuantizer::TRAINED
                .iter()
                .map(|n| names::all_of(&names::under(names::VQ, n))),
        );
        p.push(names::all_of(names::UNET));
        p
    }

    /// Prefixes of what the inverse-dynamics optimiser trains (L_inv).
    pub fn inverse_prefixes() -> Vec<String> {
        vec![names::all_of(names::INVERSE_DYNAMICS)]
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
            *unet = unet.frozen(precision, self.cfg.diffusion.schedule.timesteps)?;
        }
        Ok(())
    }
}
