//! LayerNorm as one differentiable op (the skill predictor's and the language MLP's norms).

use super::{contiguous, f32s, with_f32s};
use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor, bail};

/// LayerNorm over the last dimension of a contiguous `(…, C)`: `x̂ · weight + bias`, with
/// `x̂ = (x − mean) / √(var + ε)` per row; weight and bias `(C)`. Built from primitives it is nine
/// passes forward, and its weight and bias gradients two strided sums over every row.
#[derive(Debug, Clone, Copy)]
pub struct LayerNormOp {
    pub eps: f32,
}

/// Per row of `c` values: (mean, 1/√(var + ε)).
fn row_stats(row: &[f32], eps: f32) -> (f32, f32) {
    let n = row.len() as f32;
    let mean = row.iter().sum::<f32>() / n;
    let var = row.iter().map(|&v| (v - mean) * (v - mean)).sum::<f32>() / n;
    (mean, 1.0 / (var + eps).sqrt())
}

fn channels(op: &str, x: &Shape, w: &Shape) -> Result<usize> {
    let c = *x.dims().last().unwrap_or(&0);
    if c == 0 || w.dims() != [c] {
        bail!("{op}: input {x:?}, weight {w:?}")
    }
    Ok(c)
}

impl CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "layer-norm-train"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
        bs: &CpuStorage,
        bl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let c = channels(self.name(), xl.shape(), wl.shape())?;
        let (x, w, bias) = (
            contiguous(self.name(), xs, xl)?,
            contiguous(self.name(), ws, wl)?,
            contiguous(self.name(), bs, bl)?,
        );
        let mut out = vec![0f32; x.len()];
        for (row, dst) in x.chunks_exact(c).zip(out.chunks_exact_mut(c)) {
            let (mean, rstd) = row_stats(row, self.eps);
            for (i, d) in dst.iter_mut().enumerate() {
                *d = (row[i] - mean) * rstd * w[i] + bias[i];
            }
        }
        Ok((CpuStorage::F32(out), xl.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _bias: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let c = channels(self.name(), x.shape(), w.shape())?;
        let wv = f32s(w)?;
        let n = x.elem_count();
        let (mut dx, mut dw, mut db) = (vec![0f32; n], vec![0f32; c], vec![0f32; c]);
        with_f32s(x, |xv| {
            with_f32s(grad, |dy| {
                // Per row: dx = rstd · (dx̂ − mean(dx̂) − x̂ · mean(dx̂ · x̂)), dx̂ = dy · weight.
                let mut xn = vec![0f32; c];
                for ((row, g), d) in xv
                    .chunks_exact(c)
                    .zip(dy.chunks_exact(c))
                    .zip(dx.chunks_exact_mut(c))
                {
                    let (mean, rstd) = row_stats(row, self.eps);
                    let (mut sum1, mut sum2) = (0f32, 0f32);
                    for i in 0..c {
                        xn[i] = (row[i] - mean) * rstd;
                        dw[i] += g[i] * xn[i];
                        db[i] += g[i];
                        let dxn = g[i] * wv[i];
                        sum1 += dxn;
                        sum2 += dxn * xn[i];
                    }
                    let (m1, m2) = (sum1 / c as f32, sum2 / c as f32);
                    for i in 0..c {
                        d[i] = rstd * (g[i] * wv[i] - m1 - xn[i] * m2);
                    }
                }
                Ok(())
            })
        })?;
        let dev = x.device();
        Ok((
            Some(Tensor::from_vec(dx, x.shape(), dev)?),
            Some(Tensor::from_vec(dw, c, dev)?),
            Some(Tensor::from_vec(db, c, dev)?),
        ))
    }
}
