//! One step of SkillDiffuser's inference algorithm, for a batch of episodes at once.
//!
//! `plan_step(model, sampler, [(episode state, observation, instruction)])` →
//! `[(new episode state, skill code, planned latents, action)]`. An episode replans when it has
//! no plan or its plan is `replan_every` steps old: the skill predictor reads the instruction and
//! the last C observed latents, the codebook picks a skill, and the diffusion model samples H
//! latents from the current one (as displacements from it). Every step (replanning or not) acts
//! closed-loop: `a = Ψ(observed s_t, planned ŝ_{k+1} − s_t)`, k = steps since the plan was made. All episodes that
//! replan share one skill-predictor call and one sampling call; each draws its noise from its own
//! seeded stream, so a batch gives the same plans as its episodes run one by one.

mod low_level;
mod skills;

use super::diffusion::Sampler;
use super::encoders::ObservationBatch;
use super::language::InstructionEmbedding;
use super::model::{Policy, SkillDiffuser};
use super::rng::Rng;
use super::skill_predictor::SkillInputs;
use candle_core::{DType, Device, Result, Tensor};
use low_level::LowLevel;
use std::collections::VecDeque;
use std::sync::Arc;
use std::time::Instant;

pub use skills::{History, SkillPrediction, predict_skills};

/// A plan the episode is following.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    /// Normalised latents, `H × D` row-major; row 0 is the latent it was planned from.
    pub latents: Vec<f32>,
    /// Episode step at which it was made.
    pub made_at: u64,
    /// The skill code it is conditioned on.
    pub skill: u32,
}

/// Everything the planner remembers about one episode between steps.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeState {
    /// Steps taken so far.
    pub step: u64,
    /// The seed the episode started with.
    pub seed: u64,
    /// The last C normalised latents with their steps, oldest first.
    history: VecDeque<(u64, Vec<f32>)>,
    /// The current plan.
    plan: Option<Plan>,
    rng: Rng,
}

impl EpisodeState {
    /// A fresh episode whose sampling noise comes from `seed`.
    pub fn new(seed: u64) -> Self {
        Self {
            step: 0,
            seed,
            history: VecDeque::new(),
            plan: None,
            rng: Rng::new(seed),
        }
    }

    /// The last `k` observed displacements `(s_{t−j+1} − s_{t−j})`, normalised by `delta`, newest
    /// first; before the episode's first observation it was at rest (as in training).
    fn past_displacements(&self, k: usize, delta: &crate::policy::normalizer::Limits) -> Vec<f32> {
        let n = self.history.len();
        let at = |back: usize| &self.history[n - 1 - back.min(n - 1)].1;
        (1..=k)
            .flat_map(|j| {
                let diff: Vec<f32> = at(j - 1).iter().zip(at(j)).map(|(a, b)| a - b).collect();
                delta.normalize(&diff)
            })
            .collect()
    }

    /// Re-seeds the episode's noise stream from the next replan on.
    pub fn reseed(&mut self, seed: u64) {
        self.seed = seed;
        self.rng = Rng::new(seed);
    }
}

/// One observation, as it arrives.
#[derive(Debug, Clone, PartialEq)]
pub enum Observation {
    /// A state vector.
    State(Vec<f32>),
    /// An RGB8 image, row-major HWC.
    Image {
        /// Rows.
        height: usize,
        /// Columns.
        width: usize,
        /// `height × width × 3` bytes.
        rgb: Vec<u8>,
    },
}

/// One episode's input to a step.
#[derive(Debug, Clone)]
pub struct StepInput {
    /// Its state before the step.
    pub episode: EpisodeState,
    /// What it observes now.
    pub observation: Observation,
    /// Its encoded instruction.
    pub instruction: Arc<InstructionEmbedding>,
    /// Replan now even if the plan is still fresh.
    pub force_replan: bool,
}

/// One episode's result of a step.
#[derive(Debug, Clone)]
pub struct StepOutput {
    /// Its state after the step.
    pub episode: EpisodeState,
    /// The skill code being followed.
    pub skill: u32,
    /// Whether this step made a new plan.
    pub replanned: bool,
    /// The plan's latents in latent units (un-normalised), `H × D`.
    pub plan: Vec<f32>,
    /// The action to take, clipped to the bounds.
    pub action: Vec<f32>,
}

/// Wall time of the stages of one batched step, in nanoseconds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct StageTimes {
    /// Observation encoding and normalisation.
    pub encode_ns: u64,
    /// Skill prediction and quantisation.
    pub skill_ns: u64,
    /// Diffusion sampling.
    pub denoise_ns: u64,
    /// Inverse dynamics.
    pub inverse_ns: u64,
}

fn observation_batch(inputs: &[StepInput]) -> Result<ObservationBatch> {
    let dev = Device::Cpu;
    match &inputs[0].observation {
        Observation::State(_) => {
            let mut v = Vec::new();
            for i in inputs {
                match &i.observation {
                    Observation::State(s) => v.extend_from_slice(s),
                    _ => candle_core::bail!("a batch mixes state and image observations"),
                }
            }
            let d = v.len() / inputs.len();
            Ok(ObservationBatch::State(Tensor::from_vec(
                v,
                (inputs.len(), d),
                &dev,
            )?))
        }
        Observation::Image { height, width, .. } => {
            let (h, w) = (*height, *width);
            let mut v = Vec::new();
            for i in inputs {
                match &i.observation {
                    Observation::Image { height, width, rgb } if (*height, *width) == (h, w) => {
                        v.extend_from_slice(rgb)
                    }
                    _ => candle_core::bail!("a batch mixes observation kinds or image sizes"),
                }
            }
            Ok(ObservationBatch::Image(Tensor::from_vec(
                v,
                (inputs.len(), h, w, 3),
                &dev,
            )?))
        }
    }
}

/// Skill-predictor inputs for the episodes in `which`, language padded to the longest.
pub(super) fn skill_inputs(
    model: &SkillDiffuser,
    states: &[EpisodeState],
    insts: &[&InstructionEmbedding],
) -> Result<SkillInputs> {
    let dev = Device::Cpu;
    let c = model.cfg.skill_predictor.context;
    let d = model.cfg.observation.latent_dim();
    let l = insts
        .iter()
        .map(|e| e.tokens.dim(0))
        .collect::<Result<Vec<_>>>()?
        .into_iter()
        .max()
        .unwrap_or(1);
    let (mut lang, mut lmask) = (Vec::new(), Vec::new());
    for e in insts {
        let n = e.tokens.dim(0)?;
        lang.push(e.tokens.pad_with_zeros(0, 0, l - n)?);
        lmask.extend((0..l).map(|i| u32::from(i < n)));
    }
    let (mut st, mut smask, mut ts) = (Vec::new(), Vec::new(), Vec::new());
    for s in states {
        let pad = c - s.history.len();
        st.extend(std::iter::repeat_n(0f32, pad * d));
        smask.extend(std::iter::repeat_n(0u32, pad));
        ts.extend(std::iter::repeat_n(0u32, pad));
        for (t, z) in &s.history {
            st.extend_from_slice(z);
            smask.push(1);
            ts.push(u32::try_from(*t).unwrap_or(u32::MAX));
        }
    }
    let b = states.len();
    Ok(SkillInputs {
        lang: Tensor::stack(&lang, 0)?,
        lang_mask: Tensor::from_vec(lmask, (b, l), &dev)?,
        states: Tensor::from_vec(st, (b, c, d), &dev)?,
        state_mask: Tensor::from_vec(smask, (b, c), &dev)?,
        timesteps: Tensor::from_vec(ts, (b, c), &dev)?,
    })
}

/// Runs one step for every input (all of one observation kind). See the module docs.
///
/// With more than one matmul thread the step runs on a worker of rayon's pool: a product split
/// from there hands one half to the other worker and computes the other itself, where from the
/// caller's own thread (`serve`'s model thread, `bench`) every split product was a hand-off to
/// the pool and back (paper network, batch 1, DDIM-10: 93 → 84 ms per replan, docs/speed.md).
/// Same results: the kernels compute each element the same way on any thread.
pub fn plan_step(
    model: &SkillDiffuser,
    sampler: Sampler,
    inputs: Vec<StepInput>,
) -> Result<(Vec<StepOutput>, StageTimes)> {
    if rayon::current_num_threads() > 1 && rayon::current_thread_index().is_none() {
        return rayon::scope(|_| plan_step_here(model, sampler, inputs));
    }
    plan_step_here(model, sampler, inputs)
}

/// [`plan_step`] on the calling thread.
fn plan_step_here(
    model: &SkillDiffuser,
    sampler: Sampler,
    inputs: Vec<StepInput>,
) -> Result<(Vec<StepOutput>, StageTimes)> {
    let mut times = StageTimes::default();
    if inputs.is_empty() {
        return Ok((Vec::new(), times));
    }
    let (latents, mut states, mut replan) = observe(model, &inputs, &mut times)?;
    let actions = match &model.policy {
        Policy::Planner {
            condition,
            unet,
            inverse_dynamics,
        } => {
            let low = LowLevel {
                condition,
                unet,
                inverse_dynamics,
            };
            low.plan_and_act(
                model,
                sampler,
                &inputs,
                &mut states,
                &latents,
                &replan,
                &mut times,
            )?
        }
        Policy::Flat(mlp) => {
            // No plans: every step is a fresh decision from the current latent.
            replan = (0..states.len()).collect();
            let t1 = Instant::now();
            let insts: Vec<&InstructionEmbedding> =
                inputs.iter().map(|i| i.instruction.as_ref()).collect();
            let si = skill_inputs(model, &states, &insts)?;
            let actions = mlp.forward(&si)?.to_dtype(DType::F32)?.to_vec2::<f32>()?;
            for (s, z) in states.iter_mut().zip(&latents) {
                s.plan = Some(Plan {
                    latents: z.clone(),
                    made_at: s.step,
                    skill: 0,
                });
            }
            times.inverse_ns = t1.elapsed().as_nanos() as u64;
            actions
        }
    };
    Ok((advance(model, states, actions, &replan)?, times))
}

/// What [`observe`] returns: the normalised latents, the episodes with them in their history, and
/// the indices of the episodes that replan.
type Observed = (Vec<Vec<f32>>, Vec<EpisodeState>, Vec<usize>);

/// Encodes and normalises the observations, appends them to each episode's history and lists
/// the episodes whose plan is stale (or that asked to replan).
fn observe(
    model: &SkillDiffuser,
    inputs: &[StepInput],
    times: &mut StageTimes,
) -> Result<Observed> {
    let t0 = Instant::now();
    let raw = model.encoder.encode(&observation_batch(inputs)?)?;
    let latents = model.latent_norm.normalize(&raw)?.to_vec2::<f32>()?;
    times.encode_ns = t0.elapsed().as_nanos() as u64;
    let mut states: Vec<EpisodeState> = Vec::with_capacity(inputs.len());
    let mut replan = Vec::new();
    for (i, inp) in inputs.iter().enumerate() {
        let mut s = inp.episode.clone();
        s.history.push_back((s.step, latents[i].clone()));
        while s.history.len() > model.cfg.skill_predictor.context {
            s.history.pop_front();
        }
        let stale = s
            .plan
            .as_ref()
            .is_none_or(|p| s.step - p.made_at >= model.cfg.replan_every as u64);
        if stale || inp.force_replan {
            replan.push(i);
        }
        states.push(s);
    }
    Ok((latents, states, replan))
}

/// Applies the action gain, un-normalises and clips the actions, un-normalises the plans and
/// advances every episode.
fn advance(
    model: &SkillDiffuser,
    states: Vec<EpisodeState>,
    actions: Vec<Vec<f32>>,
    replan: &[usize],
) -> Result<Vec<StepOutput>> {
    let (lo, hi) = (&model.cfg.action_low, &model.cfg.action_high);
    let (action_limits, latent_limits) = (model.action_norm.limits()?, model.latent_norm.limits()?);
    let flags = replan_flags(states.len(), replan);
    let outputs = states
        .into_iter()
        .zip(actions)
        .zip(&flags)
        .map(|((mut s, mut a), &replanned)| {
            model.cfg.inverse_dynamics.apply_gain(&mut a);
            let action: Vec<f32> = action_limits
                .unnormalize(&a)
                .iter()
                .enumerate()
                .map(|(i, v)| v.clamp(lo[i], hi[i]))
                .collect();
            let p = s.plan.as_ref().expect("planned above: this is a bug");
            let plan = latent_limits.unnormalize(&p.latents);
            let skill = p.skill;
            s.step += 1;
            StepOutput {
                episode: s,
                skill,
                replanned,
                plan,
                action,
            }
        })
        .collect();
    Ok(outputs)
}

fn replan_flags(b: usize, replan: &[usize]) -> Vec<bool> {
    let mut f = vec![false; b];
    replan.iter().for_each(|&i| f[i] = true);
    f
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::normalizer::Limits;

    #[test]
    fn past_displacements_are_newest_first_and_at_rest_before_the_start() {
        let delta = Limits {
            lo: vec![-0.5, -2.0],
            hi: vec![0.5, 2.0],
        };
        let mut s = EpisodeState::new(0);
        s.history.push_back((0, vec![0.0, 0.0]));
        assert_eq!(s.past_displacements(2, &delta), vec![0.0; 4]);
        s.history.push_back((1, vec![0.1, 1.0]));
        s.history.push_back((2, vec![0.3, 0.0]));
        let got = s.past_displacements(3, &delta);
        // (s2 − s1)/m, (s1 − s0)/m, then at rest before step 0
        let want = [0.4, -0.5, 0.2, 0.5, 0.0, 0.0];
        assert!(
            got.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-6),
            "{got:?}"
        );
        assert!(s.past_displacements(0, &delta).is_empty());
    }
}
