//! SkillDiffuser: skill-conditioned diffusion planning (Liang et al., CVPR 2024), trained and
//! served on CPU with candle.
//!
//! - [`policy`]: the method itself, pure candle (see `ARCHITECTURE.md`).
//! - [`train`]: the dataset reader and the training loop behind `skilldiffuser train`.
//! - [`bench`]: the replan timings behind `skilldiffuser bench`.

pub mod bench;
pub mod policy;
pub mod train;
