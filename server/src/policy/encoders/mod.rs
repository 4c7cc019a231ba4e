//! Observation encoders: an observation → the latent state s_t that the planner diffuses.
//!
//! `state`: the environment's state vector; the latent is the state itself (normalised by the
//! model's normaliser), so no learned encoder can collapse the latent space.
//! `image`: uint8 HWC RGB → the LOReL CNN → a 128-d feature (frozen at planning time).

pub mod image;

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

pub use image::{LorelCnn, LorelCnnConfig};

/// What the policy observes, and how it is encoded.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum ObservationConfig {
    /// A state vector of `dim` floats.
    State {
        /// Length of the state vector.
        dim: usize,
    },
    /// An RGB image encoded by the LOReL CNN.
    Image(LorelCnnConfig),
}

impl Default for ObservationConfig {
    /// The paper's LOReL setting: 64×64 images.
    fn default() -> Self {
        Self::Image(LorelCnnConfig::default())
    }
}

impl ObservationConfig {
    /// Size of the latent the planner diffuses.
    pub fn latent_dim(&self) -> usize {
        match self {
            Self::State { dim } => *dim,
            Self::Image(c) => c.latent_dim,
        }
    }

    /// The observation's shape as the dataset and the API describe it.
    pub fn shape(&self) -> Vec<usize> {
        match self {
            Self::State { dim } => vec![*dim],
            Self::Image(c) => vec![c.height, c.width, 3],
        }
    }

    /// `"state"` or `"image"`.
    pub fn kind(&self) -> &'static str {
        match self {
            Self::State { .. } => "state",
            Self::Image(_) => "image",
        }
    }
}

/// A batch of raw observations.
#[derive(Debug, Clone)]
pub enum ObservationBatch {
    /// `(B, dim)` f32.
    State(Tensor),
    /// `(B, H, W, 3)` u8.
    Image(Tensor),
}

/// The encoder a config describes.
#[derive(Debug, Clone)]
pub enum ObservationEncoder {
    /// Identity on the state vector.
    State {
        /// Length of the state vector.
        dim: usize,
    },
    /// The LOReL CNN.
    Image(LorelCnn),
}

impl ObservationEncoder {
    /// Builds the encoder (weights under `obs_encoder` for images).
    pub fn new(cfg: &ObservationConfig, vb: VarBuilder) -> Result<Self> {
        Ok(match cfg {
            ObservationConfig::State { dim } => Self::State { dim: *dim },
            ObservationConfig::Image(c) => Self::Image(LorelCnn::new(c, vb)?),
        })
    }

    /// Raw (un-normalised) latents `(B, latent_dim)`.
    pub fn encode(&self, obs: &ObservationBatch) -> Result<Tensor> {
        match (self, obs) {
            (Self::State { dim }, ObservationBatch::State(x)) => {
                if x.dim(1)? != *dim {
                    candle_core::bail!("state has {} values, the model needs {dim}", x.dim(1)?);
                }
                Ok(x.clone())
            }
            (Self::Image(cnn), ObservationBatch::Image(x)) => cnn.forward_u8(x),
            _ => candle_core::bail!("observation kind does not match the model's encoder"),
        }
    }
}
