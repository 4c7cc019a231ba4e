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

/// Keeps freed memory mapped instead of handing it back to the kernel. A training step frees and
/// allocates the same buffer sizes every step; with mimalloc's default purge delay (10 ms) the next
/// step pays a page fault and a zeroed page for each of them again (2–3% of a default-config step on
/// a quiet machine, more under load; docs/training-speed.md). The process's footprint stays at its peak, which for training is bounded by
/// the batch; the server keeps the default.
pub fn keep_freed_memory() {
    // `mi_option_purge_delay` in mimalloc's `mi_option_e` (15 in the v2 and v3 headers that
    // libmimalloc-sys 0.1.49 builds; the crate names the options around it but not this one).
    const MI_OPTION_PURGE_DELAY: std::ffi::c_int = 15;
    unsafe extern "C" {
        fn mi_option_set(option: std::ffi::c_int, value: std::ffi::c_long);
    }
    // SAFETY: mimalloc is linked (it is the global allocator above) and `mi_option_set` only stores
    // an option value, which mimalloc reads on its next purge; −1 means never purge.
    unsafe { mi_option_set(MI_OPTION_PURGE_DELAY, -1) }
}
