//! Forward-only candle ops of the frozen (inference) U-Net: a convolution over pre-packed
//! weights, and GroupNorm fused with Mish.
//!
//! They replace, when planning, what training builds from differentiable primitives: the conv's
//! im2col copy and general matmul (see [`super::packed`]), and GroupNorm → Mish, which as
//! primitives is a dozen element-wise passes, each allocating, with three libm calls per element.
//! Both take channels-last `(B, L, C)` f32 and have no backward (`apply_op1_no_bwd`).

use super::packed::PackedMatrix;
use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, bail};
use rayon::prelude::*;
use std::cell::Cell;
use std::sync::Arc;

/// The smallest GroupNorm → Mish input worth spreading over threads.
const PARALLEL_MIN_ELEMENTS: usize = 1 << 16;

fn contiguous_f32<'a>(op: &str, storage: &'a CpuStorage, layout: &Layout) -> Result<&'a [f32]> {
    let CpuStorage::F32(data) = storage else {
        bail!("{op}: expects an f32 input")
    };
    let Some((start, end)) = layout.contiguous_offsets() else {
        bail!("{op}: expects a contiguous input")
    };
    Ok(&data[start..end])
}

thread_local! {
    /// The zero-padded input of this thread's last [`PackedConv`] (taken while in use, so a
    /// convolution run by a nested rayon job on the same thread starts a buffer of its own).
    static PADDED: Cell<Vec<f32>> = const { Cell::new(Vec::new()) };
}

/// `(B, L, C_in)` → `(B, (L + pad − k) / stride + 1, C_out)`, zero-padded by `pad` along L.
#[derive(Debug, Clone)]
pub struct PackedConv {
    /// The `(k·C_in, C_out)` weight, tap-major, and the bias.
    pub packed: Arc<PackedMatrix>,
    pub kernel: usize,
    pub stride: usize,
    /// Zero rows before and after the input.
    pub pad: (usize, usize),
    /// The taps that meet the (unpadded) input; the others read only padding and are skipped.
    pub live: std::ops::Range<usize>,
}

impl CustomOp1 for PackedConv {
    fn name(&self) -> &'static str {
        "packed-conv1d"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(self.name(), storage, layout)?;
        let (b, l, c) = layout.shape().dims3()?;
        let (p0, p1) = self.pad;
        let l_pad = l + p0 + p1;
        let (rows_k, n) = self.packed.dims();
        if rows_k != self.kernel * c || l_pad < self.kernel {
            bail!(
                "packed-conv1d: input (B, {l} + padding {p0} + {p1}, {c}) does not fit a k={} weight of {rows_k} rows",
                self.kernel
            )
        }
        // One copy into a zero-padded buffer (none without padding); the product addresses it.
        // The buffer is this thread's, reused from the last convolution: it is still in cache
        // and needs no allocation, and each element is written once (a fresh `vec![0; ..]` was
        // zeroed by the allocator first: 1% of a batch-1 replan).
        let mut padded = PADDED.take();
        let x = if p0 + p1 == 0 {
            x
        } else {
            padded.clear();
            for sample in x.chunks_exact(l * c) {
                padded.resize(padded.len() + p0 * c, 0.0);
                padded.extend_from_slice(sample);
                padded.resize(padded.len() + p1 * c, 0.0);
            }
            &padded
        };
        let l_out = (l_pad - self.kernel) / self.stride + 1;
        // Patch row (b, l) is `kernel` consecutive input rows: contiguous, so im2col is free.
        let rows: Vec<usize> = (0..b)
            .flat_map(|bi| (0..l_out).map(move |l| (bi * l_pad + l * self.stride) * c))
            .collect();
        let mut out = vec![0f32; b * l_out * n];
        let depth = self.live.start * c..self.live.end * c;
        self.packed.matmul_over(x, &rows, depth, &mut out);
        PADDED.set(padded);
        Ok((CpuStorage::F32(out), Shape::from((b, l_out, n))))
    }
}

/// `eˣ` for `x ≤ 88` without a libm call, so that loops over it vectorise: `2ⁿ · p(r)` with
/// `x = n·ln 2 + r`, `|r| ≤ ln 2 / 2`, and a degree-6 Taylor polynomial (relative error < 3e-7).
#[inline(always)]
pub(crate) fn exp_approx(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    const ROUND: f32 = 12_582_912.0; // 1.5·2²³: adding and subtracting it rounds to an integer
    #[allow(clippy::manual_clamp)] // max/min vectorise; clamp keeps NaN and does not
    let x = x.max(-87.0).min(88.0);
    let shifted = x * LOG2E + ROUND; // 1.5·2²³ + n: n sits in the low mantissa bits
    let n = shifted - ROUND;
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5 + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r / 720.0)))));
    // 2ⁿ from the bits, with integer arithmetic only (a float-to-int cast would not vectorise).
    let k = shifted.to_bits().wrapping_sub(ROUND.to_bits());
    p * f32::from_bits(k.wrapping_add(127) << 23)
}

/// Mish with one `exp`: `tanh(ln(1 + u)) = (u² + 2u) / (u² + 2u + 2)` for `u = eˣ`.
#[inline(always)]
fn mish(x: f32) -> f32 {
    let u = exp_approx(x.min(20.0));
    let n = u * (u + 2.0);
    // Past 20, tanh(softplus(x)) = 1 in f32 (and u² would overflow past x ≈ 44).
    if x > 20.0 { x } else { x * n / (n + 2.0) }
}

/// Sum with eight independent partial sums (vectorisable; order differs from a serial sum).
#[inline(always)]
pub(crate) fn lane_sum(xs: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut acc = [0f32; 8];
    let chunks = xs.chunks_exact(8);
    let tail: f32 = chunks.remainder().iter().map(|&x| f(x)).sum();
    for chunk in chunks {
        for (a, &x) in acc.iter_mut().zip(chunk) {
            *a += f(x);
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// Per group of `groups` of one sample `(L, C)`: (means, variances), two passes. Shared by the
/// planning op here and the training op ([`super::train_ops`]).
#[inline(always)]
pub(crate) fn group_moments(sample: &[f32], c: usize, groups: usize) -> (Vec<f32>, Vec<f32>) {
    let cg = c / groups;
    let n = (sample.len() / c * cg) as f32;
    let mut mean = vec![0f32; groups];
    for row in sample.chunks_exact(c) {
        for (m, part) in mean.iter_mut().zip(row.chunks_exact(cg)) {
            *m += lane_sum(part, |x| x);
        }
    }
    mean.iter_mut().for_each(|m| *m /= n);
    let mut var = vec![0f32; groups];
    for row in sample.chunks_exact(c) {
        for ((v, part), &m) in var.iter_mut().zip(row.chunks_exact(cg)).zip(&mean) {
            *v += lane_sum(part, |x| (x - m) * (x - m));
        }
    }
    var.iter_mut().for_each(|v| *v /= n);
    (mean, var)
}

/// GroupNorm then Mish of one sample `(L, C)` into `dst`.
#[inline(always)]
fn group_norm_mish(op: &GroupNormMish, sample: &[f32], dst: &mut [f32], c: usize) {
    let cg = c / op.groups;
    let (mean, var) = group_moments(sample, c, op.groups);
    // y = x·scale + shift per channel, with the group's statistics folded in.
    // Group by group, so the loop over channels vectorises (a division `ch / cg` per channel
    // did not, and cost more than the normalisation itself at L = 1).
    let mut scale = vec![0f32; c];
    let mut shift = vec![0f32; c];
    let per_group = scale.chunks_exact_mut(cg).zip(shift.chunks_exact_mut(cg));
    let params = op.weight.chunks_exact(cg).zip(op.bias.chunks_exact(cg));
    for (g, ((scale, shift), (weight, bias))) in per_group.zip(params).enumerate() {
        let std = (var[g] + 1e-5).sqrt();
        for (((s, t), &w), &b) in scale.iter_mut().zip(shift.iter_mut()).zip(weight).zip(bias) {
            *s = w / std;
            *t = b - mean[g] * *s;
        }
    }
    for (drow, row) in dst.chunks_exact_mut(c).zip(sample.chunks_exact(c)) {
        for (((d, &x), &a), &b) in drow.iter_mut().zip(row).zip(&scale).zip(&shift) {
            *d = mish(x * a + b);
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn group_norm_mish_avx512(op: &GroupNormMish, sample: &[f32], dst: &mut [f32], c: usize) {
    group_norm_mish(op, sample, dst, c) // the same loops, vectorised 16 wide
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn group_norm_mish_avx2(op: &GroupNormMish, sample: &[f32], dst: &mut [f32], c: usize) {
    group_norm_mish(op, sample, dst, c) // the same loops, vectorised 8 wide
}

/// The widest vector unit this CPU has for the per-sample loops here and in
/// [`super::train_ops`]. Every width runs the same code with the same summation order
/// ([`lane_sum`]'s eight partial sums), so results do not depend on it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Simd {
    Avx512,
    Avx2,
    Baseline,
}

impl Simd {
    pub(crate) fn detect() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                return Self::Avx512;
            }
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                return Self::Avx2;
            }
        }
        Self::Baseline
    }
}

impl GroupNormMish {
    /// The op over contiguous `x (B, L, C)` into `out` of the same size.
    ///
    /// Samples are independent: inside a rayon pool of more than one thread, a large batch
    /// spreads its samples over the threads (the same result, sample by sample).
    pub(crate) fn apply(&self, x: &[f32], out: &mut [f32], l: usize, c: usize) {
        let simd = Simd::detect();
        let one = |(sample, dst): (&[f32], &mut [f32])| match simd {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: the CPU has AVX-512F (`Simd::detect`).
            Simd::Avx512 => unsafe { group_norm_mish_avx512(self, sample, dst, c) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: the CPU has AVX2 and FMA (`Simd::detect`).
            Simd::Avx2 => unsafe { group_norm_mish_avx2(self, sample, dst, c) },
            _ => group_norm_mish(self, sample, dst, c),
        };
        if rayon::current_num_threads() > 1 && x.len() >= PARALLEL_MIN_ELEMENTS {
            x.par_chunks_exact(l * c)
                .zip(out.par_chunks_exact_mut(l * c))
                .for_each(one);
        } else {
            x.chunks_exact(l * c)
                .zip(out.chunks_exact_mut(l * c))
                .for_each(one);
        }
    }
}

/// GroupNorm (affine, ε = 1e-5) then Mish over `(B, L, C)`.
#[derive(Debug, Clone)]
pub struct GroupNormMish {
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
    pub groups: usize,
}

impl CustomOp1 for GroupNormMish {
    fn name(&self) -> &'static str {
        "group-norm-mish"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(self.name(), storage, layout)?;
        let (b, l, c) = layout.shape().dims3()?;
        if c != self.weight.len() || !c.is_multiple_of(self.groups) {
            bail!(
                "group-norm-mish: {c} channels, weight has {}",
                self.weight.len()
            )
        }
        let mut out = vec![0f32; b * l * c];
        self.apply(x, &mut out, l, c);
        Ok((CpuStorage::F32(out), layout.shape().clone()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fused_group_norm_mish_matches_the_primitives() -> candle_core::Result<()> {
        use candle_core::{Device, Module, Tensor};
        let store = crate::policy::params::ParamStore::new(0);
        let norm = crate::policy::conv1d::GroupNorm::new(4, 24, store.var_builder())?;
        let x = (Tensor::randn(0f32, 3f32, (3, 5, 24), &Device::Cpu)? + 1.5)?;
        let want = crate::policy::layers::mish(&norm.forward(&x)?)?;
        let op = GroupNormMish {
            weight: vec![1.0; 24],
            bias: vec![0.0; 24],
            groups: 4,
        };
        let got = x.apply_op1_no_bwd(&op)?;
        let err = (got - want)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(err < 1e-5, "{err}");
        Ok(())
    }

    #[test]
    fn one_exp_mish_matches_the_definition() {
        for x in [-100f32, -20., -3., -0.5, 0., 0.5, 3., 19.9, 20.1, 50., 1e4] {
            let softplus = x.max(0.0) + (-x.abs()).exp().ln_1p();
            let want = x * softplus.tanh();
            assert!(
                (mish(x) - want).abs() <= 1e-5 * want.abs().max(1.0),
                "{x}: {} vs {want}",
                mish(x)
            );
        }
    }
}
