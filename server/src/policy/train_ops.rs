//! Differentiable fused ops for training: GroupNorm → Mish, and a row-broadcast add.
//!
//! Built from candle primitives, GroupNorm → Mish is about fifteen element-wise passes forward
//! and as many backward, each allocating, and its broadcasts reduce their gradients with candle's
//! generic strided sum (two integer divisions per element): profiled on a training step of the
//! default config, those sums alone were 16% of the step. These ops do the same arithmetic in one
//! pass forward and two backward, over channels-last `(B, L, C)` f32.
//! `tests` hold them to the primitive path (values and gradients) and to finite differences.

use super::inference_ops::group_moments;
use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor, bail};

/// GroupNorm's ε (PyTorch's default, as in the primitive [`super::conv1d::GroupNorm`]).
const EPS: f32 = 1e-5;

/// A contiguous f32 tensor's data, copied out.
fn f32s(t: &Tensor) -> Result<Vec<f32>> {
    t.contiguous()?.flatten_all()?.to_vec1::<f32>()
}

fn contiguous<'a>(op: &str, storage: &'a CpuStorage, layout: &Layout) -> Result<&'a [f32]> {
    let CpuStorage::F32(data) = storage else {
        bail!("{op}: expects f32")
    };
    let Some((start, end)) = layout.contiguous_offsets() else {
        bail!("{op}: expects a contiguous input")
    };
    Ok(&data[start..end])
}

/// `(mish(z), mish'(z))` with one `exp`: `tanh(softplus(z)) = n / (n + 2)` for `n = u(u + 2)`,
/// `u = eᶻ`; past 20, `tanh(softplus(z)) = 1` in f32.
#[inline(always)]
fn mish_and_slope(z: f32) -> (f32, f32) {
    if z > 20.0 {
        return (z, 1.0);
    }
    let u = z.exp();
    let n = u * (u + 2.0);
    let d = n + 2.0;
    let t = n / d;
    (z * t, t + 4.0 * z * u * (u + 1.0) / (d * d))
}

/// Per group of one sample `(L, C)`: (mean, 1/√(var + ε)).
fn group_stats(sample: &[f32], c: usize, groups: usize) -> Vec<(f32, f32)> {
    let (mean, var) = group_moments(sample, c, groups);
    mean.into_iter()
        .zip(var)
        .map(|(m, v)| (m, 1.0 / (v + EPS).sqrt()))
        .collect()
}

/// `mish(GroupNorm(x) · weight + bias)` over `(B, L, C)`; weight and bias `(C)`.
#[derive(Debug, Clone, Copy)]
pub struct GroupNormMishOp {
    pub groups: usize,
}

impl GroupNormMishOp {
    fn dims(&self, x: &Layout, w: &Layout) -> Result<(usize, usize, usize)> {
        let (b, l, c) = x.shape().dims3()?;
        if w.shape().dims() != [c] || !c.is_multiple_of(self.groups) {
            bail!(
                "group-norm-mish: {c} channels, {} groups, weight {:?}",
                self.groups,
                w.shape()
            )
        }
        Ok((b, l, c))
    }
}

impl CustomOp3 for GroupNormMishOp {
    fn name(&self) -> &'static str {
        "group-norm-mish-train"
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
        let (b, l, c) = self.dims(xl, wl)?;
        let (x, w, bias) = (
            contiguous(self.name(), xs, xl)?,
            contiguous(self.name(), ws, wl)?,
            contiguous(self.name(), bs, bl)?,
        );
        let cg = c / self.groups;
        let mut out = vec![0f32; b * l * c];
        for (sample, dst) in x.chunks_exact(l * c).zip(out.chunks_exact_mut(l * c)) {
            let stats = group_stats(sample, c, self.groups);
            for (drow, row) in dst.chunks_exact_mut(c).zip(sample.chunks_exact(c)) {
                for ch in 0..c {
                    let (mean, rstd) = stats[ch / cg];
                    drow[ch] = mish_and_slope((row[ch] - mean) * rstd * w[ch] + bias[ch]).0;
                }
            }
        }
        Ok((CpuStorage::F32(out), xl.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        bias: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (b, l, c) = x.dims3()?;
        let (xv, wv, bv, dy) = (f32s(x)?, f32s(w)?, f32s(bias)?, f32s(grad)?);
        let (groups, cg) = (self.groups, c / self.groups);
        let n = (l * cg) as f32;
        let (mut dx, mut dw, mut db) = (vec![0f32; b * l * c], vec![0f32; c], vec![0f32; c]);
        // Per sample: xn and dxn = dz·w, then dx = rstd·(dxn − mean(dxn) − xn·mean(dxn·xn)).
        let mut xn = vec![0f32; l * c];
        let mut dxn = vec![0f32; l * c];
        for s in 0..b {
            let range = s * l * c..(s + 1) * l * c;
            let stats = group_stats(&xv[range.clone()], c, groups);
            let (mut sum1, mut sum2) = (vec![0f32; groups], vec![0f32; groups]);
            for (i, (&xi, &gi)) in xv[range.clone()].iter().zip(&dy[range.clone()]).enumerate() {
                let ch = i % c;
                let g = ch / cg;
                let (mean, rstd) = stats[g];
                xn[i] = (xi - mean) * rstd;
                let dz = gi * mish_and_slope(xn[i] * wv[ch] + bv[ch]).1;
                dw[ch] += dz * xn[i];
                db[ch] += dz;
                dxn[i] = dz * wv[ch];
                sum1[g] += dxn[i];
                sum2[g] += dxn[i] * xn[i];
            }
            for (i, d) in dx[range].iter_mut().enumerate() {
                let g = (i % c) / cg;
                *d = stats[g].1 * (dxn[i] - sum1[g] / n - xn[i] * sum2[g] / n);
            }
        }
        let dev = x.device();
        Ok((
            Some(Tensor::from_vec(dx, (b, l, c), dev)?),
            Some(Tensor::from_vec(dw, c, dev)?),
            Some(Tensor::from_vec(db, c, dev)?),
        ))
    }
}

/// `x (B, L, C) + v (B, C)`, `v` broadcast over L; the gradient of `v` is `dy` summed over L.
#[derive(Debug, Clone, Copy)]
pub struct AddOverRowsOp;

impl CustomOp2 for AddOverRowsOp {
    fn name(&self) -> &'static str {
        "add-over-rows"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        vs: &CpuStorage,
        vl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (b, l, c) = xl.shape().dims3()?;
        if vl.shape().dims() != [b, c] {
            bail!(
                "add-over-rows: x {:?}, v {:?} (want ({b}, {c}))",
                xl.shape(),
                vl.shape()
            )
        }
        let (x, v) = (
            contiguous(self.name(), xs, xl)?,
            contiguous(self.name(), vs, vl)?,
        );
        let mut out = x.to_vec();
        for (sample, vrow) in out.chunks_exact_mut(l * c).zip(v.chunks_exact(c)) {
            for row in sample.chunks_exact_mut(c) {
                row.iter_mut().zip(vrow).for_each(|(o, &a)| *o += a);
            }
        }
        Ok((CpuStorage::F32(out), xl.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        _v: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (b, l, c) = x.dims3()?;
        let dy = f32s(grad)?;
        let mut dv = vec![0f32; b * c];
        for (sample, drow) in dy.chunks_exact(l * c).zip(dv.chunks_exact_mut(c)) {
            for row in sample.chunks_exact(c) {
                drow.iter_mut().zip(row).for_each(|(d, &g)| *d += g);
            }
        }
        Ok((
            Some(grad.clone()),
            Some(Tensor::from_vec(dv, (b, c), x.device())?),
        ))
    }
}

#[cfg(test)]
mod tests;
