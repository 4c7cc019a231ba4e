//! The training convolution's patches as one differentiable op.

use super::{contiguous, with_f32s};
use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor, bail};

/// A convolution's patches: zero-padded `x (B, L, C)` → `(B, L_out, k·C)`, tap-major (row `t`
/// holds padded positions `t·stride … t·stride + k − 1`), `L_out = (L + pad.0 + pad.1 − k) /
/// stride + 1`. One copy
/// forward and one accumulation backward, where padding, `k` shifted views and their
/// concatenation were each a strided copy forward and again backward.
#[derive(Debug, Clone, Copy)]
pub struct Im2colOp {
    pub k: usize,
    pub pad: (usize, usize),
    /// Input positions between consecutive output rows (2: a down-sampling convolution computes
    /// only the outputs it keeps).
    pub stride: usize,
}

impl Im2colOp {
    fn dims(&self, x: &Shape) -> Result<(usize, usize, usize, usize)> {
        let (b, l, c) = x.dims3()?;
        let padded = l + self.pad.0 + self.pad.1;
        if self.k == 0 || self.stride == 0 || padded < self.k {
            bail!(
                "im2col: kernel {} at stride {} over {padded} padded positions",
                self.k,
                self.stride
            )
        }
        Ok((b, l, c, (padded - self.k) / self.stride + 1))
    }

    /// For output row `t` and tap `j`, the input position it reads, if not padding.
    fn source(&self, t: usize, j: usize, l: usize) -> Option<usize> {
        (t * self.stride + j)
            .checked_sub(self.pad.0)
            .filter(|&i| i < l)
    }
}

impl CustomOp1 for Im2colOp {
    fn name(&self) -> &'static str {
        "im2col"
    }

    fn cpu_fwd(&self, xs: &CpuStorage, xl: &Layout) -> Result<(CpuStorage, Shape)> {
        let (b, l, c, l_out) = self.dims(xl.shape())?;
        let x = contiguous(self.name(), xs, xl)?;
        let k = self.k;
        // Written in order, tap by tap (a copy or zeros), so the output is never zero-filled first.
        let mut out = Vec::with_capacity(b * l_out * k * c);
        for sample in x.chunks_exact(l * c) {
            for t in 0..l_out {
                for j in 0..k {
                    match self.source(t, j, l) {
                        Some(i) => out.extend_from_slice(&sample[i * c..(i + 1) * c]),
                        None => out.resize(out.len() + c, 0.0),
                    }
                }
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((b, l_out, k * c))))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let (b, l, c, l_out) = self.dims(x.shape())?;
        let k = self.k;
        let mut dx = vec![0f32; b * l * c];
        with_f32s(grad, |dy| {
            for (sample, src) in dx
                .chunks_exact_mut(l * c)
                .zip(dy.chunks_exact(l_out * k * c))
            {
                for (t, row) in src.chunks_exact(k * c).enumerate() {
                    for (j, tap) in row.chunks_exact(c).enumerate() {
                        if let Some(i) = self.source(t, j, l) {
                            let d = &mut sample[i * c..(i + 1) * c];
                            d.iter_mut().zip(tap).for_each(|(d, &g)| *d += g);
                        }
                    }
                }
            }
            Ok(())
        })?;
        Ok(Some(Tensor::from_vec(dx, (b, l, c), x.device())?))
    }
}
