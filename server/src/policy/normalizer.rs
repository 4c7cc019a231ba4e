//! Per-dimension limits normalisation to [−1, 1], with its statistics stored in the checkpoint.
//!
//! Latents and actions are normalised with the dataset's min and max, so the sampler's x̂₀
//! clamp to [−1, 1] matches the data (the public code clamps un-normalised LayerNorm outputs,
//! most of which lie outside [−1, 1]). A constant dimension maps to 0.

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

/// Min/max statistics for one kind of vector, as tensors `(D,)` under `min` and `max`.
#[derive(Debug, Clone)]
pub struct LimitsNormalizer {
    min: Tensor,
    max: Tensor,
    lo: Vec<f32>,
    hi: Vec<f32>,
}

impl LimitsNormalizer {
    /// Loads the statistics of a `dim`-vector (created as −1/1, the identity, if absent: the
    /// trainer inserts the dataset's statistics into the store before building the model).
    pub fn new(dim: usize, vb: VarBuilder) -> Result<Self> {
        let min = vb.get_with_hints(dim, "min", candle_nn::Init::Const(-1.0))?;
        let max = vb.get_with_hints(dim, "max", candle_nn::Init::Const(1.0))?;
        let (lo, hi) = (min.to_vec1()?, max.to_vec1()?);
        Ok(Self { min, max, lo, hi })
    }

    /// Statistics from rows of data, widening constant dimensions to ±1 around their value.
    pub fn stats(
        rows: impl Iterator<Item = impl AsRef<[f32]>>,
        dim: usize,
    ) -> (Vec<f32>, Vec<f32>) {
        let mut lo = vec![f32::INFINITY; dim];
        let mut hi = vec![f32::NEG_INFINITY; dim];
        for r in rows {
            for (i, v) in r.as_ref().iter().enumerate() {
                lo[i] = lo[i].min(*v);
                hi[i] = hi[i].max(*v);
            }
        }
        for i in 0..dim {
            if !lo[i].is_finite() || !hi[i].is_finite() {
                (lo[i], hi[i]) = (-1.0, 1.0);
            } else if hi[i] - lo[i] < 1e-6 {
                (lo[i], hi[i]) = (lo[i] - 1.0, hi[i] + 1.0);
            }
        }
        (lo, hi)
    }

    /// Normalises row-major rows of `lo.len()` values with statistics from [`Self::stats`]
    /// (before a normaliser exists, e.g. while preparing training data).
    pub fn normalize_rows(x: &[f32], lo: &[f32], hi: &[f32]) -> Vec<f32> {
        x.chunks(lo.len())
            .flat_map(|r| {
                r.iter()
                    .zip(lo.iter().zip(hi))
                    .map(|(v, (l, h))| 2.0 * (v - l) / (h - l) - 1.0)
            })
            .collect()
    }

    /// Normalises `(…, D)`.
    pub fn normalize(&self, xs: &Tensor) -> Result<Tensor> {
        let range = (&self.max - &self.min)?;
        (xs.broadcast_sub(&self.min)?.broadcast_div(&range)? * 2.0)? - 1.0
    }

    /// Inverse of [`Self::normalize`].
    pub fn unnormalize(&self, xs: &Tensor) -> Result<Tensor> {
        let range = (&self.max - &self.min)?;
        ((xs + 1.0)? * 0.5)?
            .broadcast_mul(&range)?
            .broadcast_add(&self.min)
    }

    /// Normalises one vector without tensors (hot path of the planner).
    pub fn normalize_vec(&self, x: &[f32]) -> Vec<f32> {
        x.iter()
            .zip(self.lo.iter().zip(&self.hi))
            .map(|(v, (l, h))| 2.0 * (v - l) / (h - l) - 1.0)
            .collect()
    }

    /// Inverse of [`Self::normalize_vec`].
    pub fn unnormalize_vec(&self, x: &[f32]) -> Vec<f32> {
        x.iter()
            .zip(self.lo.iter().zip(&self.hi))
            .map(|(v, (l, h))| (v + 1.0) * 0.5 * (h - l) + l)
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_constant_dims() -> Result<()> {
        let rows = [[0f32, 5.0, 2.0], [10.0, 5.0, 4.0]];
        let (lo, hi) = LimitsNormalizer::stats(rows.iter(), 3);
        assert_eq!(
            (lo.clone(), hi.clone()),
            (vec![0.0, 4.0, 2.0], vec![10.0, 6.0, 4.0])
        );
        let store = crate::policy::params::ParamStore::new(0);
        store.insert(
            "min",
            &Tensor::new(lo.as_slice(), &candle_core::Device::Cpu)?,
        )?;
        store.insert(
            "max",
            &Tensor::new(hi.as_slice(), &candle_core::Device::Cpu)?,
        )?;
        let n = LimitsNormalizer::new(3, store.var_builder())?;
        assert_eq!(n.normalize_vec(&[5.0, 5.0, 4.0]), vec![0.0, 0.0, 1.0]);
        let t = Tensor::new(&[[0f32, 5.0, 3.0]], &candle_core::Device::Cpu)?;
        let back = n.unnormalize(&n.normalize(&t)?)?.to_vec2::<f32>()?;
        assert!((back[0][2] - 3.0).abs() < 1e-6);
        Ok(())
    }
}
