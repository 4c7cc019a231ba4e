//! Observation encoders: an observation → the latent state s_t that the planner diffuses.
//!
//! `state`: the environment's state vector; the latent is the state itself (normalised by the
//! model's normaliser), so no learned encoder can collapse the latent space.
//! `image`: uint8 HWC RGB → a frozen visual encoder → a `latent_dim` feature. The default is the
//! ImageNet-pretrained EfficientNet-Lite0 followed by a PCA projection fitted on the training
//! frames (`efficientnet_lite0`); `lorel_cnn` is the LOReL CNN with frozen random weights, a
//! random-feature baseline (docs/images.md).

pub mod efficientnet;
pub mod lorel_cnn;
pub mod projection;

use crate::policy::spec::{ObservationKind, ObservationSpec};
use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

pub use efficientnet::EfficientNetLite0;
pub use lorel_cnn::LorelCnn;
pub use projection::{Projection, fit_pca};

/// What the policy observes, and how it is encoded.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum ObservationConfig {
    /// A state vector of `dim` floats.
    State {
        /// Length of the state vector.
        dim: usize,
    },
    /// An RGB image and its encoder.
    Image(ImageConfig),
}

impl Default for ObservationConfig {
    /// The paper's LOReL setting: 64×64 images.
    fn default() -> Self {
        Self::Image(ImageConfig::default())
    }
}

/// Image observations: size, latent size, encoder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ImageConfig {
    /// Image height in pixels.
    pub height: usize,
    /// Image width in pixels.
    pub width: usize,
    /// Size of the latent the planner diffuses.
    pub latent_dim: usize,
    /// Which frozen network encodes the image.
    pub encoder: ImageEncoderConfig,
}

impl Default for ImageConfig {
    fn default() -> Self {
        Self {
            height: 64,
            width: 64,
            latent_dim: 64,
            encoder: ImageEncoderConfig::EfficientnetLite0 { blocks: 11 },
        }
    }
}

/// The frozen image network.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum ImageEncoderConfig {
    /// ImageNet-pretrained EfficientNet-Lite0, its first `blocks` blocks, then PCA to `latent_dim`.
    EfficientnetLite0 {
        /// MBConv blocks to run (1..=16; 11 stops at stride 16).
        blocks: usize,
    },
    /// The LOReL CNN: trained for `pretrain_steps` on the demonstrations before the planner
    /// (simulator state + action targets; 0: left at its random initialisation), then frozen.
    LorelCnn {
        /// Encoder training steps before the planner's.
        #[serde(default = "default_pretrain_steps")]
        pretrain_steps: u64,
    },
}

fn default_pretrain_steps() -> u64 {
    600
}

impl ImageEncoderConfig {
    /// Short name, as `PolicyInfo` and model cards report it.
    pub fn name(&self) -> String {
        match self {
            Self::EfficientnetLite0 { blocks } => {
                format!("efficientnet_lite0[{blocks} blocks]+pca")
            }
            Self::LorelCnn { pretrain_steps: 0 } => "lorel_cnn(random, frozen)".into(),
            Self::LorelCnn { pretrain_steps } => {
                format!("lorel_cnn(trained {pretrain_steps} steps, frozen)")
            }
        }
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

    /// State or image.
    pub fn kind(&self) -> ObservationKind {
        match self {
            Self::State { .. } => ObservationKind::State,
            Self::Image(_) => ObservationKind::Image,
        }
    }

    /// The spec of the observations this encoder takes (what datasets and the API describe).
    pub fn spec(&self) -> ObservationSpec {
        ObservationSpec {
            kind: self.kind(),
            shape: self.shape(),
            dtype: self.kind().dtype(),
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
    /// Pretrained EfficientNet features projected by PCA.
    EfficientNet(EfficientNetLite0, Projection),
    /// The LOReL CNN.
    LorelCnn(LorelCnn),
}

impl ObservationEncoder {
    /// Builds the encoder (weights under `obs_encoder`: `backbone.*` and `projection.*` for
    /// EfficientNet, which the trainer fills from the pretrained file and the PCA first).
    pub fn new(cfg: &ObservationConfig, vb: VarBuilder) -> Result<Self> {
        Ok(match cfg {
            ObservationConfig::State { dim } => Self::State { dim: *dim },
            ObservationConfig::Image(c) => match c.encoder {
                ImageEncoderConfig::EfficientnetLite0 { blocks } => {
                    let (h, w, ch) = efficientnet::feature_shape(c.height, c.width, blocks);
                    Self::EfficientNet(
                        EfficientNetLite0::new(blocks, vb.pp("backbone"))?,
                        Projection::new(h * w * ch, c.latent_dim, vb.pp("projection"))?,
                    )
                }
                ImageEncoderConfig::LorelCnn { .. } => {
                    Self::LorelCnn(LorelCnn::new(c.height, c.width, c.latent_dim, vb)?)
                }
            },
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
            (Self::EfficientNet(net, proj), ObservationBatch::Image(x)) => {
                proj.forward(&net.forward_u8(x)?)
            }
            (Self::LorelCnn(cnn), ObservationBatch::Image(x)) => cnn.forward_u8(x),
            _ => candle_core::bail!("observation kind does not match the model's encoder"),
        }
    }
}
