//! The AVX2 + FMA kernel: the AVX-512 tile's arithmetic (each element starts at the bias or C and
//! takes one fused multiply-add per K row, in order), so both give bit-identical results.

use super::{HALF, Tile, Weight};
use std::arch::x86_64::*;

/// Rows per register group when the product streams its weights: 2 accumulators per row, 2
/// weights and a broadcast; at 4 rows that is 11 of the 16 ymm registers with room for the
/// compiler to hoist all four broadcasts. At 6 rows (with the next block's prefetch in the K step)
/// it hoisted six and reloaded accumulators from the stack every step (the kernel-rate test,
/// built at 6 and at 4 rows: 8 rows streamed at 13.5–14.5 GB/s and 14.8–16.7; 256 rows 0.5 and
/// 1.0–1.2).
pub(super) const STREAM_ROWS: usize = 4;
/// Rows per group when the block is reused from L1 by many rows: without the prefetches the
/// K step is 2 loads, 6 broadcasts and 12 fused multiply-adds in 15 registers, no spills (the
/// shape of candle's gemm kernel, `x2x6`).
pub(super) const REUSE_ROWS: usize = 6;
const PREFETCH: usize = 32;
/// K rows per turn of the loop. Paired in-process runs against one row per turn (the paper
/// config, batch 1, median time ratio of 200 rounds): 0.966 / 0.981; 2 and 8 rows per turn
/// were 1.7% and 1.2% slower than 4.
const UNROLL: usize = 4;

/// Loads 8 weights as f32 (bf16 widens by a 16-bit shift, which is exact).
///
/// # Safety
/// The CPU has AVX2, and `p` points at 8 readable `W`s (unaligned is fine).
#[target_feature(enable = "avx2,fma")]
unsafe fn load8<W: Weight>(p: *const W) -> __m256 {
    // SAFETY: the caller guarantees 8 readable elements at `p`; the loads are unaligned.
    unsafe {
        if W::BF16 {
            let h = _mm_loadu_si128(p as *const __m128i);
            _mm256_castsi256_ps(_mm256_slli_epi32::<16>(_mm256_cvtepu16_epi32(h)))
        } else {
            _mm256_loadu_ps(p as *const f32)
        }
    }
}

/// Rows `r0 .. r0 + R` × columns `16·half .. 16·half + 16` of the tile in 2·R registers, from
/// `w`, that half panel's `t.kc · HALF` weights. When
/// `STREAM`, the `next` bytes (the next block's share for this pass) are prefetched into L2 on
/// the way, and this block's weights ahead into L1.
///
/// # Safety
/// The CPU has AVX2 and FMA; `r0 + R ≤ t.rows.len()`, `half < 2`; otherwise the AVX-512
/// tile's contract (`Tile::run` and `PackedMatrix::matmul` assert it).
#[target_feature(enable = "avx2,fma")]
unsafe fn half_tile<const R: usize, const STREAM: bool, W: Weight>(
    t: &mut Tile<'_>,
    w: &[W],
    r0: usize,
    half: usize,
    next: (*const i8, usize),
) {
    // SAFETY: every pointer below stays inside A, C, the bias or W by the contract above;
    // the prefetches use `wrapping_add` and never dereference.
    unsafe {
        let col = 16 * half;
        let (c, ldc) = (t.c.raw().0.add(r0 * t.c.ldc + col), t.c.ldc);
        let mut acc = [[_mm256_setzero_ps(); 2]; R];
        for (r, acc) in acc.iter_mut().enumerate() {
            let src = match t.bias {
                Some(b) => b.as_ptr().add(col),
                None => c.add(r * ldc) as *const f32,
            };
            acc[0] = _mm256_loadu_ps(src);
            acc[1] = _mm256_loadu_ps(src.add(8));
        }
        let mut rows = [std::ptr::null::<f32>(); R];
        for (r, row) in rows.iter_mut().enumerate() {
            *row = t.a.as_ptr().add(t.rows[r0 + r] + t.kb);
        }
        let wp = w.as_ptr();
        let kc = t.kc;
        // The next block's lines, spread evenly over this pass: `due` gains `lines` per K row
        // and pays `kc` per line asked for (no division in the loop).
        let (mut next, lines) = (next.0, next.1.div_ceil(64));
        let mut due = 0;
        let mut ask_next = |k_rows: usize| {
            due += k_rows * lines;
            while due >= kc {
                _mm_prefetch::<_MM_HINT_T1>(next);
                next = next.wrapping_add(64);
                due -= kc;
            }
        };
        // One K row of A times the row's 16 weights, into every accumulator.
        let step = |acc: &mut [[__m256; 2]; R], kk: usize| {
            let w0 = load8(wp.add(kk * HALF));
            let w1 = load8(wp.add(kk * HALF + 8));
            for r in 0..R {
                let x = _mm256_set1_ps(*rows[r].add(kk));
                acc[r][0] = _mm256_fmadd_ps(x, w0, acc[r][0]);
                acc[r][1] = _mm256_fmadd_ps(x, w1, acc[r][1]);
            }
            // SAFETY: an empty asm block reads and writes nothing; the compiler must assume it
            // touches memory, so the next row's loads are not hoisted above it (hoisted, the
            // broadcasts of all the unrolled rows spilled to the stack).
            std::arch::asm!("", options(nostack, preserves_flags));
        };
        // `UNROLL` K rows per turn, the prefetches' bookkeeping paid once for them all.
        let turns = kc / UNROLL;
        for kk in (0..turns).map(|turn| turn * UNROLL) {
            if STREAM {
                ask_next(UNROLL);
                // The first pass over a panel brings its weights from DRAM: ask ahead.
                let ahead = wp.wrapping_add((kk + PREFETCH) * HALF) as *const i8;
                for line in (0..UNROLL * HALF * size_of::<W>()).step_by(64) {
                    _mm_prefetch::<_MM_HINT_T0>(ahead.wrapping_add(line));
                }
            }
            for u in 0..UNROLL {
                step(&mut acc, kk + u);
            }
        }
        for kk in turns * UNROLL..kc {
            if STREAM {
                ask_next(1);
            }
            step(&mut acc, kk);
        }
        for (r, acc) in acc.iter().enumerate() {
            _mm256_storeu_ps(c.add(r * ldc), acc[0]);
            _mm256_storeu_ps(c.add(r * ldc + 8), acc[1]);
        }
    }
}

/// Rows `r0 .. r0 + rows` of the tile over half panel `half`: `rows ≤ STREAM_ROWS` when
/// streaming, `≤ REUSE_ROWS` otherwise.
///
/// # Safety
/// As [`half_tile`], with `r0 + rows ≤ t.rows.len()`.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn group<const STREAM: bool, W: Weight>(
    t: &mut Tile<'_>,
    w: &[W],
    r0: usize,
    rows: usize,
    half: usize,
    next: (*const i8, usize),
) {
    // SAFETY: the caller's contract is `half_tile`'s, for the `rows` rows dispatched here.
    unsafe {
        match rows {
            1 => half_tile::<1, STREAM, W>(t, w, r0, half, next),
            2 => half_tile::<2, STREAM, W>(t, w, r0, half, next),
            3 => half_tile::<3, STREAM, W>(t, w, r0, half, next),
            4 => half_tile::<4, STREAM, W>(t, w, r0, half, next),
            5 if !STREAM => half_tile::<5, false, W>(t, w, r0, half, next),
            6 if !STREAM => half_tile::<6, false, W>(t, w, r0, half, next),
            _ => unreachable!("a group of {rows} rows"),
        }
    }
}
