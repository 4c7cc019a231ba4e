//! The register tile: one block of C accumulated over one block of packed weights, on the
//! CPU's vector unit (AVX-512F, AVX2 + FMA) or portable loops — and the prefetch of the block
//! after it.

use super::{Dest, HALF, MR, NR, Simd, from_bf16};
#[cfg(target_arch = "x86_64")]
use super::{avx2, avx512};

// `avx2::group` dispatches groups of 1 ..= 6 rows, the streaming ones up to 4.
#[cfg(target_arch = "x86_64")]
const _: () = assert!(
    avx2::STREAM_ROWS == 4 && avx2::REUSE_ROWS == 6,
    "dispatch a half_tile for every group size"
);

/// How many passes over a block's weights a streaming tile of `rows` rows makes: the AVX2 kernel
/// runs half panels × groups of up to `avx2::STREAM_ROWS` rows, the others the whole tile at once.
pub(super) fn passes(rows: usize, simd: Simd) -> usize {
    match simd {
        #[cfg(target_arch = "x86_64")]
        Simd::Avx2 => 2 * rows.div_ceil(avx2::STREAM_ROWS),
        _ => 1,
    }
}

/// How a tile meets its block of weights.
#[derive(Clone, Copy)]
pub(super) enum Feed {
    /// The product has few rows and is bound by streaming its weights from memory: while this
    /// block is computed, the next is prefetched, and this tile's first pass over it is `pass`.
    Stream { next: Prefetch, pass: usize },
    /// The product has many rows: the block is reused from L1 by every tile and the prefetches
    /// would only take issue slots from the multiply-adds.
    Reuse,
}

/// The block after the current one, to be brought into L2 while this one is computed: pass `q`
/// of `passes` asks for its `q`-th slice of `bytes` at `start`. Addresses only: a prefetch never
/// faults and is never dereferenced.
#[derive(Clone, Copy)]
pub(super) struct Prefetch {
    pub(super) start: *const i8,
    pub(super) bytes: usize,
    pub(super) passes: usize,
}

impl Prefetch {
    pub(super) const NONE: Prefetch = Prefetch {
        start: std::ptr::null(),
        bytes: 0,
        passes: 1,
    };

    /// The byte range pass `q` prefetches.
    pub(super) fn slice(&self, q: usize) -> (*const i8, usize) {
        let (lo, hi) = (
            self.bytes * q / self.passes,
            self.bytes * (q + 1) / self.passes,
        );
        (self.start.wrapping_add(lo), hi.saturating_sub(lo))
    }
}

/// A weight element the kernels read.
pub(super) trait Weight: Copy {
    const BF16: bool;
    fn value(self) -> f32;
}

impl Weight for f32 {
    const BF16: bool = false;
    fn value(self) -> f32 {
        self
    }
}

impl Weight for u16 {
    const BF16: bool = true;
    fn value(self) -> f32 {
        from_bf16(self)
    }
}

/// One `≤ MR × NR` block of C, accumulated over one K block (or the part of it in the depth range).
pub(super) struct Tile<'a> {
    pub(super) a: &'a [f32],
    pub(super) rows: &'a [usize],
    /// The first column of A (row of W) this tile reads, and how many it reads.
    pub(super) kb: usize,
    pub(super) kc: usize,
    /// C from this tile's top-left corner.
    pub(super) c: Dest<'a>,
    /// `Some(bias)` on the depth range's first block (C starts at the bias), `None` after (C
    /// accumulates).
    pub(super) bias: Option<&'a [f32]>,
    /// Whether to prefetch the next block (only the AVX2 kernel does; the AVX-512 tile and the
    /// portable loops make one pass and do not).
    pub(super) feed: Feed,
}

impl Tile<'_> {
    /// `w`: the block's two half panels, `kc` rows of `HALF` weights each.
    pub(super) fn run<W: Weight>(mut self, w: [&[W]; 2], simd: Simd) {
        // What the kernel reads and writes, checked here (once per tile, not per element):
        // `matmul` asserted that every row of A holds K values; these bound C and W.
        let (_, c_len) = self.c.raw();
        assert!(
            self.rows.len() <= MR && c_len >= (self.rows.len() - 1) * self.c.ldc + NR,
            "tile out of C"
        );
        assert!(
            w.iter().all(|h| h.len() >= self.kc * HALF),
            "panel shorter than the K block"
        );
        match simd {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: the CPU has AVX-512F (`Simd::detect`); `tile`'s contract (A rows, C
            // extent, W length) is asserted above and in `matmul`.
            Simd::Avx512 => unsafe {
                match self.rows.len() {
                    12 => avx512::tile::<12, W>(&mut self, w),
                    11 => avx512::tile::<11, W>(&mut self, w),
                    10 => avx512::tile::<10, W>(&mut self, w),
                    9 => avx512::tile::<9, W>(&mut self, w),
                    8 => avx512::tile::<8, W>(&mut self, w),
                    7 => avx512::tile::<7, W>(&mut self, w),
                    6 => avx512::tile::<6, W>(&mut self, w),
                    5 => avx512::tile::<5, W>(&mut self, w),
                    4 => avx512::tile::<4, W>(&mut self, w),
                    3 => avx512::tile::<3, W>(&mut self, w),
                    2 => avx512::tile::<2, W>(&mut self, w),
                    _ => avx512::tile::<1, W>(&mut self, w),
                }
            },
            #[cfg(target_arch = "x86_64")]
            Simd::Avx2 => {
                // 16 ymm registers hold 4 (streaming) or 6 rows × 16 columns: the tile runs as
                // half panels × row groups.
                let size = match self.feed {
                    Feed::Stream { .. } => avx2::STREAM_ROWS,
                    Feed::Reuse => avx2::REUSE_ROWS,
                };
                for (group, r0) in (0..self.rows.len()).step_by(size).enumerate() {
                    let rows = (self.rows.len() - r0).min(size);
                    for (half, w) in w.into_iter().enumerate() {
                        // SAFETY: the CPU has AVX2 and FMA (`Simd::detect`); the contract is
                        // asserted above and in `matmul`, and `r0 + rows ≤ self.rows.len()`.
                        unsafe {
                            match self.feed {
                                Feed::Stream { next, pass } => {
                                    let next = next.slice(pass + 2 * group + half);
                                    avx2::group::<true, W>(&mut self, w, r0, rows, half, next)
                                }
                                Feed::Reuse => {
                                    let none = (std::ptr::null(), 0);
                                    avx2::group::<false, W>(&mut self, w, r0, rows, half, none)
                                }
                            }
                        }
                    }
                }
            }
            _ => self.portable(w),
        }
    }

    /// The same arithmetic without intrinsics (any CPU; also the reference the tests compare to).
    fn portable<W: Weight>(self, w: [&[W]; 2]) {
        let (c, _) = self.c.raw();
        for (r, &start) in self.rows.iter().enumerate() {
            // SAFETY: `run` asserted that this tile's rows lie in C; only this tile touches
            // these `NR` elements of row `r` (the threads of a product write disjoint panels).
            let c = unsafe { std::slice::from_raw_parts_mut(c.add(r * self.c.ldc), NR) };
            let a = &self.a[start + self.kb..start + self.kb + self.kc];
            let mut acc = [0f32; NR];
            match self.bias {
                Some(b) => acc.copy_from_slice(b),
                None => acc.copy_from_slice(c),
            }
            for (kk, &x) in a.iter().enumerate() {
                for (j, acc) in acc.iter_mut().enumerate() {
                    *acc += x * w[j / HALF][kk * HALF + j % HALF].value();
                }
            }
            c.copy_from_slice(&acc);
        }
    }
}
