//! A frozen linear projection of image features onto their top principal components.
//!
//! Why: pretrained features are wide (1,792 at 64×64) and the planner diffuses the latent, so its
//! size sets the U-Net's width and the inverse dynamics' input. A projection learned with the
//! planner could shrink the latent space to make diffusion easy (the collapse the state models
//! avoid by diffusing the state itself), so it is fitted once, before training, by PCA on the
//! training frames' features, and frozen: `z = (f − mean) · W`, `W` of shape `(F, D)`.

use candle_core::{Device, Result, Tensor};
use candle_nn::VarBuilder;

/// `z = (f − mean) · weight`.
#[derive(Debug, Clone)]
pub struct Projection {
    mean: Tensor,
    weight: Tensor,
}

impl Projection {
    /// `mean` `(F)` and `weight` `(F, D)` from `vb` (fitted by [`fit_pca`] before training).
    pub fn new(features: usize, latent_dim: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            mean: vb.get(features, "mean")?,
            weight: vb.get((features, latent_dim), "weight")?,
        })
    }

    /// `(B, F)` → `(B, D)`.
    pub fn forward(&self, features: &Tensor) -> Result<Tensor> {
        features.broadcast_sub(&self.mean)?.matmul(&self.weight)
    }
}

/// Mean `(F)`, the top-`d` principal directions `(F, d)` (unit columns, by decreasing variance)
/// of `rows` (`n × f`, row-major), by orthogonal iteration on the covariance, and the share of
/// the total variance they keep.
pub fn fit_pca(rows: &[f32], f: usize, d: usize, seed: u64) -> Result<(Tensor, Tensor, f64)> {
    let n = rows.len() / f;
    if n < 2 || d > f {
        candle_core::bail!("PCA needs ≥ 2 rows and d ≤ {f} (have {n} rows, d = {d})");
    }
    let dev = Device::Cpu;
    let x = Tensor::from_slice(rows, (n, f), &dev)?;
    let mean = x.mean(0)?;
    let xc = x.broadcast_sub(&mean)?;
    let cov = (xc.t()?.matmul(&xc)? / (n as f64 - 1.0))?;
    // Orthogonal iteration: Q ← orth(C·Q) converges to the leading eigenvectors in order.
    let mut rng = crate::policy::rng::Rng::new(seed);
    let q0: Vec<f32> = (0..f * d).map(|_| rng.normal() as f32).collect();
    let mut q = orthonormal_columns(Tensor::from_vec(q0, (f, d), &dev)?)?;
    for _ in 0..150 {
        q = orthonormal_columns(cov.matmul(&q)?)?;
    }
    let kept = q.t()?.matmul(&cov)?.matmul(&q)?;
    let kept = (0..d)
        .map(|i| kept.get(i)?.get(i)?.to_scalar::<f32>())
        .sum::<Result<f32>>()? as f64;
    let total = (0..f)
        .map(|i| cov.get(i)?.get(i)?.to_scalar::<f32>())
        .sum::<Result<f32>>()? as f64;
    Ok((mean, q, kept / total.max(1e-30)))
}

/// Modified Gram–Schmidt on the columns of `(f, d)`.
fn orthonormal_columns(m: Tensor) -> Result<Tensor> {
    let (f, d) = m.dims2()?;
    let mut cols: Vec<Vec<f64>> = (0..d)
        .map(|j| -> Result<Vec<f64>> {
            Ok(m.narrow(1, j, 1)?
                .flatten_all()?
                .to_vec1::<f32>()?
                .into_iter()
                .map(f64::from)
                .collect())
        })
        .collect::<Result<_>>()?;
    for j in 0..d {
        for i in 0..j {
            let dot: f64 = cols[i].iter().zip(&cols[j]).map(|(a, b)| a * b).sum();
            let (done, rest) = cols.split_at_mut(j);
            rest[0]
                .iter_mut()
                .zip(&done[i])
                .for_each(|(b, a)| *b -= dot * a);
        }
        let norm = cols[j].iter().map(|v| v * v).sum::<f64>().sqrt().max(1e-30);
        cols[j].iter_mut().for_each(|v| *v /= norm);
    }
    let data: Vec<f32> = (0..f)
        .flat_map(|r| cols.iter().map(move |c| c[r] as f32))
        .collect();
    Tensor::from_vec(data, (f, d), &Device::Cpu)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pca_finds_the_high_variance_axes() -> Result<()> {
        // 3-d points with variances 9, 4, 0.01 along axes permuted as (y, z, x).
        let mut rng = crate::policy::rng::Rng::new(1);
        let rows: Vec<f32> = (0..2000)
            .flat_map(|_| {
                let (a, b, c) = (rng.normal() * 0.1, rng.normal() * 3.0, rng.normal() * 2.0);
                [a as f32, b as f32, c as f32]
            })
            .collect();
        let (_, w, kept) = fit_pca(&rows, 3, 2, 0)?;
        assert!(
            kept > 0.99,
            "two of three axes keep ~99.9% of the variance: {kept}"
        );
        let w = w.to_vec2::<f32>()?;
        assert!(w[1][0].abs() > 0.99, "first component is y: {w:?}");
        assert!(w[2][1].abs() > 0.99, "second component is z: {w:?}");
        Ok(())
    }
}
