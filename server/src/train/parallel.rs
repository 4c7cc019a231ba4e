//! Data parallelism within one step: a batch split into shards that run forward and backward on
//! their own threads; the optimiser merges their gradients (`AdamW::step_shards`).
//!
//! Every loss of a step is a mean over the batch's rows, so the full batch's gradient is the
//! shards' gradients weighted by their share of the rows; the optimiser then sees the gradient
//! of the same loss it would see on one thread (up to float summation order).

use super::batches::Batch;
use crate::policy::skill_predictor::SkillInputs;
use candle_core::{Result, Tensor};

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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_cover_the_batch_once() {
        for (b, n) in [(64, 2), (7, 3), (5, 5), (3, 8)] {
            let r = shard_ranges(b, n);
            assert_eq!(r.iter().map(|x| x.1).sum::<usize>(), b);
            assert!(r.windows(2).all(|w| w[0].0 + w[0].1 == w[1].0));
            assert!(r.iter().all(|x| x.1 >= 1));
        }
    }
}
