//! Data parallelism within one step: a batch split into shards that run forward and backward on
//! their own threads, and the shards' gradients averaged back into one.
//!
//! Every loss of a step is a mean over the batch's rows, so the full batch's gradient is the
//! shards' gradients weighted by their share of the rows; the optimiser then sees the gradient
//! of the same loss it would see on one thread (up to float summation order).

use super::batches::Batch;
use crate::policy::skill_predictor::SkillInputs;
use candle_core::backprop::GradStore;
use candle_core::{Result, Tensor, Var};

/// Row ranges `(start, len)` that split `b` rows into `n` near-equal shards.
pub fn shard_ranges(b: usize, n: usize) -> Vec<(usize, usize)> {
    let n = n.clamp(1, b.max(1));
    (0..n)
        .map(|i| (i * b / n, (i + 1) * b / n - i * b / n))
        .collect()
}

impl Batch {
    /// Rows `start..start + len` of every tensor of the batch.
    pub fn rows(&self, start: usize, len: usize) -> Result<Batch> {
        let r = |t: &Tensor| t.narrow(0, start, len);
        let s = &self.skill;
        Ok(Batch {
            skill: SkillInputs {
                lang: r(&s.lang)?,
                lang_mask: r(&s.lang_mask)?,
                states: r(&s.states)?,
                state_mask: r(&s.state_mask)?,
                timesteps: r(&s.timesteps)?,
            },
            plans: r(&self.plans)?,
            window_past: self.window_past.as_ref().map(r).transpose()?,
            inv_s: r(&self.inv_s)?,
            inv_past: self.inv_past.as_ref().map(r).transpose()?,
            inv_next: r(&self.inv_next)?,
            inv_actions: r(&self.inv_actions)?,
            window_actions: r(&self.window_actions)?,
        })
    }
}

/// Replaces each of `vars`' gradients in the first store by `Σᵢ wᵢ·gᵢ` over all stores (a var
/// missing from a store contributes nothing there); returns that store.
pub fn merge_grads<'a>(
    mut stores: Vec<GradStore>,
    weights: &[f64],
    vars: impl Iterator<Item = &'a Var>,
) -> Result<GradStore> {
    let mut merged = stores.remove(0);
    for var in vars {
        let mut sum = match merged.get(var) {
            Some(g) => Some((g.detach() * weights[0])?),
            None => None,
        };
        for (store, &w) in stores.iter().zip(&weights[1..]) {
            if let Some(g) = store.get(var) {
                let g = (g.detach() * w)?;
                sum = Some(match sum {
                    Some(s) => (s + g)?,
                    None => g,
                });
            }
        }
        if let Some(s) = sum {
            merged.insert(var, s);
        }
    }
    Ok(merged)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn shards_cover_the_batch_once() {
        for (b, n) in [(64, 2), (7, 3), (5, 5), (3, 8)] {
            let r = shard_ranges(b, n);
            assert_eq!(r.iter().map(|x| x.1).sum::<usize>(), b);
            assert!(r.windows(2).all(|w| w[0].0 + w[0].1 == w[1].0));
            assert!(r.iter().all(|x| x.1 >= 1));
        }
    }

    #[test]
    fn merged_gradient_is_the_full_batch_gradient() -> Result<()> {
        // loss = mean over rows of (x·w)²: the shards' weighted gradients sum to the full one.
        let w = Var::from_tensor(&Tensor::new(&[0.5f32, -1.0, 2.0], &Device::Cpu)?)?;
        let x = Tensor::new(
            &[
                [1f32, 2., 3.],
                [0., 1., -1.],
                [2., 2., 0.],
                [-1., 0., 1.],
                [3., 1., 1.],
            ],
            &Device::Cpu,
        )?;
        let loss = |x: &Tensor| x.broadcast_mul(w.as_tensor())?.sum(1)?.sqr()?.mean_all();
        let full = loss(&x)?.backward()?;
        let ranges = shard_ranges(5, 2);
        let stores = ranges
            .iter()
            .map(|&(s, n)| loss(&x.narrow(0, s, n)?)?.backward())
            .collect::<Result<Vec<_>>>()?;
        let weights: Vec<f64> = ranges.iter().map(|r| r.1 as f64 / 5.0).collect();
        let merged = merge_grads(stores, &weights, std::iter::once(&w))?;
        let (a, b) = (
            full.get(&w).unwrap().to_vec1::<f32>()?,
            merged.get(&w).unwrap().to_vec1::<f32>()?,
        );
        for (p, q) in a.iter().zip(&b) {
            assert!((p - q).abs() < 1e-5, "{a:?} vs {b:?}");
        }
        Ok(())
    }
}
