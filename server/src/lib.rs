//! SkillDiffuser: skill-conditioned diffusion planning (Liang et al., CVPR 2024), trained and
//! served on CPU with candle.
//!
//! - [`policy`]: the method itself, pure candle (see `ARCHITECTURE.md`).
//! - [`train`]: the dataset reader and the training loop behind `skilldiffuser train`.
//! - [`serve`]: the gRPC policy server behind `skilldiffuser serve`.
//! - [`bench`]: the replan timings behind `skilldiffuser bench`; [`bench_train`]: the training
//!   step timings behind `skilldiffuser bench-train`.
//! - [`probe`]: the instruction-sensitivity probe behind `skilldiffuser probe-skills`.

#![warn(clippy::undocumented_unsafe_blocks, clippy::missing_safety_doc)]

pub mod bench;
pub mod bench_serve;
pub mod bench_train;
pub mod policy;
pub mod probe;
pub mod serve;
pub mod train;

/// Every binary that links this crate (the CLI, the tests) allocates with mimalloc: glibc's
/// malloc hands freed tensor buffers back to the kernel and page-faults them in again on the
/// next op, which made training spend most of its time in the kernel.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;
