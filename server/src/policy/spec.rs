//! What a dataset holds and a checkpoint was trained on: the observation and action specs.
//! Shared by the dataset manifest (`docs/dataset.md`) and the checkpoint's `config.json`.

use serde::{Deserialize, Serialize};

/// What an observation is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ObservationKind {
    /// A state vector, `[dim]` float32.
    State,
    /// An RGB image, `[height, width, 3]` uint8.
    Image,
}

impl ObservationKind {
    /// `"state"` or `"image"`, as the manifest, the config and the API spell it.
    pub fn name(self) -> &'static str {
        match self {
            Self::State => "state",
            Self::Image => "image",
        }
    }

    /// The element type observations of this kind arrive in.
    pub fn dtype(self) -> Dtype {
        match self {
            Self::State => Dtype::Float32,
            Self::Image => Dtype::Uint8,
        }
    }
}

/// Element type of stored and transmitted arrays.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Dtype {
    /// 32-bit float.
    Float32,
    /// Byte.
    Uint8,
}

impl Dtype {
    /// `"float32"` or `"uint8"`.
    pub fn name(self) -> &'static str {
        match self {
            Self::Float32 => "float32",
            Self::Uint8 => "uint8",
        }
    }
}

/// The observation a dataset (and so a model) works with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObservationSpec {
    /// State or image.
    pub kind: ObservationKind,
    /// `[dim]` for states, `[height, width, 3]` for images.
    pub shape: Vec<usize>,
    /// `float32` for states, `uint8` for images.
    pub dtype: Dtype,
}

/// The action a dataset (and so a model) works with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionSpec {
    /// `[dim]`.
    pub shape: Vec<usize>,
    /// Always float32.
    pub dtype: Dtype,
    /// Lower bound per dimension.
    pub low: Vec<f32>,
    /// Upper bound per dimension.
    pub high: Vec<f32>,
}

/// Suite, observation and action of a dataset.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DataSpec {
    /// Benchmark name, e.g. `"mt10"` or `"lorel"`.
    pub suite: String,
    /// Observation spec.
    pub observation: ObservationSpec,
    /// Action spec.
    pub action: ActionSpec,
}
