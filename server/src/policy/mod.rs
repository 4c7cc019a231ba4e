//! The SkillDiffuser method in pure candle: no async runtime, no transport.
//!
//! One concept per module; [`model::SkillDiffuser`] assembles them and [`planner::plan_step`]
//! is one step of the inference algorithm for a batch of episodes.

pub mod checkpoint;
pub mod config;
pub mod conv1d;
pub mod diffusion;
pub mod encoders;
pub mod grounding;
pub mod inference_ops;
pub mod inverse_dynamics;
pub mod language;
pub mod language_mlp;
pub mod layers;
pub mod model;
pub mod normalizer;
pub mod packed;
pub mod params;
pub mod planner;
pub mod rng;
pub mod schedule;
pub mod skill_predictor;
pub mod spec;
pub mod train_ops;
pub mod unet1d;
pub mod vq;

pub use config::ModelConfig;
pub use diffusion::Sampler;
pub use model::SkillDiffuser;
pub use planner::{EpisodeState, Observation, StepInput, StepOutput, plan_step};
