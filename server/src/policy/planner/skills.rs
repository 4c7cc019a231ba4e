//! The high level alone, for analysis (`skilldiffuser probe-skills`): what the skill predictor
//! outputs for a given observation history and instruction, without planning or acting.

use super::{EpisodeState, skill_inputs};
use crate::policy::language::InstructionEmbedding;
use crate::policy::model::{Condition, Policy, SkillDiffuser};
use candle_core::Result;

/// An observation history as the planner keeps it: the last ≤ C *normalised* latents with their
/// episode steps, oldest first.
pub type History = Vec<(u64, Vec<f32>)>;

/// The skill predictor's view of a batch of (history, instruction) pairs.
#[derive(Debug, Clone)]
pub struct SkillPrediction {
    /// The continuous skill z̃ `(B, skill_dim)`, before quantisation.
    pub skills: Vec<Vec<f32>>,
    /// z̃ projected into the codebook's space `(B, code_dim)`, where the nearest code is chosen.
    pub projected: Vec<Vec<f32>>,
    /// The chosen code of each pair.
    pub codes: Vec<u32>,
}

/// Predicts the skill for each `(histories[i], instructions[i])`.
/// `None` for models without skills (the baselines).
pub fn predict_skills(
    model: &SkillDiffuser,
    histories: &[History],
    instructions: &[&InstructionEmbedding],
) -> Result<Option<SkillPrediction>> {
    let Policy::Planner {
        condition: Condition::Skills { predictor, vq, .. },
        ..
    } = &model.policy
    else {
        return Ok(None);
    };
    if histories.len() != instructions.len() {
        candle_core::bail!(
            "{} histories but {} instructions",
            histories.len(),
            instructions.len()
        );
    }
    let c = model.cfg.skill_predictor.context;
    let states: Vec<EpisodeState> = histories
        .iter()
        .map(|h| {
            let mut s = EpisodeState::new(0);
            s.history = h[h.len().saturating_sub(c)..].iter().cloned().collect();
            s
        })
        .collect();
    let z = predictor.forward(&skill_inputs(model, &states, instructions)?, None)?;
    let x = vq.project(&z)?;
    Ok(Some(SkillPrediction {
        skills: z.to_vec2()?,
        codes: vq.codes_of(&x)?,
        projected: x.to_vec2()?,
    }))
}
