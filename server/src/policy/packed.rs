//! Pre-packed matrix multiply for inference: `C (M, N) = A (M, K) · W (K, N) + bias`, with the
//! weights packed once, at load time, into exactly the order the kernel reads them.
//!
//! Why not candle's matmul: at batch 1 (M = 2–16 rows per convolution) planning is bound by
//! streaming the weights from memory, and a general GEMM repacks `W` on every call (a second pass
//! over 239 MB per U-Net forward for the paper network). Here `W` is read once per call, linearly,
//! in f32 or bf16, and rows of `A` are addressed by offset, so a convolution's im2col matrix is
//! its padded input itself (row `l` of the patches is `k` consecutive input rows) — no copy.
//!
//! Blocking (BLIS-style, sized for a 48 KB L1 and 2 MB L2): `K` in blocks of [`KC`], `N` in
//! panels of [`NR`] columns, `M` in tiles of [`MR`] rows; the packed layout is
//! `[panel][k block][half][k in block][NR / 2]`: each half panel of a block is contiguous, so a
//! pass over 16 columns reads its weights in order, and a thread's share of the panels is one
//! contiguous run of memory, read front to back. The AVX-512 tile keeps `MR × NR` accumulators in 16
//! registers; the AVX2 + FMA tile does the same arithmetic as half panels × 4-row groups (bit for
//! bit the AVX-512 result); other CPUs run the same blocking with portable loops.

use super::inference_ops::Simd;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::marker::PhantomData;
use std::ops::Range;
use tile::{Feed, Prefetch, Tile, Weight, passes};

/// Columns per panel: two AVX-512 registers.
pub const NR: usize = 32;
/// Columns of a half panel: one AVX-512 register, two AVX2 ones.
pub const HALF: usize = NR / 2;
/// Rows per register tile.
pub const MR: usize = 12;
/// Depth of a K block: one `KC × NR` f32 panel block is 32 KB and stays in L1 across all tiles.
pub const KC: usize = 256;
/// The most rows a product has and still streams its weights with prefetches: each weight meets
/// at most 8 rows, 4 FLOP per byte, below this machine's balance of 6–7 (two cores' 175 GFLOP/s
/// over 28 GB/s, `bench`'s probes); at 16 rows (8 FLOP per byte) the multiply-adds bind. Batch
/// 1 with guidance has 2–16 rows (16 at the full horizon), batch 16 has 32–256.
pub const STREAM_MAX_ROWS: usize = 8;
/// The smallest product (multiply-adds) worth splitting between threads: below it, handing the
/// halves to the pool costs more than the second core saves.
pub const PARALLEL_MIN_MACS: usize = 1 << 20;
/// The same for a product that streams at least this many bytes of weights: at batch 1 (M = 2)
/// the condition projections do few multiply-adds but read 0.8–1.5 MB, at one core's rate.
pub const PARALLEL_MIN_BYTES: usize = 256 << 10;

/// Shares of a split product per thread: more shares than threads, so that a thread that
/// starts late (woken from sleep) or runs slow (a shared VM) leaves the shares it has not
/// reached to the other, whose pool steals them. Paired in-process runs (each variant in turn,
/// 200 rounds, median time ratio): 4 per thread 0.976 / 0.984 of 1 per thread at batch 1 of
/// the paper config, 0.958 of the shipped default, 0.999 at batch 16; identical paths read 1.001.
pub const SHARES_PER_THREAD: usize = 4;

/// How packed weights are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum WeightPrecision {
    /// The checkpoint's fp32 values.
    #[default]
    F32,
    /// bfloat16 (round to nearest even): half the bytes to stream; products still accumulate in
    /// f32.
    Bf16,
}

#[derive(Debug, Clone)]
enum Panels {
    F32(Vec<f32>),
    Bf16(Vec<u16>),
}

/// A `(K, N)` weight matrix and its bias, packed for [`PackedMatrix::matmul`].
#[derive(Debug, Clone)]
pub struct PackedMatrix {
    k: usize,
    n: usize,
    panels: Panels,
    /// `N` rounded up to whole panels, zero-padded.
    bias: Vec<f32>,
}

fn to_bf16(x: f32) -> u16 {
    let bits = x.to_bits();
    if x.is_nan() {
        return ((bits >> 16) | 0x40) as u16;
    }
    let round = 0x7fff + ((bits >> 16) & 1);
    ((bits + round) >> 16) as u16
}

fn from_bf16(x: u16) -> f32 {
    f32::from_bits((x as u32) << 16)
}

impl PackedMatrix {
    /// Packs row-major `w (K, N)` and `bias (N)`.
    pub fn new(w: &[f32], bias: &[f32], k: usize, n: usize, precision: WeightPrecision) -> Self {
        assert_eq!(w.len(), k * n, "weight is not K×N");
        assert_eq!(bias.len(), n, "bias is not N");
        let np = n.div_ceil(NR);
        let mut packed = Vec::with_capacity(np * NR * k);
        for p in 0..np {
            for kb in (0..k).step_by(KC) {
                let kc = KC.min(k - kb);
                for half in 0..2 {
                    let cols = p * NR + half * HALF..p * NR + (half + 1) * HALF;
                    for kk in kb..kb + kc {
                        for j in cols.clone() {
                            packed.push(if j < n { w[kk * n + j] } else { 0.0 });
                        }
                    }
                }
            }
        }
        let panels = match precision {
            WeightPrecision::F32 => Panels::F32(packed),
            WeightPrecision::Bf16 => Panels::Bf16(packed.into_iter().map(to_bf16).collect()),
        };
        let mut b = bias.to_vec();
        b.resize(np * NR, 0.0);
        Self {
            k,
            n,
            panels,
            bias: b,
        }
    }

    /// Rows (`K`) and columns (`N`).
    pub fn dims(&self) -> (usize, usize) {
        (self.k, self.n)
    }

    /// Bytes of packed weights streamed per call.
    pub fn bytes(&self) -> usize {
        match &self.panels {
            Panels::F32(v) => v.len() * 4,
            Panels::Bf16(v) => v.len() * 2,
        }
    }

    /// `out (M, N) = A · W + bias`, where row `r` of `A` is `a[row_starts[r] .. row_starts[r] + K]`.
    pub fn matmul(&self, a: &[f32], row_starts: &[usize], out: &mut [f32]) {
        self.matmul_over(a, row_starts, 0..self.k, out)
    }

    /// The same product over the rows `depth` of `W` (columns of `A`) only: the caller knows
    /// `A` is zero in the others (a convolution's taps that meet only padding), so their weights
    /// are not read. Each output is still `bias + Σ a·w` summed in order of K, so skipping those
    /// exact zeros leaves the result's bits as they were.
    ///
    /// Inside a rayon pool of more than one thread (`serve --threads`, `bench --threads`), a
    /// product of at least [`PARALLEL_MIN_MACS`] (or [`PARALLEL_MIN_BYTES`] of weights read)
    /// splits its panels between the threads: each streams its own share of the weights, and
    /// every output element is computed by the same instructions in the same order, so the
    /// result does not depend on the thread count.
    pub fn matmul_over(
        &self,
        a: &[f32],
        row_starts: &[usize],
        depth: Range<usize>,
        out: &mut [f32],
    ) {
        let (k, n, m) = (self.k, self.n, row_starts.len());
        assert!(
            depth.start < depth.end && depth.end <= k,
            "depth {depth:?} out of K = {k}"
        );
        assert!(row_starts.iter().all(|&s| s + k <= a.len()), "row out of A");
        assert_eq!(out.len(), m * n, "out is not M×N");
        let np = n.div_ceil(NR);
        if np * NR != n {
            // Whole panels accumulate in place; a ragged N goes through a padded buffer.
            let mut padded = vec![0f32; m * np * NR];
            self.whole_panels(a, row_starts, depth, &mut padded);
            for (dst, src) in out.chunks_exact_mut(n).zip(padded.chunks_exact(np * NR)) {
                dst.copy_from_slice(&src[..n]);
            }
            return;
        }
        self.whole_panels(a, row_starts, depth, out)
    }

    /// [`Self::matmul_over`] into `out (M, panels·NR)`: on this thread, or with the panels
    /// shared between the pool's threads, each writing its columns of `out` in place.
    fn whole_panels(&self, a: &[f32], row_starts: &[usize], depth: Range<usize>, out: &mut [f32]) {
        let (n, m) = (self.n, row_starts.len());
        let np = n.div_ceil(NR);
        debug_assert_eq!(out.len(), m * np * NR);
        let simd = Simd::detect();
        let threads = rayon::current_num_threads().min(np);
        let c = Dest::new(out, np * NR);
        let run = |panels: Range<usize>| {
            let c = c.at(0, panels.start * NR);
            self.panels_into(a, row_starts, depth.clone(), panels, c, simd)
        };
        let streamed = depth.len() * np * NR * self.weight_bytes();
        if threads > 1
            && (m * depth.len() * n >= PARALLEL_MIN_MACS || streamed >= PARALLEL_MIN_BYTES)
        {
            let shares = np.min(SHARES_PER_THREAD * threads);
            (0..shares)
                .into_par_iter()
                .for_each(|t| run(np * t / shares..np * (t + 1) / shares));
        } else {
            run(0..np)
        }
    }

    /// Columns of `panels` into `c`, its column 0 at the first panel's, summed over the rows
    /// `depth` of W.
    fn panels_into(
        &self,
        a: &[f32],
        row_starts: &[usize],
        depth: Range<usize>,
        panels: Range<usize>,
        c: Dest<'_>,
        simd: Simd,
    ) {
        let m = row_starts.len();
        let mut blocks = self.blocks(&depth, &panels).peekable();
        // With few rows, every tile re-reads the block from L1 after the first brought it from
        // memory; while they do, the next block is prefetched into L2, a slice per pass, so the
        // memory stream does not stop between blocks (at batch 1 the re-reads take as long as
        // the stream). With many rows the product is bound by the multiply-adds instead.
        let stream = m <= STREAM_MAX_ROWS;
        let block_passes: usize = (0..m).step_by(MR).map(|mb| passes(m - mb, simd)).sum();
        while let Some(block) = blocks.next() {
            // The span from the first live weight of the next block's first half to the last of
            // its second (a block cut by the depth range brings the dead rows between them too).
            let next = match blocks.peek() {
                Some(b) if stream => Prefetch {
                    start: self.block_start(b),
                    bytes: (b.halves[1] + b.rows.len() * HALF - b.halves[0]) * self.weight_bytes(),
                    passes: block_passes,
                },
                _ => Prefetch::NONE,
            };
            let mut pass = 0;
            for mb in (0..m).step_by(MR) {
                let rows = &row_starts[mb..(mb + MR).min(m)];
                let tile = Tile {
                    a,
                    rows,
                    kb: block.rows.start,
                    kc: block.rows.len(),
                    c: c.at(mb, (block.panel - panels.start) * NR),
                    bias: (block.rows.start == depth.start)
                        .then(|| &self.bias[block.panel * NR..(block.panel + 1) * NR]),
                    feed: if stream {
                        Feed::Stream { next, pass }
                    } else {
                        Feed::Reuse
                    },
                };
                pass += passes(rows.len(), simd);
                let len = block.rows.len() * HALF;
                let [h0, h1] = block.halves;
                match &self.panels {
                    Panels::F32(w) => tile.run([&w[h0..h0 + len], &w[h1..h1 + len]], simd),
                    Panels::Bf16(w) => tile.run([&w[h0..h0 + len], &w[h1..h1 + len]], simd),
                }
            }
        }
    }

    /// The blocks of W the product over `depth` and `panels` reads, in the order it reads them.
    fn blocks<'s>(
        &'s self,
        depth: &'s Range<usize>,
        panels: &'s Range<usize>,
    ) -> impl Iterator<Item = Block> + 's {
        let k = self.k;
        panels.clone().flat_map(move |panel| {
            (0..k).step_by(KC).filter_map(move |kb| {
                let kc = KC.min(k - kb);
                // This block's share of `depth`: a contiguous run of its rows (maybe none).
                let (lo, hi) = (kb.max(depth.start), (kb + kc).min(depth.end));
                // The packed layout is [panel][k block][half][k in block][HALF]; earlier
                // blocks of a panel are full.
                let first = panel * k * NR + kb * NR + (lo - kb) * HALF;
                (lo < hi).then_some(Block {
                    panel,
                    rows: lo..hi,
                    halves: [first, first + kc * HALF],
                })
            })
        })
    }

    fn weight_bytes(&self) -> usize {
        match &self.panels {
            Panels::F32(_) => 4,
            Panels::Bf16(_) => 2,
        }
    }

    /// Where a block's packed weights begin (an address to prefetch, never read through).
    fn block_start(&self, b: &Block) -> *const i8 {
        match &self.panels {
            Panels::F32(w) => w[b.halves[0]..].as_ptr() as *const i8,
            Panels::Bf16(w) => w[b.halves[0]..].as_ptr() as *const i8,
        }
    }
}

/// C `(M, ldc)` as the tiles write it: from a tile's top-left corner, `len` elements. A pointer
/// rather than a slice because the threads of one product write disjoint panels of the same rows
/// (`PackedMatrix::whole_panels`); a tile writes its `NR` columns of each of its rows and no more.
#[derive(Clone, Copy)]
pub(super) struct Dest<'a> {
    ptr: *mut f32,
    len: usize,
    pub(super) ldc: usize,
    out: PhantomData<&'a mut [f32]>,
}

// SAFETY: a `Dest` is shared only between the threads of one product, which write disjoint
// panels of it, and it does not outlive the `&mut` it was made from.
unsafe impl Send for Dest<'_> {}
// SAFETY: as for `Send`.
unsafe impl Sync for Dest<'_> {}

impl<'a> Dest<'a> {
    fn new(out: &'a mut [f32], ldc: usize) -> Self {
        Dest {
            ptr: out.as_mut_ptr(),
            len: out.len(),
            ldc,
            out: PhantomData,
        }
    }

    /// From row `row`, column `col`.
    fn at(self, row: usize, col: usize) -> Self {
        let offset = row * self.ldc + col;
        assert!(offset <= self.len, "tile out of C");
        Dest {
            // SAFETY: `offset ≤ len`, inside (or one past) the slice this was made from.
            ptr: unsafe { self.ptr.add(offset) },
            len: self.len - offset,
            ..self
        }
    }

    /// The first element of the tile and how many from there are C's.
    pub(super) fn raw(self) -> (*mut f32, usize) {
        (self.ptr, self.len)
    }
}

/// One panel's rows of W within one K block.
struct Block {
    panel: usize,
    /// Rows of W (columns of A).
    rows: Range<usize>,
    /// Where they begin in the packed weights, in each half panel.
    halves: [usize; 2],
}

mod tile;

#[cfg(target_arch = "x86_64")]
mod avx512;

#[cfg(target_arch = "x86_64")]
mod avx2;

#[cfg(test)]
mod tests;
