//! What a dataset holds and a checkpoint was trained on: the observation and action specs.
//! Shared by the dataset manifest (`docs/dataset.md`) and the checkpoint's `config.json`.

use serde::{Deserialize, Serialize};

/// The observation a dataset (and so a model) works with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObservationSpec {
    /// `"state"` or `"image"`.
    pub kind: String,
    /// `[dim]` for states, `[height, width, 3]` for images.
    pub shape: Vec<usize>,
    /// `"float32"` for states, `"uint8"` for images.
    pub dtype: String,
}

/// The action a dataset (and so a model) works with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionSpec {
    /// `[dim]`.
    pub shape: Vec<usize>,
    /// Always `"float32"`.
    pub dtype: String,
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
