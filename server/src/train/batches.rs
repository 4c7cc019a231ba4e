//! The training set in latent space, and random H-window batches drawn from it.
//!
//! Every episode becomes normalised latents `T × D` and normalised actions `T × A`. A training
//! sample is a window starting at step t: the skill predictor's context (the C latents up to t,
//! pre-padded and masked), the H latents from t as scaled displacements from s_t (the last one
//! repeated past the episode's end: a finished demonstration stays where it ended), and the
//! instruction. Inverse dynamics trains on (s_t, the last k scaled displacements before t, scaled
//! s_{t+1} − s_t) → a_t; steps before the episode's start repeat its first latent (at rest).

use crate::policy::layers::masked_mean;
use crate::policy::normalizer::Limits;
use crate::policy::rng::Rng;
use crate::policy::skill_predictor::SkillInputs;
use candle_core::{Device, Result, Tensor};

/// One episode in latent space.
pub struct LatentEpisode {
    /// Normalised latents, `T × D`.
    pub latents: Vec<f32>,
    /// Normalised actions, `T × A`.
    pub actions: Vec<f32>,
    /// Index into the instruction table.
    pub instruction: usize,
    /// T.
    pub length: usize,
}

/// The instruction table: every distinct instruction's tokens, padded to the longest.
pub struct InstructionTable {
    /// `(U, L, hidden)`.
    pub tokens: Tensor,
    /// `(U, L)` u32.
    pub mask: Tensor,
}

impl InstructionTable {
    /// The spread of each instruction's mean token over the distinct instructions, as limits
    /// mean ± std per dimension. A std below a tenth of the average is raised to it, so a
    /// dimension the training instructions barely vary in cannot blow up an unseen phrasing;
    /// with a single instruction every std is 1 (the spread only centres).
    pub fn language_spread(&self) -> Result<Limits> {
        let pooled = masked_mean(&self.tokens, &self.mask)?.to_vec2::<f32>()?;
        let (n, d) = (pooled.len() as f32, self.tokens.dim(2)?);
        let mean: Vec<f32> = (0..d)
            .map(|j| pooled.iter().map(|r| r[j]).sum::<f32>() / n)
            .collect();
        let std: Vec<f32> = (0..d)
            .map(|j| (pooled.iter().map(|r| (r[j] - mean[j]).powi(2)).sum::<f32>() / n).sqrt())
            .collect();
        let average = std.iter().sum::<f32>() / d as f32;
        let floor = if average > 1e-6 { 0.1 * average } else { 1.0 };
        let std: Vec<f32> = std.into_iter().map(|s| s.max(floor)).collect();
        Ok(Limits {
            lo: mean.iter().zip(&std).map(|(m, s)| m - s).collect(),
            hi: mean.iter().zip(&std).map(|(m, s)| m + s).collect(),
        })
    }
}

/// The whole training set.
pub struct LatentData {
    /// Episodes.
    pub episodes: Vec<LatentEpisode>,
    /// Instructions.
    pub table: InstructionTable,
    /// Latent size D.
    pub latent_dim: usize,
    /// Action size A.
    pub action_dim: usize,
    /// Per-dimension displacement scale m: plans are `(s_{t+k} − s_t) / m`.
    pub delta_scale: Vec<f32>,
    windows: Vec<(usize, usize)>,
}

/// One sampled batch.
pub struct Batch {
    /// Skill-predictor inputs.
    pub skill: SkillInputs,
    /// Clean plans `(B, H, D)`: scaled displacements from the window's first latent.
    pub plans: Tensor,
    /// What the U-Net's observation input reads besides the current latent: the last k scaled
    /// displacements before each window's current latent `(B, k·D)`, newest first (`None` when
    /// k = 0).
    pub window_past: Option<Tensor>,
    /// Current latents of the inverse-dynamics pairs `(B, D)`.
    pub inv_s: Tensor,
    /// The last k scaled displacements before each pair's current latent `(B, k·D)`, newest
    /// first (`None` when k = 0).
    pub inv_past: Option<Tensor>,
    /// Scaled displacements to the next latents `(B, D)`.
    pub inv_next: Tensor,
    /// Target actions `(B, A)`.
    pub inv_actions: Tensor,
    /// Actions at the windows' current steps `(B, A)` (the flat baseline's targets).
    pub window_actions: Tensor,
}

impl LatentData {
    /// Indexes the windows: every (episode, t) with a next step.
    pub fn new(
        episodes: Vec<LatentEpisode>,
        table: InstructionTable,
        latent_dim: usize,
        action_dim: usize,
    ) -> Self {
        let windows = episodes
            .iter()
            .enumerate()
            .flat_map(|(e, ep)| (0..ep.length.saturating_sub(1)).map(move |t| (e, t)))
            .collect();
        let delta_scale = vec![1.0; latent_dim];
        Self {
            episodes,
            table,
            latent_dim,
            action_dim,
            delta_scale,
            windows,
        }
    }

    /// The largest |s_{t+k} − s_t| per dimension over every window of `h` latents (1 where a
    /// dimension never moves), which becomes `normalizer.delta`.
    pub fn displacement_scale(&self, h: usize) -> Vec<f32> {
        let mut m = vec![0f32; self.latent_dim];
        for &(e, t) in &self.windows {
            let s0 = self.latent(e, t);
            for k in 1..h {
                for ((mi, a), b) in m.iter_mut().zip(self.latent(e, t + k)).zip(s0) {
                    *mi = mi.max((a - b).abs());
                }
            }
        }
        m.into_iter()
            .map(|x| if x < 1e-6 { 1.0 } else { x })
            .collect()
    }

    /// `(s_{t+k} − s_t) / m`, the k-th latent of the window at t as the planner diffuses it.
    fn displacement(&self, e: usize, t: usize, k: usize) -> impl Iterator<Item = f32> + '_ {
        let (a, b) = (self.latent(e, t + k), self.latent(e, t));
        a.iter()
            .zip(b)
            .zip(&self.delta_scale)
            .map(|((x, y), m)| (x - y) / m)
    }

    /// Number of transitions.
    pub fn transitions(&self) -> usize {
        self.windows.len()
    }

    fn latent(&self, e: usize, t: usize) -> &[f32] {
        let ep = &self.episodes[e];
        let t = t.min(ep.length - 1);
        &ep.latents[t * self.latent_dim..(t + 1) * self.latent_dim]
    }

    /// `(s_{t−j+1} − s_{t−j}) / m` for j = 1..=k, newest first, clamped at the episode's start.
    fn past_displacements(&self, e: usize, t: usize, k: usize) -> Vec<f32> {
        let mut out = Vec::with_capacity(k * self.latent_dim);
        for j in 1..=k {
            let (a, b) = (
                self.latent(e, (t + 1).saturating_sub(j)),
                self.latent(e, t.saturating_sub(j)),
            );
            out.extend(
                a.iter()
                    .zip(b)
                    .zip(&self.delta_scale)
                    .map(|((x, y), m)| (x - y) / m),
            );
        }
        out
    }

    /// Draws `b` windows (with `past.0` displacements each for the U-Net) and `b`
    /// inverse-dynamics pairs (with `past.1`) for horizon `h` and context `c`.
    pub fn sample(
        &self,
        b: usize,
        h: usize,
        c: usize,
        past: (usize, usize),
        rng: &mut Rng,
    ) -> Result<Batch> {
        let (window_past, past) = past;
        let mut wback = Vec::new();
        let dev = Device::Cpu;
        let (d, a) = (self.latent_dim, self.action_dim);
        let (mut ctx, mut cmask, mut ts, mut plans, mut inst, mut wact) = (
            Vec::new(),
            Vec::new(),
            Vec::new(),
            Vec::new(),
            Vec::new(),
            Vec::new(),
        );
        for _ in 0..b {
            let (e, t) = self.windows[rng.below(self.windows.len())];
            for j in 0..c {
                // slot j holds step t − (c − 1) + j
                match (t + j + 1).checked_sub(c) {
                    Some(s) => {
                        ctx.extend_from_slice(self.latent(e, s));
                        cmask.push(1u32);
                        ts.push(s as u32);
                    }
                    None => {
                        ctx.extend(std::iter::repeat_n(0f32, d));
                        cmask.push(0);
                        ts.push(0);
                    }
                }
            }
            for k in 0..h {
                plans.extend(self.displacement(e, t, k));
            }
            wback.extend(self.past_displacements(e, t, window_past));
            inst.push(self.episodes[e].instruction as u32);
            wact.extend_from_slice(&self.episodes[e].actions[t * a..(t + 1) * a]);
        }
        let (mut s0, mut s1, mut act, mut back) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for _ in 0..b {
            let (e, t) = self.windows[rng.below(self.windows.len())];
            s0.extend_from_slice(self.latent(e, t));
            back.extend(self.past_displacements(e, t, past));
            s1.extend(self.displacement(e, t, 1));
            act.extend_from_slice(&self.episodes[e].actions[t * a..(t + 1) * a]);
        }
        let idx = Tensor::new(inst.as_slice(), &dev)?;
        Ok(Batch {
            skill: SkillInputs {
                lang: self.table.tokens.index_select(&idx, 0)?,
                lang_mask: self.table.mask.index_select(&idx, 0)?,
                states: Tensor::from_vec(ctx, (b, c, d), &dev)?,
                state_mask: Tensor::from_vec(cmask, (b, c), &dev)?,
                timesteps: Tensor::from_vec(ts, (b, c), &dev)?,
            },
            plans: Tensor::from_vec(plans, (b, h, d), &dev)?,
            window_past: match window_past {
                0 => None,
                k => Some(Tensor::from_vec(wback, (b, k * d), &dev)?),
            },
            inv_s: Tensor::from_vec(s0, (b, d), &dev)?,
            inv_past: match past {
                0 => None,
                k => Some(Tensor::from_vec(back, (b, k * d), &dev)?),
            },
            inv_next: Tensor::from_vec(s1, (b, d), &dev)?,
            inv_actions: Tensor::from_vec(act, (b, a), &dev)?,
            window_actions: Tensor::from_vec(wact, (b, a), &dev)?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_language_spread_standardises_what_instructions_share() -> Result<()> {
        // Three instructions of two real tokens (a padding token after the third's), 3 dims:
        // dim 0 differs a little between them on a large shared value, dim 1 is the same in all,
        // dim 2 differs only in the padding token (which must not count).
        let tok = |a: f32, pad: f32| [[10.0 + a, 5.0, 1.0], [10.0 + a, 5.0, 1.0], [0.0, 0.0, pad]];
        let rows = [tok(-0.1, 0.0), tok(0.0, 0.0), tok(0.1, 99.0)];
        let flat: Vec<f32> = rows.iter().flatten().flatten().copied().collect();
        let table = InstructionTable {
            tokens: Tensor::from_vec(flat, (3, 3, 3), &Device::Cpu)?,
            mask: Tensor::new(&[[1u32, 1, 0], [1, 1, 0], [1, 1, 0]], &Device::Cpu)?,
        };
        let spread = table.language_spread()?;
        let z: Vec<Vec<f32>> = [-0.1f32, 0.0, 0.1]
            .iter()
            .map(|a| spread.normalize(&[10.0 + a, 5.0, 1.0]))
            .collect();
        let sd = (2.0f32 / 3.0).sqrt();
        for (zi, want) in z.iter().zip([-1.0 / sd, 0.0, 1.0 / sd]) {
            assert!((zi[0] - want).abs() < 1e-3, "{z:?}");
            assert!(
                zi[1].abs() < 1e-4 && zi[2].abs() < 1e-4,
                "shared dims centre: {z:?}"
            );
        }
        Ok(())
    }
}
