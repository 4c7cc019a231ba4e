//! The planner's low level for one batch of a diffusion model: the condition (skills or the
//! language MLP), the plans, and the closed-loop actions.

use super::{EpisodeState, Plan, StageTimes, StepInput, skill_inputs};
use crate::policy::diffusion::{self, Sampler};
use crate::policy::inverse_dynamics::InverseDynamics;
use crate::policy::language::InstructionEmbedding;
use crate::policy::model::{Condition, SkillDiffuser};
use crate::policy::rng::Rng;
use crate::policy::skill_predictor::SkillInputs;
use crate::policy::unet1d::TemporalUnet;
use candle_core::{DType, Device, Result, Tensor};
use std::time::Instant;

/// The planner's low level for one batch: condition, plans, closed-loop actions.
pub(super) struct LowLevel<'a> {
    pub(super) condition: &'a Condition,
    pub(super) unet: &'a TemporalUnet,
    pub(super) inverse_dynamics: &'a InverseDynamics,
}

impl LowLevel<'_> {
    /// Replans the episodes in `replan` (skills, then plans), then acts for every episode:
    /// normalised actions, one row per episode.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn plan_and_act(
        &self,
        model: &SkillDiffuser,
        sampler: Sampler,
        inputs: &[StepInput],
        states: &mut [EpisodeState],
        latents: &[Vec<f32>],
        replan: &[usize],
        times: &mut StageTimes,
    ) -> Result<Vec<Vec<f32>>> {
        if !replan.is_empty() {
            let t1 = Instant::now();
            let sub: Vec<EpisodeState> = replan.iter().map(|&i| states[i].clone()).collect();
            let insts: Vec<&InstructionEmbedding> = replan
                .iter()
                .map(|&i| inputs[i].instruction.as_ref())
                .collect();
            let si = skill_inputs(model, &sub, &insts)?;
            let (condition, codes) = self.condition(&si, replan.len())?;
            times.skill_ns = t1.elapsed().as_nanos() as u64;
            let t2 = Instant::now();
            self.plan(
                model, sampler, &condition, &si, states, latents, replan, &codes,
            )?;
            times.denoise_ns = t2.elapsed().as_nanos() as u64;
        }
        let t3 = Instant::now();
        let actions = self.act(model, states, latents)?;
        times.inverse_ns = t3.elapsed().as_nanos() as u64;
        Ok(actions)
    }

    /// The diffusion condition `(n, S)` and the skill code of each of `n` replanning episodes.
    fn condition(&self, si: &SkillInputs, n: usize) -> Result<(Tensor, Vec<u32>)> {
        Ok(match self.condition {
            Condition::Skills {
                predictor,
                vq,
                language,
            } => {
                let z = predictor.forward(si, None)?;
                let mut scratch = Rng::new(0); // unused: no k-means or dropout outside training
                let q = vq.forward(&z, false, &mut scratch)?;
                let cond = Condition::skill_condition(language.as_ref(), q.quantized, si, None)?;
                (cond, q.indices)
            }
            Condition::Language(mlp) => (mlp.forward(si)?, vec![0; n]),
        })
    }

    /// Samples a plan for each episode in `replan` and stores it (absolute latents) in its state.
    #[allow(clippy::too_many_arguments)]
    fn plan(
        &self,
        model: &SkillDiffuser,
        sampler: Sampler,
        condition: &Tensor,
        si: &SkillInputs,
        states: &mut [EpisodeState],
        latents: &[Vec<f32>],
        replan: &[usize],
        codes: &[u32],
    ) -> Result<()> {
        let d = model.cfg.observation.latent_dim();
        // Plans are displacements from the current latent: index 0 is inpainted with zero; the
        // U-Net reads the current latent itself (`unet.observation`).
        let cur = Tensor::zeros((replan.len(), d), DType::F32, &Device::Cpu)?;
        let k = model.cfg.unet.observation_history;
        let obs = match k {
            0 => si.current()?,
            k => {
                let delta = model.delta_norm.limits()?;
                let past: Vec<f32> = replan
                    .iter()
                    .flat_map(|&i| states[i].past_displacements(k, &delta))
                    .collect();
                let past = Tensor::from_vec(past, (replan.len(), k * d), &Device::Cpu)?;
                Tensor::cat(&[&si.current()?, &past], 1)?
            }
        };
        let mut rngs: Vec<Rng> = replan.iter().map(|&i| states[i].rng.clone()).collect();
        let plans = {
            let mut refs: Vec<&mut Rng> = rngs.iter_mut().collect();
            diffusion::sample(
                diffusion::Denoiser {
                    unet: self.unet,
                    schedule: &model.schedule,
                    cfg: &model.cfg.diffusion,
                },
                sampler,
                condition,
                &obs,
                &cur,
                model.cfg.horizon,
                &mut refs,
            )?
        };
        let delta_limits = model.delta_norm.limits()?;
        for ((j, &i), plan) in replan.iter().enumerate().zip(plans.to_vec3::<f32>()?) {
            let s = &mut states[i];
            s.rng = rngs[j].clone();
            let absolute = plan
                .iter()
                .flat_map(|delta| {
                    let delta = delta_limits.unnormalize(delta);
                    latents[i]
                        .iter()
                        .zip(delta)
                        .map(|(z, dz)| z + dz)
                        .collect::<Vec<_>>()
                })
                .collect();
            s.plan = Some(Plan {
                latents: absolute,
                made_at: s.step,
                skill: codes[j],
            });
        }
        Ok(())
    }

    /// Acts closed-loop for every episode: Ψ(observed s_t, its last k observed displacements,
    /// normalised displacement to the next planned latent).
    fn act(
        &self,
        model: &SkillDiffuser,
        states: &[EpisodeState],
        latents: &[Vec<f32>],
    ) -> Result<Vec<Vec<f32>>> {
        let (h, d) = (model.cfg.horizon, model.cfg.observation.latent_dim());
        let delta_limits = model.delta_norm.limits()?;
        let k = model.cfg.inverse_dynamics.history;
        let mut next = Vec::with_capacity(states.len() * d);
        let mut past = Vec::with_capacity(states.len() * k * d);
        for (s, z) in states.iter().zip(latents) {
            past.extend(s.past_displacements(k, &delta_limits));
            let p = s
                .plan
                .as_ref()
                .expect("every episode has a plan after step 2: this is a bug");
            let k = ((s.step - p.made_at) as usize + 1).min(h - 1);
            let delta: Vec<f32> = p.latents[k * d..(k + 1) * d]
                .iter()
                .zip(z)
                .map(|(a, b)| a - b)
                .collect();
            next.extend(delta_limits.normalize(&delta));
        }
        let b = states.len();
        let cur = Tensor::from_vec(latents.concat(), (b, d), &Device::Cpu)?;
        let next = Tensor::from_vec(next, (b, d), &Device::Cpu)?;
        let past = match k {
            0 => None,
            k => Some(Tensor::from_vec(past, (b, k * d), &Device::Cpu)?),
        };
        self.inverse_dynamics
            .forward(&cur, past.as_ref(), &next)?
            .to_dtype(DType::F32)?
            .to_vec2::<f32>()
    }
}
