//! Pre-packed matrix multiply for inference: `C (M, N) = A (M, K) · W (K, N) + bias`, with the
//! weights packed once, at load time, into exactly the order the kernel reads them.
//!
//! Why not candle's matmul: at batch 1 (M = 16 rows per convolution) planning is bound by
//! streaming the weights from memory, and a general GEMM repacks `W` on every call (a second pass
//! over 239 MB per U-Net forward for the paper network). Here `W` is read once per call, linearly,
//! in f32 or bf16, and rows of `A` are addressed by offset, so a convolution's im2col matrix is
//! its padded input itself (row `l` of the patches is `k` consecutive input rows) — no copy.
//!
//! Blocking (BLIS-style, sized for a 48 KB L1 and 2 MB L2): `K` in blocks of [`KC`], `N` in
//! panels of [`NR`] columns, `M` in tiles of [`MR`] rows; the packed layout is
//! `[k block][panel][k in block][NR]`. The AVX-512 tile keeps `MR × NR` accumulators in 16
//! registers; other CPUs run the same blocking with portable loops.

use serde::{Deserialize, Serialize};

/// Columns per panel: two AVX-512 registers.
pub const NR: usize = 32;
/// Rows per register tile.
pub const MR: usize = 12;
/// Depth of a K block: one `KC × NR` f32 panel block is 32 KB and stays in L1 across all tiles.
pub const KC: usize = 256;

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
        for kb in (0..k).step_by(KC) {
            let kc = KC.min(k - kb);
            for p in 0..np {
                for kk in kb..kb + kc {
                    for j in p * NR..(p + 1) * NR {
                        packed.push(if j < n { w[kk * n + j] } else { 0.0 });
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
        let (k, n, m) = (self.k, self.n, row_starts.len());
        assert!(row_starts.iter().all(|&s| s + k <= a.len()), "row out of A");
        assert_eq!(out.len(), m * n, "out is not M×N");
        let np = n.div_ceil(NR);
        let ldc = np * NR;
        // Whole panels accumulate in place; a ragged N goes through a padded buffer.
        let mut padded = Vec::new();
        let c: &mut [f32] = if ldc == n {
            out
        } else {
            padded.resize(m * ldc, 0.0);
            &mut padded
        };
        let avx512 = avx512_available();
        let mut offset = 0; // into the packed panels, in elements
        for kb in (0..k).step_by(KC) {
            let kc = KC.min(k - kb);
            for p in 0..np {
                for mb in (0..m).step_by(MR) {
                    let rows = &row_starts[mb..(mb + MR).min(m)];
                    let tile = Tile {
                        a,
                        rows,
                        kb,
                        kc,
                        c: &mut c[mb * ldc + p * NR..],
                        ldc,
                        bias: (kb == 0).then(|| &self.bias[p * NR..(p + 1) * NR]),
                    };
                    match &self.panels {
                        Panels::F32(w) => tile.run(&w[offset..offset + kc * NR], avx512),
                        Panels::Bf16(w) => tile.run(&w[offset..offset + kc * NR], avx512),
                    }
                }
                offset += kc * NR;
            }
        }
        if ldc != n {
            for (dst, src) in out.chunks_exact_mut(n).zip(padded.chunks_exact(ldc)) {
                dst.copy_from_slice(&src[..n]);
            }
        }
    }
}

fn avx512_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// A weight element the kernels read.
trait Weight: Copy {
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

/// One `≤ MR × NR` block of C, accumulated over one K block.
struct Tile<'a> {
    a: &'a [f32],
    rows: &'a [usize],
    kb: usize,
    kc: usize,
    /// C from this tile's top-left corner, row stride `ldc`.
    c: &'a mut [f32],
    ldc: usize,
    /// `Some(bias)` on the first K block (C starts at the bias), `None` after (C accumulates).
    bias: Option<&'a [f32]>,
}

impl Tile<'_> {
    fn run<W: Weight>(mut self, w: &[W], avx512: bool) {
        // What the kernel reads and writes, checked here (once per tile, not per element):
        // `matmul` asserted that every row of A holds K values; these bound C and W.
        assert!(
            self.rows.len() <= MR && self.c.len() >= (self.rows.len() - 1) * self.ldc + NR,
            "tile out of C"
        );
        assert!(w.len() >= self.kc * NR, "panel shorter than the K block");
        #[cfg(target_arch = "x86_64")]
        if avx512 {
            // SAFETY: the CPU has AVX-512F (checked at run time by the caller); `tile`'s
            // contract (A rows, C extent, W length) is asserted above and in `matmul`.
            unsafe {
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
            }
            return;
        }
        let _ = avx512;
        self.portable(w);
    }

    /// The same arithmetic without intrinsics (any CPU; also the reference the tests compare to).
    fn portable<W: Weight>(self, w: &[W]) {
        for (r, &start) in self.rows.iter().enumerate() {
            let a = &self.a[start + self.kb..start + self.kb + self.kc];
            let mut acc = [0f32; NR];
            match self.bias {
                Some(b) => acc.copy_from_slice(b),
                None => acc.copy_from_slice(&self.c[r * self.ldc..r * self.ldc + NR]),
            }
            for (kk, &x) in a.iter().enumerate() {
                for (j, acc) in acc.iter_mut().enumerate() {
                    *acc += x * w[kk * NR + j].value();
                }
            }
            self.c[r * self.ldc..r * self.ldc + NR].copy_from_slice(&acc);
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::{NR, Tile, Weight};
    use std::arch::x86_64::*;

    /// Prefetch distance in K rows of a panel (`PREFETCH · NR` weights ahead).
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
    /// `t.c` holds `(R − 1)·t.ldc + NR` elements (and `t.bias`, if any, `NR`); `w` holds
    /// `t.kc · NR` weights. `Tile::run` and `PackedMatrix::matmul` assert all of these.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn tile<const R: usize, W: Weight>(t: &mut Tile<'_>, w: &[W]) {
        // SAFETY: every pointer below stays inside A, C, the bias or W by the contract above;
        // the prefetches use `wrapping_add` and never dereference.
        unsafe {
            let c = t.c.as_mut_ptr();
            let mut acc = [[_mm512_setzero_ps(); 2]; R];
            for (r, acc) in acc.iter_mut().enumerate() {
                let src = match t.bias {
                    Some(b) => b.as_ptr(),
                    None => c.add(r * t.ldc) as *const f32,
                };
                acc[0] = _mm512_loadu_ps(src);
                acc[1] = _mm512_loadu_ps(src.add(16));
            }
            let mut rows = [std::ptr::null::<f32>(); R];
            for (r, row) in rows.iter_mut().enumerate() {
                *row = t.a.as_ptr().add(t.rows[r] + t.kb);
            }
            let wp = w.as_ptr();
            for kk in 0..t.kc {
                // Weights come from DRAM once: ask for them PREFETCH rows ahead of use (a hint
                // that never faults, so running past the end is harmless).
                let ahead = wp.wrapping_add((kk + PREFETCH) * NR) as *const i8;
                _mm_prefetch::<_MM_HINT_T0>(ahead);
                if !W::BF16 {
                    _mm_prefetch::<_MM_HINT_T0>(ahead.wrapping_add(64));
                }
                let w0 = load16(wp.add(kk * NR));
                let w1 = load16(wp.add(kk * NR + 16));
                for r in 0..R {
                    let x = _mm512_set1_ps(*rows[r].add(kk));
                    acc[r][0] = _mm512_fmadd_ps(x, w0, acc[r][0]);
                    acc[r][1] = _mm512_fmadd_ps(x, w1, acc[r][1]);
                }
            }
            for (r, acc) in acc.iter().enumerate() {
                _mm512_storeu_ps(c.add(r * t.ldc), acc[0]);
                _mm512_storeu_ps(c.add(r * t.ldc + 16), acc[1]);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::rng::Rng;

    fn naive(a: &[f32], rows: &[usize], w: &[f32], b: &[f32], k: usize, n: usize) -> Vec<f32> {
        let mut out = vec![0f32; rows.len() * n];
        for (r, &s) in rows.iter().enumerate() {
            for j in 0..n {
                let dot: f64 = (0..k).map(|kk| (a[s + kk] * w[kk * n + j]) as f64).sum();
                out[r * n + j] = dot as f32 + b[j];
            }
        }
        out
    }

    #[test]
    fn matches_a_naive_product_on_ragged_shapes_with_overlapping_rows() {
        let mut rng = Rng::new(7);
        // K spans several blocks with a ragged tail, N a ragged last panel, M a ragged last tile.
        for &(m, k, n) in &[(1, 5, 3), (13, 600, 70), (16, 256, 32), (9, 257, 33)] {
            let a = rng.normal_vec(m * 3 + k); // row r starts at 3r: rows overlap like im2col
            let rows: Vec<usize> = (0..m).map(|r| 3 * r).collect();
            let w = rng.normal_vec(k * n);
            let b = rng.normal_vec(n);
            let want = naive(&a, &rows, &w, &b, k, n);
            for precision in [WeightPrecision::F32, WeightPrecision::Bf16] {
                let packed = PackedMatrix::new(&w, &b, k, n, precision);
                let mut got = vec![0f32; m * n];
                packed.matmul(&a, &rows, &mut got);
                // bf16 keeps 8 significant bits: ≤ 2⁻⁹ relative per weight; the sum grows like √K.
                let tol = match precision {
                    WeightPrecision::F32 => 1e-4 * (k as f32).sqrt(),
                    WeightPrecision::Bf16 => 1e-2 * (k as f32).sqrt(),
                };
                let err = got
                    .iter()
                    .zip(&want)
                    .map(|(g, w)| (g - w).abs())
                    .fold(0f32, f32::max);
                assert!(
                    err < tol,
                    "{m}×{k}×{n} {precision:?}: max error {err} ≥ {tol}"
                );
            }
        }
    }

    #[test]
    fn the_intrinsics_and_portable_tiles_agree() {
        let mut rng = Rng::new(1);
        let (k, n) = (300, 32);
        let a = rng.normal_vec(8 * k);
        let w = rng.normal_vec(k * n);
        let packed = PackedMatrix::new(&w, &vec![0.5; n], k, n, WeightPrecision::F32);
        let Panels::F32(panels) = &packed.panels else {
            unreachable!()
        };
        let rows: Vec<usize> = (0..8).map(|r| r * k).collect();
        let run = |avx512: bool| {
            let mut c = vec![0f32; 8 * NR];
            let mut offset = 0;
            for kb in (0..k).step_by(KC) {
                let kc = KC.min(k - kb);
                let bias = (kb == 0).then(|| &packed.bias[..NR]);
                let tile = Tile {
                    a: &a,
                    rows: &rows,
                    kb,
                    kc,
                    c: &mut c,
                    ldc: NR,
                    bias,
                };
                tile.run(&panels[offset..offset + kc * NR], avx512);
                offset += kc * NR;
            }
            c
        };
        let portable = run(false);
        let fast = run(avx512_available());
        let err = portable
            .iter()
            .zip(&fast)
            .map(|(p, f)| (p - f).abs())
            .fold(0f32, f32::max);
        assert!(err < 1e-3, "{err}");
    }

    #[test]
    fn bf16_rounds_to_nearest_even() {
        assert_eq!(from_bf16(to_bf16(1.0)), 1.0);
        assert_eq!(from_bf16(to_bf16(1.0 + 1.0 / 256.0)), 1.0); // tie → even
        assert_eq!(from_bf16(to_bf16(1.0 + 3.0 / 256.0)), 1.0 + 4.0 / 256.0);
        assert!(from_bf16(to_bf16(f32::NAN)).is_nan());
    }
}
