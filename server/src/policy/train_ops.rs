//! Differentiable fused ops for training: GroupNorm → Mish, LayerNorm, a row-broadcast add, and
//! the convolution's im2col.
//!
//! Built from candle primitives, GroupNorm → Mish is about fifteen element-wise passes forward
//! and as many backward, each allocating, and its broadcasts reduce their gradients with candle's
//! generic strided sum (two integer divisions per element): profiled on a training step of the
//! default config, those sums alone were 16% of the step. These ops do the same arithmetic in one
//! pass forward and two backward, over channels-last `(B, L, C)` f32.
//! `tests` hold them to the primitive path (values and gradients) and to finite differences.

use super::inference_ops::{GroupNormMish, Simd, exp_approx, group_moments};
use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor, bail};

/// GroupNorm's ε (PyTorch's default, as in the primitive [`super::conv1d::GroupNorm`]).
const EPS: f32 = 1e-5;

/// A contiguous f32 tensor's data, copied out (for small operands: weights and biases).
fn f32s(t: &Tensor) -> Result<Vec<f32>> {
    t.contiguous()?.flatten_all()?.to_vec1::<f32>()
}

/// `f` on a tensor's f32 data, borrowed where it lies when the tensor is contiguous (a copy
/// otherwise): a backward reads its input and its gradient once, so copying them out first
/// was a pass of its own.
fn with_f32s<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> Result<R>) -> Result<R> {
    let t = t.contiguous()?; // the same storage when it already is
    let (storage, layout) = t.storage_and_layout();
    let candle_core::Storage::Cpu(cpu) = &*storage else {
        bail!("training ops run on the CPU")
    };
    f(contiguous("a backward", cpu, layout)?)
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

/// `mish'(z)` with one `exp`: `tanh(softplus(z)) = n / (n + 2)` for `n = u(u + 2)`, `u = eᶻ`;
/// past 20, `tanh(softplus(z)) = 1` in f32. Branch-free, so loops over it vectorise.
#[inline(always)]
fn mish_slope(z: f32) -> f32 {
    let u = exp_approx(z.min(20.0));
    let n = u * (u + 2.0);
    let d = n + 2.0;
    let slope = n / d + 4.0 * z * u * (u + 1.0) / (d * d);
    if z > 20.0 { 1.0 } else { slope }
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
        // The planning op's loops: the same arithmetic, vectorised.
        let op = GroupNormMish {
            weight: w.to_vec(),
            bias: bias.to_vec(),
            groups: self.groups,
        };
        let mut out = vec![0f32; b * l * c];
        op.apply(x, &mut out, l, c);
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
        let (wv, bv) = (f32s(w)?, f32s(bias)?);
        let (mut dx, mut dw, mut db) = (vec![0f32; b * l * c], vec![0f32; c], vec![0f32; c]);
        let mut scratch = GroupNormMishGrad {
            weight: &wv,
            bias: &bv,
            groups: self.groups,
            dw: &mut dw,
            db: &mut db,
            xn: vec![0f32; l * c],
            dxn: vec![0f32; l * c],
        };
        with_f32s(x, |xv| {
            with_f32s(grad, |dy| {
                let simd = Simd::detect();
                for ((sample, g), d) in xv
                    .chunks_exact(l * c)
                    .zip(dy.chunks_exact(l * c))
                    .zip(dx.chunks_exact_mut(l * c))
                {
                    match simd {
                        #[cfg(target_arch = "x86_64")]
                        // SAFETY: the CPU has AVX-512F (`Simd::detect`).
                        Simd::Avx512 => unsafe { scratch.sample_avx512(sample, g, d) },
                        #[cfg(target_arch = "x86_64")]
                        // SAFETY: the CPU has AVX2 and FMA (`Simd::detect`).
                        Simd::Avx2 => unsafe { scratch.sample_avx2(sample, g, d) },
                        _ => scratch.sample(sample, g, d),
                    }
                }
                Ok(())
            })
        })?;
        let dev = x.device();
        Ok((
            Some(Tensor::from_vec(dx, (b, l, c), dev)?),
            Some(Tensor::from_vec(dw, c, dev)?),
            Some(Tensor::from_vec(db, c, dev)?),
        ))
    }
}

/// GroupNorm → Mish backward, one sample `(L, C)` at a time: accumulates the weight and bias
/// gradients, writes dx = rstd · (dx̂ − mean(dx̂) − x̂ · mean(dx̂ · x̂)) per group, dx̂ = dz · w.
struct GroupNormMishGrad<'a> {
    weight: &'a [f32],
    bias: &'a [f32],
    groups: usize,
    dw: &'a mut [f32],
    db: &'a mut [f32],
    /// Scratch of one sample: x̂ and dx̂.
    xn: Vec<f32>,
    dxn: Vec<f32>,
}

/// The per-channel sums one row of a sample adds to.
struct RowSums<'a> {
    dw: &'a mut [f32],
    db: &'a mut [f32],
    s1: &'a mut [f32],
    s2: &'a mut [f32],
}

/// One row `(C)` of the backward: x̂ and dx̂ into `nr`, `dr`, and the row's share of the sums.
/// Every slice is its own argument so the compiler knows they do not overlap (slices reached
/// through a struct's fields it cannot tell apart, and it left this loop scalar).
#[inline(always)]
fn grad_row(
    xr: &[f32],
    gr: &[f32],
    nr: &mut [f32],
    dr: &mut [f32],
    (w, b): (&[f32], &[f32]),
    (rstd, shift): (&[f32], &[f32]),
    sums: RowSums,
) {
    let c = xr.len();
    let RowSums { dw, db, s1, s2 } = sums;
    let (gr, nr, dr, w, b, rstd, shift) = (
        &gr[..c],
        &mut nr[..c],
        &mut dr[..c],
        &w[..c],
        &b[..c],
        &rstd[..c],
        &shift[..c],
    );
    let (dw, db, s1, s2) = (&mut dw[..c], &mut db[..c], &mut s1[..c], &mut s2[..c]);
    for ch in 0..c {
        let n = xr[ch] * rstd[ch] + shift[ch];
        let dz = gr[ch] * mish_slope(n * w[ch] + b[ch]);
        dw[ch] += dz * n;
        db[ch] += dz;
        let d = dz * w[ch];
        s1[ch] += d;
        s2[ch] += d * n;
        nr[ch] = n;
        dr[ch] = d;
    }
}

impl GroupNormMishGrad<'_> {
    #[inline(always)]
    fn sample(&mut self, x: &[f32], dy: &[f32], dx: &mut [f32]) {
        let c = self.weight.len();
        let cg = c / self.groups;
        let stats = group_stats(x, c, self.groups);
        // x̂ = x · rstd + shift per channel, the group's statistics folded in
        let rstd: Vec<f32> = (0..c).map(|ch| stats[ch / cg].1).collect();
        let shift: Vec<f32> = (0..c).map(|ch| -stats[ch / cg].0 * rstd[ch]).collect();
        // per-channel sums of dx̂ and dx̂ · x̂, reduced to groups after the pass
        let (mut s1, mut s2) = (vec![0f32; c], vec![0f32; c]);
        // Every slice re-cut to length c, so the loop below has no bounds checks and vectorises.
        let (w, b) = (&self.weight[..c], &self.bias[..c]);
        let (dw, db) = (&mut self.dw[..c], &mut self.db[..c]);
        let (s1, s2, rstd_c, shift_c) = (&mut s1[..c], &mut s2[..c], &rstd[..c], &shift[..c]);
        let rows = x.chunks_exact(c).zip(dy.chunks_exact(c));
        for ((xr, gr), (nr, dr)) in rows.zip(
            self.xn
                .chunks_exact_mut(c)
                .zip(self.dxn.chunks_exact_mut(c)),
        ) {
            let sums = RowSums { dw, db, s1, s2 };
            grad_row(
                &xr[..c],
                &gr[..c],
                &mut nr[..c],
                &mut dr[..c],
                (w, b),
                (rstd_c, shift_c),
                sums,
            );
        }
        let count = (x.len() / c * cg) as f32;
        // Each group's mean once, then spread over its channels (summing a group per channel
        // cost cg times the work: at 256 channels over two positions, 16 times the main loop).
        let per_channel = |s: &[f32]| -> Vec<f32> {
            let means: Vec<f32> = s
                .chunks_exact(cg)
                .map(|g| g.iter().sum::<f32>() / count)
                .collect();
            (0..c).map(|ch| means[ch / cg]).collect()
        };
        let (m1, m2) = (per_channel(s1), per_channel(s2));
        let (m1, m2) = (&m1[..c], &m2[..c]);
        for (d, (nr, dr)) in dx
            .chunks_exact_mut(c)
            .zip(self.xn.chunks_exact(c).zip(self.dxn.chunks_exact(c)))
        {
            let (d, nr, dr) = (&mut d[..c], &nr[..c], &dr[..c]);
            for ch in 0..c {
                d[ch] = rstd_c[ch] * (dr[ch] - m1[ch] - nr[ch] * m2[ch]);
            }
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    fn sample_avx512(&mut self, x: &[f32], dy: &[f32], dx: &mut [f32]) {
        self.sample(x, dy, dx) // the same loops, vectorised 16 wide
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn sample_avx2(&mut self, x: &[f32], dy: &[f32], dx: &mut [f32]) {
        self.sample(x, dy, dx) // the same loops, vectorised 8 wide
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
        let mut dv = vec![0f32; b * c];
        with_f32s(grad, |dy| {
            for (sample, drow) in dy.chunks_exact(l * c).zip(dv.chunks_exact_mut(c)) {
                for row in sample.chunks_exact(c) {
                    drow.iter_mut().zip(row).for_each(|(d, &g)| *d += g);
                }
            }
            Ok(())
        })?;
        Ok((
            Some(grad.clone()),
            Some(Tensor::from_vec(dv, (b, c), x.device())?),
        ))
    }
}

mod im2col;
mod layer_norm;

pub use im2col::Im2colOp;
pub use layer_norm::LayerNormOp;

#[cfg(test)]
mod tests;
