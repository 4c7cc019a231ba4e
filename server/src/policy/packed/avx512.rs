//! The AVX-512F register tile: `MR × NR` accumulators in 2·MR zmm registers.

use super::{HALF, Tile, Weight};
use std::arch::x86_64::*;

/// Prefetch distance in K rows of a panel (`PREFETCH · HALF` weights ahead in each half).
const PREFETCH: usize = 32;

/// Loads 16 weights as f32 (bf16 widens by a 16-bit shift, which is exact).
///
/// # Safety
/// The CPU has AVX-512F, and `p` points at 16 readable `W`s (unaligned is fine).
#[target_feature(enable = "avx512f")]
unsafe fn load16<W: Weight>(p: *const W) -> __m512 {
    // SAFETY: the caller guarantees 16 readable elements at `p`; the loads are unaligned.
    unsafe {
        if W::BF16 {
            let h = _mm256_loadu_si256(p as *const __m256i);
            _mm512_castsi512_ps(_mm512_slli_epi32::<16>(_mm512_cvtepu16_epi32(h)))
        } else {
            _mm512_loadu_ps(p as *const f32)
        }
    }
}

/// `R` rows × 32 columns in 2·R registers.
///
/// # Safety
/// The CPU has AVX-512F; `t.rows.len() == R`; every `t.rows[r] + t.kb + t.kc ≤ t.a.len()`;
/// `t.c` holds `(R − 1)·t.c.ldc + NR` elements (and `t.bias`, if any, `NR`); each half
/// panel of `w` holds `t.kc · HALF` weights. `Tile::run` and `PackedMatrix::matmul` assert all of these.
#[target_feature(enable = "avx512f")]
pub(super) unsafe fn tile<const R: usize, W: Weight>(t: &mut Tile<'_>, w: [&[W]; 2]) {
    // SAFETY: every pointer below stays inside A, C, the bias or W by the contract above;
    // the prefetches use `wrapping_add` and never dereference.
    unsafe {
        let (c, ldc) = (t.c.raw().0, t.c.ldc);
        let mut acc = [[_mm512_setzero_ps(); 2]; R];
        for (r, acc) in acc.iter_mut().enumerate() {
            let src = match t.bias {
                Some(b) => b.as_ptr(),
                None => c.add(r * ldc) as *const f32,
            };
            acc[0] = _mm512_loadu_ps(src);
            acc[1] = _mm512_loadu_ps(src.add(16));
        }
        let mut rows = [std::ptr::null::<f32>(); R];
        for (r, row) in rows.iter_mut().enumerate() {
            *row = t.a.as_ptr().add(t.rows[r] + t.kb);
        }
        let (w0p, w1p) = (w[0].as_ptr(), w[1].as_ptr());
        for kk in 0..t.kc {
            // Weights come from DRAM once: ask for both halves' PREFETCH rows ahead of use (a
            // hint that never faults, so running past the end is harmless).
            _mm_prefetch::<_MM_HINT_T0>(w0p.wrapping_add((kk + PREFETCH) * HALF) as *const i8);
            _mm_prefetch::<_MM_HINT_T0>(w1p.wrapping_add((kk + PREFETCH) * HALF) as *const i8);
            let w0 = load16(w0p.add(kk * HALF));
            let w1 = load16(w1p.add(kk * HALF));
            for r in 0..R {
                let x = _mm512_set1_ps(*rows[r].add(kk));
                acc[r][0] = _mm512_fmadd_ps(x, w0, acc[r][0]);
                acc[r][1] = _mm512_fmadd_ps(x, w1, acc[r][1]);
            }
        }
        for (r, acc) in acc.iter().enumerate() {
            _mm512_storeu_ps(c.add(r * ldc), acc[0]);
            _mm512_storeu_ps(c.add(r * ldc + 16), acc[1]);
        }
    }
}
