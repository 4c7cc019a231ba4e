//! Forward-only candle ops of the frozen (inference) U-Net: a convolution over pre-packed
//! weights, and GroupNorm fused with Mish.
//!
//! They replace, when planning, what training builds from differentiable primitives: the conv's
//! im2col copy and general matmul (see [`super::packed`]), and GroupNorm → Mish, which as
//! primitives is a dozen element-wise passes, each allocating, with three libm calls per element.
//! Both take channels-last `(B, L, C)` f32 and have no backward (`apply_op1_no_bwd`).

use super::packed::PackedMatrix;
use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, bail};
use std::sync::Arc;

fn contiguous_f32<'a>(op: &str, storage: &'a CpuStorage, layout: &Layout) -> Result<&'a [f32]> {
    let CpuStorage::F32(data) = storage else {
        bail!("{op}: expects an f32 input")
    };
    let Some((start, end)) = layout.contiguous_offsets() else {
        bail!("{op}: expects a contiguous input")
    };
    Ok(&data[start..end])
}

/// `(B, L_pad, C_in)` (already zero-padded) → `(B, (L_pad − k) / stride + 1, C_out)`.
#[derive(Debug, Clone)]
pub struct PackedConv {
    /// The `(k·C_in, C_out)` weight, tap-major, and the bias.
    pub packed: Arc<PackedMatrix>,
    pub kernel: usize,
    pub stride: usize,
}

impl CustomOp1 for PackedConv {
    fn name(&self) -> &'static str {
        "packed-conv1d"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(self.name(), storage, layout)?;
        let (b, l_pad, c) = layout.shape().dims3()?;
        let (rows_k, n) = self.packed.dims();
        if rows_k != self.kernel * c || l_pad < self.kernel {
            bail!(
                "packed-conv1d: input (B, {l_pad}, {c}) does not fit a k={} weight of {rows_k} rows",
                self.kernel
            )
        }
        let l_out = (l_pad - self.kernel) / self.stride + 1;
        // Patch row (b, l) is `kernel` consecutive input rows: contiguous, so im2col is free.
        let rows: Vec<usize> = (0..b)
            .flat_map(|bi| (0..l_out).map(move |l| (bi * l_pad + l * self.stride) * c))
            .collect();
        let mut out = vec![0f32; b * l_out * n];
        self.packed.matmul(x, &rows, &mut out);
        Ok((CpuStorage::F32(out), Shape::from((b, l_out, n))))
    }
}

/// Mish with one `exp`: `tanh(ln(1 + u)) = (u² + 2u) / (u² + 2u + 2)` for `u = eˣ`.
fn mish(x: f32) -> f32 {
    if x > 20.0 {
        return x; // tanh(softplus(x)) = 1 in f32; u² would overflow past x ≈ 44
    }
    let u = x.exp();
    let n = u * (u + 2.0);
    x * n / (n + 2.0)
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
        let cg = c / self.groups;
        let n = (l * cg) as f32;
        let mut out = vec![0f32; x.len()];
        for bi in 0..b {
            let sample = &x[bi * l * c..(bi + 1) * l * c];
            let dst = &mut out[bi * l * c..(bi + 1) * l * c];
            for g in 0..self.groups {
                let group =
                    || (0..l).flat_map(move |li| &sample[li * c + g * cg..li * c + (g + 1) * cg]);
                let mean = group().sum::<f32>() / n;
                let var = group().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
                let rstd = 1.0 / (var + 1e-5).sqrt();
                for li in 0..l {
                    for ch in g * cg..(g + 1) * cg {
                        let y =
                            (sample[li * c + ch] - mean) * rstd * self.weight[ch] + self.bias[ch];
                        dst[li * c + ch] = mish(y);
                    }
                }
            }
        }
        Ok((CpuStorage::F32(out), layout.shape().clone()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
