//! AdamW's per-element loops, compiled for the widest vector unit the CPU has.
//!
//! A step streams every parameter's gradient, weight and moments through memory once or twice;
//! compiled for the x86-64 baseline these loops ran four lanes wide and were a sixth of a
//! two-thread training step (docs/training-speed.md, "AdamW on the vector units"). Each width
//! runs the same code with the same order of operations, so results do not depend on the CPU.

use crate::policy::inference_ops::Simd;

/// Partial sums of the squared norm: enough independent chains for the f64 adds to pipeline
/// and vectorise, a fixed number so the sum does not depend on the vector width.
const NORM_LANES: usize = 8;

/// The step's constants in f32, as the update uses them.
#[derive(Clone, Copy)]
pub(super) struct Constants {
    pub scale: f32,
    pub b1: f32,
    pub b2: f32,
    pub c1: f32,
    pub c2: f32,
    pub inv_bc1: f32,
    pub inv_bc2: f32,
    pub eps: f32,
    pub lr: f32,
    pub decay: f32,
}

/// The gradient one variable is updated with: `Σⱼ wⱼ·gⱼ` over the shards' stores, read where it
/// lies. One store at weight 1 is used as it is and two are merged element by element as they
/// are read (a step on two threads writes no merged copy); more go through a buffer.
#[derive(Clone, Copy)]
pub(super) enum Merged<'a> {
    One(&'a [f32]),
    Two((&'a [f32], f32), (&'a [f32], f32)),
    Buffer(&'a [f32]),
}

impl<'a> Merged<'a> {
    /// The merged gradient of `grads`, written into `buffer` only when there are more than two
    /// stores (or one at another weight).
    pub(super) fn of(grads: &[(&'a [f32], f32)], buffer: &'a mut Vec<f32>) -> Self {
        if Self::needs_buffer(grads) {
            let (g0, w0) = grads[0];
            buffer.clear();
            buffer.extend(g0.iter().map(|&x| x * w0));
            for &(g, w) in &grads[1..] {
                for (o, &x) in buffer.iter_mut().zip(g) {
                    *o += x * w;
                }
            }
        }
        Self::written(grads, buffer)
    }

    /// The same gradient as [`Merged::of`] once `of` has written `buffer` (the update pass reads
    /// what the norm pass merged instead of merging again).
    pub(super) fn written(grads: &[(&'a [f32], f32)], buffer: &'a [f32]) -> Self {
        match grads {
            [(g, w)] if *w == 1.0 => Self::One(g),
            [a, b] => Self::Two(*a, *b),
            _ => Self::Buffer(buffer),
        }
    }

    fn needs_buffer(grads: &[(&'a [f32], f32)]) -> bool {
        matches!(Self::written(grads, &[]), Self::Buffer(_))
    }

    pub(super) fn len(&self) -> usize {
        match self {
            Self::One(g) | Self::Buffer(g) => g.len(),
            Self::Two((g, _), _) => g.len(),
        }
    }

    /// The merged gradient's squared norm: each square in f32, summed in f64 over
    /// [`NORM_LANES`] interleaved partial sums.
    pub(super) fn squared_norm(self) -> f64 {
        match Simd::detect() {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: the CPU has AVX-512F (`Simd::detect`).
            Simd::Avx512 => unsafe { norm_avx512(self) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: the CPU has AVX2 and FMA (`Simd::detect`).
            Simd::Avx2 => unsafe { norm_avx2(self) },
            _ => self.squared_norm_with(),
        }
    }

    /// AdamW on one variable's values `w` with its moments, in place.
    pub(super) fn update(self, w: &mut [f32], m: &mut [f32], v: &mut [f32], k: Constants) {
        match Simd::detect() {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: the CPU has AVX-512F (`Simd::detect`).
            Simd::Avx512 => unsafe { update_avx512(self, w, m, v, k) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: the CPU has AVX2 and FMA (`Simd::detect`).
            Simd::Avx2 => unsafe { update_avx2(self, w, m, v, k) },
            _ => self.update_with(w, m, v, k),
        }
    }

    #[inline(always)]
    fn squared_norm_with(self) -> f64 {
        match self {
            Self::One(g) | Self::Buffer(g) => norm_of_one(g),
            Self::Two(a, b) => norm_of_two(a, b),
        }
    }

    #[inline(always)]
    fn update_with(self, w: &mut [f32], m: &mut [f32], v: &mut [f32], k: Constants) {
        match self {
            Self::One(g) | Self::Buffer(g) => {
                let g = &g[..w.len()];
                adamw(w, m, v, k, |i| g[i])
            }
            Self::Two((g0, w0), (g1, w1)) => {
                let (g0, g1) = (&g0[..w.len()], &g1[..w.len()]);
                adamw(w, m, v, k, |i| g0[i] * w0 + g1[i] * w1)
            }
        }
    }
}

/// `Σ x²` over `g`, in [`NORM_LANES`] partial sums (element `i` in lane `i mod NORM_LANES`).
#[inline(always)]
fn norm_of_one(g: &[f32]) -> f64 {
    let mut acc = [0f64; NORM_LANES];
    let chunks = g.chunks_exact(NORM_LANES);
    let tail = chunks.remainder();
    for c in chunks {
        let c = &c[..NORM_LANES];
        for l in 0..NORM_LANES {
            acc[l] += f64::from(c[l] * c[l]);
        }
    }
    for (a, &x) in acc.iter_mut().zip(tail) {
        *a += f64::from(x * x);
    }
    acc.iter().sum()
}

/// [`norm_of_one`] of `a·wa + b·wb`, merged as it is read.
#[inline(always)]
fn norm_of_two((a, wa): (&[f32], f32), (b, wb): (&[f32], f32)) -> f64 {
    let mut acc = [0f64; NORM_LANES];
    let (ca, cb) = (a.chunks_exact(NORM_LANES), b.chunks_exact(NORM_LANES));
    let tail = ca.remainder().iter().zip(cb.remainder());
    for (ca, cb) in ca.zip(cb) {
        let (ca, cb) = (&ca[..NORM_LANES], &cb[..NORM_LANES]);
        for l in 0..NORM_LANES {
            let x = ca[l] * wa + cb[l] * wb;
            acc[l] += f64::from(x * x);
        }
    }
    for (acc, (&a, &b)) in acc.iter_mut().zip(tail) {
        let x = a * wa + b * wb;
        *acc += f64::from(x * x);
    }
    acc.iter().sum()
}

/// The `(r, c)` transpose of row-major `src (c, r)`, in tiles that stay in cache (a Linear
/// weight's gradient arrives transposed; candle's strided copy walked it element by element).
pub(super) fn transposed(src: &[f32], r: usize, c: usize) -> Vec<f32> {
    const TILE: usize = 32;
    assert_eq!(src.len(), r * c, "transpose of a {c}×{r} matrix");
    let mut out = vec![0f32; r * c];
    for i0 in (0..r).step_by(TILE) {
        for j0 in (0..c).step_by(TILE) {
            for i in i0..(i0 + TILE).min(r) {
                for j in j0..(j0 + TILE).min(c) {
                    out[i * c + j] = src[j * r + i];
                }
            }
        }
    }
    out
}

#[inline(always)]
fn adamw(w: &mut [f32], m: &mut [f32], v: &mut [f32], k: Constants, g: impl Fn(usize) -> f32) {
    let n = w.len();
    let (m, v) = (&mut m[..n], &mut v[..n]);
    for i in 0..n {
        let g = g(i) * k.scale;
        m[i] = m[i] * k.b1 + g * k.c1;
        v[i] = v[i] * k.b2 + g * g * k.c2;
        let step = (m[i] * k.inv_bc1) / ((v[i] * k.inv_bc2).sqrt() + k.eps);
        w[i] = w[i] * k.decay - step * k.lr;
    }
}

/// [`norm_of_one`] / [`norm_of_two`] with the [`NORM_LANES`] partial sums in one register:
/// LLVM keeps them in 2-wide halves, which made the norm pass as slow as the update.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn norm_avx512(g: Merged) -> f64 {
    use std::arch::x86_64::*;
    let (a, b) = match g {
        Merged::One(g) | Merged::Buffer(g) => ((g, 1.0), None),
        Merged::Two(a, b) => (a, Some(b)),
    };
    let n = a.0.len();
    let full = n / NORM_LANES * NORM_LANES;
    let mut acc = _mm512_setzero_pd();
    for base in (0..full).step_by(NORM_LANES) {
        // SAFETY: base + NORM_LANES ≤ full ≤ the length of both slices (one variable's stores).
        let x = unsafe {
            let xa = _mm256_loadu_ps(a.0.as_ptr().add(base));
            match b {
                None => xa,
                Some((b, wb)) => _mm256_add_ps(
                    _mm256_mul_ps(xa, _mm256_set1_ps(a.1)),
                    _mm256_mul_ps(
                        _mm256_loadu_ps(b[..n].as_ptr().add(base)),
                        _mm256_set1_ps(wb),
                    ),
                ),
            }
        };
        acc = _mm512_add_pd(acc, _mm512_cvtps_pd(_mm256_mul_ps(x, x)));
    }
    let mut lanes = [0f64; NORM_LANES];
    // SAFETY: `lanes` holds eight f64.
    unsafe { _mm512_storeu_pd(lanes.as_mut_ptr(), acc) };
    for (lane, i) in lanes.iter_mut().zip(full..n) {
        let x = match b {
            None => a.0[i],
            Some((b, wb)) => a.0[i] * a.1 + b[i] * wb,
        };
        *lane += f64::from(x * x);
    }
    lanes.iter().sum()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn norm_avx2(g: Merged) -> f64 {
    g.squared_norm_with() // the same loops, vectorised 8 wide
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn update_avx512(g: Merged, w: &mut [f32], m: &mut [f32], v: &mut [f32], k: Constants) {
    g.update_with(w, m, v, k) // the same loop, vectorised 16 wide
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn update_avx2(g: Merged, w: &mut [f32], m: &mut [f32], v: &mut [f32], k: Constants) {
    g.update_with(w, m, v, k) // the same loop, vectorised 8 wide
}

#[cfg(test)]
mod tests {
    use super::*;

    const K: Constants = Constants {
        scale: 0.5,
        b1: 0.9,
        b2: 0.999,
        c1: 0.1,
        c2: 0.001,
        inv_bc1: 10.0,
        inv_bc2: 1000.0,
        eps: 1e-8,
        lr: 1e-3,
        decay: 0.9999,
    };

    fn values(n: usize, a: usize, b: usize, d: f32) -> Vec<f32> {
        (0..n)
            .map(|i| ((i * a % b) as f32 - b as f32 / 2.0) / d)
            .collect()
    }

    /// A norm's bits and the weights and moments after one update.
    type Outcome = (u64, Vec<f32>, Vec<f32>, Vec<f32>);

    /// The norm and the update of `merged` as the CPU's widest loops give them, and as the
    /// baseline loops do.
    fn both(merged: Merged, n: usize) -> [Outcome; 2] {
        let run = |wide: bool| {
            let (mut w, mut m, mut v) = (values(n, 7, 13, 5.0), vec![0.1f32; n], vec![0.2; n]);
            let norm = if wide {
                merged.update(&mut w, &mut m, &mut v, K);
                merged.squared_norm()
            } else {
                merged.update_with(&mut w, &mut m, &mut v, K);
                merged.squared_norm_with()
            };
            (norm.to_bits(), w, m, v)
        };
        [run(true), run(false)]
    }

    /// One, two and three stores: every width gives the baseline's bits, the merge on the fly
    /// gives the buffer's bits, and the norm is the merged gradient's.
    #[test]
    fn every_width_and_every_merge_agree() {
        let n = 1_003; // not a multiple of any width
        let (g0, g1, g2) = (
            values(n, 37, 101, 7.0),
            values(n, 53, 89, 3.0),
            values(n, 5, 11, 2.0),
        );
        let mut buffer = Vec::new();
        let two = [(&g0[..], 0.25f32), (&g1[..], 0.75f32)];
        let merged: Vec<f32> = g0
            .iter()
            .zip(&g1)
            .map(|(&a, &b)| a * 0.25 + b * 0.75)
            .collect();
        let [wide, base] = both(Merged::of(&two, &mut buffer), n);
        assert_eq!(wide, base);
        assert_eq!(both(Merged::One(&merged), n), [wide.clone(), wide.clone()]);
        let exact: f64 = merged.iter().map(|&x| f64::from(x * x)).sum();
        assert!((f64::from_bits(wide.0) - exact).abs() < 1e-9 * exact);
        let three = [(&g0[..], 0.5f32), (&g1[..], 0.25f32), (&g2[..], 0.25f32)];
        let [wide, base] = both(Merged::of(&three, &mut buffer), n);
        assert_eq!(wide, base);
        assert!(matches!(
            Merged::of(&[(&g0[..], 1.0)], &mut buffer),
            Merged::One(_)
        ));
    }

    #[test]
    fn transposes_ragged_tiles() {
        let (r, c) = (70, 33); // neither a multiple of the tile
        let src: Vec<f32> = (0..r * c).map(|x| x as f32).collect(); // (c, r)
        let out = transposed(&src, r, c);
        for i in 0..r {
            for j in 0..c {
                assert_eq!(out[i * c + j], src[j * r + i]);
            }
        }
    }
}
