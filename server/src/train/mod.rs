//! Training: the dataset format, latent batches, the optimiser and the loop.

pub mod adamw;
mod adamw_loops;
pub mod batches;
pub mod config;
pub mod dataset;
mod encoder_pretrain;
mod latents;
mod parallel;
mod progress;
mod snapshot;
pub mod step;
pub mod trainer;

pub use config::{TrainConfig, TrainFile};
pub use trainer::{TrainJob, TrainSummary, model_config, train};
