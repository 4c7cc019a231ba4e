//! Per-dimension limits normalisation to [−1, 1], with its statistics stored in the checkpoint.
//!
//! Latents and actions are normalised with the dataset's min and max, so the sampler's x̂₀
//! clamp to [−1, 1] matches the data (the public code clamps un-normalised LayerNorm outputs,
//! most of which lie outside [−1, 1]). A constant dimension maps to 0.

use super::params::ParamStore;
use candle_core::{Device, Result, Tensor};
use candle_nn::VarBuilder;

/// `[lo, hi] → [−1, 1]`: the one formula, shared by the plain and tensor paths.
fn to_unit(v: f32, lo: f32, hi: f32) -> f32 {
    2.0 * (v - lo) / (hi - lo) - 1.0
}

/// Inverse of [`to_unit`].
fn from_unit(v: f32, lo: f32, hi: f32) -> f32 {
    (v + 1.0) * 0.5 * (hi - lo) + lo
}

/// Per-dimension limits of one kind of vector, as plain data: fitted on a dataset by the
/// trainer, stored in the checkpoint under `<prefix>.min` / `<prefix>.max`.
#[derive(Debug, Clone, PartialEq)]
pub struct Limits {
    /// Per-dimension minimum.
    pub lo: Vec<f32>,
    /// Per-dimension maximum.
    pub hi: Vec<f32>,
}

impl Limits {
    /// Limits of rows of data, widening constant dimensions to ±1 around their value.
    pub fn fit(rows: impl Iterator<Item = impl AsRef<[f32]>>, dim: usize) -> Self {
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
        Self { lo, hi }
    }

    /// Normalises row-major rows of `lo.len()` values.
    pub fn normalize(&self, x: &[f32]) -> Vec<f32> {
        self.map_rows(x, to_unit)
    }

    /// Inverse of [`Self::normalize`].
    pub fn unnormalize(&self, x: &[f32]) -> Vec<f32> {
        self.map_rows(x, from_unit)
    }

    fn map_rows(&self, x: &[f32], f: fn(f32, f32, f32) -> f32) -> Vec<f32> {
        x.chunks(self.lo.len())
            .flat_map(|r| {
                r.iter()
                    .zip(self.lo.iter().zip(&self.hi))
                    .map(move |(v, (l, h))| f(*v, *l, *h))
            })
            .collect()
    }

    /// Writes the limits into `store` as `<prefix>.min` / `<prefix>.max`, where the model's
    /// [`LimitsNormalizer`] under the same prefix finds them.
    pub fn store_into(&self, store: &ParamStore, prefix: &str) -> Result<()> {
        for (name, v) in [("min", &self.lo), ("max", &self.hi)] {
            store.insert(
                &format!("{prefix}.{name}"),
                &Tensor::new(v.as_slice(), &Device::Cpu)?,
            )?;
        }
        Ok(())
    }
}

/// The model's view of stored [`Limits`]: tensors `(D,)` under `min` and `max`, shared with the
/// parameter store, so loading a checkpoint into the store updates them.
#[derive(Debug, Clone)]
pub struct LimitsNormalizer {
    min: Tensor,
    max: Tensor,
}

impl LimitsNormalizer {
    /// The statistics of a `dim`-vector (created as −1/1, the identity, if absent: the trainer
    /// stores the dataset's limits before building the model).
    pub fn new(dim: usize, vb: VarBuilder) -> Result<Self> {
        let min = vb.get_with_hints(dim, "min", candle_nn::Init::Const(-1.0))?;
        let max = vb.get_with_hints(dim, "max", candle_nn::Init::Const(1.0))?;
        Ok(Self { min, max })
    }

    /// The limits as plain data (read from the tensors each time, so they follow the store).
    pub fn limits(&self) -> Result<Limits> {
        Ok(Limits {
            lo: self.min.to_vec1()?,
            hi: self.max.to_vec1()?,
        })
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
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_constant_dims() -> Result<()> {
        let rows = [[0f32, 5.0, 2.0], [10.0, 5.0, 4.0]];
        let limits = Limits::fit(rows.iter(), 3);
        assert_eq!(
            (limits.lo.clone(), limits.hi.clone()),
            (vec![0.0, 4.0, 2.0], vec![10.0, 6.0, 4.0])
        );
        let store = ParamStore::new(0);
        limits.store_into(&store, "n")?;
        let n = LimitsNormalizer::new(3, store.var_builder().pp("n"))?;
        assert_eq!(n.limits()?.normalize(&[5.0, 5.0, 4.0]), vec![0.0, 0.0, 1.0]);
        let t = Tensor::new(&[[0f32, 5.0, 3.0]], &Device::Cpu)?;
        let back = n.unnormalize(&n.normalize(&t)?)?.to_vec2::<f32>()?;
        assert!((back[0][2] - 3.0).abs() < 1e-6);
        Ok(())
    }

    #[test]
    fn follows_the_store_after_a_load() -> Result<()> {
        let store = ParamStore::new(0);
        let n = LimitsNormalizer::new(2, store.var_builder())?;
        assert_eq!(n.limits()?.normalize(&[0.5, 0.5]), vec![0.5, 0.5]);
        // What `ParamStore::load` does: set the existing variables in place.
        store
            .get("max")
            .unwrap()
            .set(&Tensor::new(&[3f32, 3.0], &Device::Cpu)?)?;
        assert_eq!(n.limits()?.normalize(&[1.0, 3.0]), vec![0.0, 1.0]);
        Ok(())
    }
}
