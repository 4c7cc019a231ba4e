//! `skilldiffuser probe-skills`: does the skill predictor listen to the instruction?
//!
//! For observation histories drawn from a dataset, the skill predictor is run once per
//! instruction with the history held fixed. The *instruction sensitivity* is how far its output
//! moves when only the instruction changes — the mean pairwise distance between the outputs for
//! different instructions, over their mean norm — in the skill space and in the codebook's space;
//! alongside it, how often the chosen code changes with the instruction, the codes used, and the
//! normalised mutual information between instruction and code over the probe grid.

use crate::policy::SkillDiffuser;
use crate::policy::checkpoint;
use crate::policy::encoders::ObservationBatch;
use crate::policy::language::{LanguageEncoder, default_dir};
use crate::policy::planner::{History, predict_skills};
use crate::policy::rng::Rng;
use crate::train::dataset::{Dataset, Observations};
use anyhow::{Context, bail};
use candle_core::{Device, Tensor};
use serde::Serialize;
use std::collections::HashMap;
use std::io::Write;
use std::path::PathBuf;

/// `skilldiffuser probe-skills`.
#[derive(clap::Args, Debug)]
pub struct ProbeArgs {
    /// Checkpoint directory.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Dataset whose observation histories to probe (docs/dataset.md).
    #[arg(long)]
    pub data: PathBuf,
    /// Histories to draw (episode and step uniformly at random).
    #[arg(long, default_value_t = 128)]
    pub histories: usize,
    /// JSON list of instructions (default: the dataset's most frequent ones).
    #[arg(long)]
    pub instructions: Option<PathBuf>,
    /// How many of the dataset's most frequent instructions to use by default.
    #[arg(long, default_value_t = 12)]
    pub max_instructions: usize,
    /// Seed of the history draw.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Also write the report as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Language encoder directory.
    #[arg(long)]
    pub language_encoder: Option<PathBuf>,
}

/// What the probe measured.
#[derive(Debug, Clone, Serialize)]
pub struct ProbeReport {
    /// Histories probed.
    pub histories: usize,
    /// The instructions, in order.
    pub instructions: Vec<String>,
    /// Mean pairwise distance between outputs for different instructions / their mean norm
    /// (skill space).
    pub sensitivity: f64,
    /// The same in the codebook's space.
    pub sensitivity_code_space: f64,
    /// Share of histories whose chosen code depends on the instruction.
    pub code_changes: f64,
    /// Mean number of distinct codes per history, over the instructions.
    pub codes_per_history: f64,
    /// Distinct codes over the whole grid.
    pub codes_used: usize,
    /// Normalised mutual information I(instruction; code) / sqrt(H(instruction)·H(code)).
    pub instruction_code_nmi: f64,
    /// Each instruction's most frequent code and that code's share of its histories.
    pub per_instruction: Vec<(String, u32, f64)>,
}

/// Probes `model` on `histories` (normalised latents with steps) × `instructions`.
pub fn probe(
    model: &SkillDiffuser,
    encoder: &LanguageEncoder,
    histories: &[History],
    instructions: &[String],
) -> anyhow::Result<ProbeReport> {
    let n = instructions.len();
    if n < 2 || histories.is_empty() {
        bail!("the probe needs at least 2 instructions and 1 history");
    }
    let embs = instructions
        .iter()
        .map(|s| encoder.encode(s))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let (mut sens, mut sens_code, mut changed, mut per_hist) = (0.0, 0.0, 0usize, 0.0);
    let mut grid: Vec<Vec<u32>> = vec![Vec::new(); n]; // grid[instruction][history]
    for h in histories {
        let hs = vec![h.clone(); n];
        let refs: Vec<_> = embs.iter().map(|e| e.as_ref()).collect();
        let p = predict_skills(model, &hs, &refs)?
            .context("this model has no skills (a baseline): nothing to probe")?;
        sens += spread(&p.skills);
        sens_code += spread(&p.projected);
        let mut distinct = p.codes.clone();
        distinct.sort_unstable();
        distinct.dedup();
        changed += usize::from(distinct.len() > 1);
        per_hist += distinct.len() as f64;
        p.codes.iter().zip(&mut grid).for_each(|(&c, g)| g.push(c));
    }
    let m = histories.len() as f64;
    let mut all: Vec<u32> = grid.concat();
    let nmi = normalised_mi(&grid);
    all.sort_unstable();
    all.dedup();
    let per_instruction = instructions
        .iter()
        .zip(&grid)
        .map(|(s, codes)| {
            let (code, count) = mode(codes);
            (s.clone(), code, count as f64 / codes.len() as f64)
        })
        .collect();
    Ok(ProbeReport {
        histories: histories.len(),
        instructions: instructions.to_vec(),
        sensitivity: sens / m,
        sensitivity_code_space: sens_code / m,
        code_changes: changed as f64 / m,
        codes_per_history: per_hist / m,
        codes_used: all.len(),
        instruction_code_nmi: nmi,
        per_instruction,
    })
}

/// Mean pairwise Euclidean distance between rows over their mean norm.
fn spread(rows: &[Vec<f32>]) -> f64 {
    let norm = |v: &[f32]| v.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
    let (mut d, mut pairs) = (0.0, 0usize);
    for (i, a) in rows.iter().enumerate() {
        for b in &rows[i + 1..] {
            let diff: Vec<f32> = a.iter().zip(b).map(|(x, y)| x - y).collect();
            d += norm(&diff);
            pairs += 1;
        }
    }
    let mean_norm = rows.iter().map(|r| norm(r)).sum::<f64>() / rows.len() as f64;
    if pairs == 0 || mean_norm == 0.0 {
        return 0.0;
    }
    d / pairs as f64 / mean_norm
}

/// The most frequent value and its count (ties: the smaller value).
fn mode(values: &[u32]) -> (u32, usize) {
    let mut counts: HashMap<u32, usize> = HashMap::new();
    values
        .iter()
        .for_each(|&v| *counts.entry(v).or_default() += 1);
    counts
        .into_iter()
        .max_by_key(|&(v, c)| (c, std::cmp::Reverse(v)))
        .unwrap_or((0, 0))
}

/// I(row; value) / sqrt(H(row)·H(value)) over `grid[row]` = the values seen with that row
/// (0 when either entropy is 0).
pub fn normalised_mi(grid: &[Vec<u32>]) -> f64 {
    let total: usize = grid.iter().map(Vec::len).sum();
    if total == 0 {
        return 0.0;
    }
    let t = total as f64;
    let mut joint: HashMap<(usize, u32), usize> = HashMap::new();
    let mut col: HashMap<u32, usize> = HashMap::new();
    for (r, values) in grid.iter().enumerate() {
        for &v in values {
            *joint.entry((r, v)).or_default() += 1;
            *col.entry(v).or_default() += 1;
        }
    }
    let entropy = |counts: &mut dyn Iterator<Item = usize>| -> f64 {
        counts
            .filter(|&c| c > 0)
            .map(|c| {
                let p = c as f64 / t;
                -p * p.ln()
            })
            .sum()
    };
    let h_row = entropy(&mut grid.iter().map(Vec::len));
    let h_col = entropy(&mut col.values().copied());
    let h_joint = entropy(&mut joint.values().copied());
    if h_row <= 0.0 || h_col <= 0.0 {
        return 0.0;
    }
    ((h_row + h_col - h_joint) / (h_row * h_col).sqrt()).clamp(0.0, 1.0)
}

/// Draws `count` observation histories from `ds`, encoded and normalised by `model`.
pub fn dataset_histories(
    model: &SkillDiffuser,
    ds: &Dataset,
    count: usize,
    seed: u64,
) -> anyhow::Result<Vec<History>> {
    let c = model.cfg.skill_predictor.context;
    let shape = model.cfg.observation.shape();
    let frame: usize = shape.iter().product();
    let mut rng = Rng::new(seed);
    let episodes = &ds.manifest.episodes;
    let mut out = Vec::with_capacity(count);
    for _ in 0..count {
        let e = rng.below(episodes.len());
        let t = rng.below(episodes[e].length.max(1));
        let first = (t + 1).saturating_sub(c);
        let steps = t + 1 - first;
        let mut dims = vec![steps];
        dims.extend(&shape);
        let batch = match ds.observations(e)? {
            Observations::State(v) => ObservationBatch::State(Tensor::from_vec(
                v[first * frame..(t + 1) * frame].to_vec(),
                (steps, frame),
                &Device::Cpu,
            )?),
            Observations::Image(v) => ObservationBatch::Image(Tensor::from_vec(
                v[first * frame..(t + 1) * frame].to_vec(),
                dims,
                &Device::Cpu,
            )?),
        };
        let latents = model
            .latent_norm
            .normalize(&model.encoder.encode(&batch)?)?
            .to_vec2::<f32>()?;
        out.push(
            latents
                .into_iter()
                .enumerate()
                .map(|(k, z)| ((first + k) as u64, z))
                .collect(),
        );
    }
    Ok(out)
}

/// The `n` most frequent instructions of a dataset (ties: first seen).
pub fn frequent_instructions(ds: &Dataset, n: usize) -> Vec<String> {
    let mut order: Vec<(String, usize)> = Vec::new();
    for ep in &ds.manifest.episodes {
        match order.iter_mut().find(|(s, _)| *s == ep.instruction) {
            Some((_, c)) => *c += 1,
            None => order.push((ep.instruction.clone(), 1)),
        }
    }
    order.sort_by_key(|(_, count)| std::cmp::Reverse(*count));
    order.into_iter().take(n).map(|(s, _)| s).collect()
}

/// The command.
pub fn run(a: &ProbeArgs) -> anyhow::Result<()> {
    let model = checkpoint::load(&a.checkpoint)?.model;
    let enc = LanguageEncoder::load(
        &a.language_encoder.clone().unwrap_or_else(default_dir),
        model.cfg.language.max_tokens,
    )?;
    let ds = Dataset::open(&a.data)?;
    let instructions = match &a.instructions {
        Some(p) => serde_json::from_str(&std::fs::read_to_string(p)?)
            .with_context(|| format!("{}: expected a JSON list of strings", p.display()))?,
        None => frequent_instructions(&ds, a.max_instructions),
    };
    let histories = dataset_histories(&model, &ds, a.histories, a.seed)?;
    let r = probe(&model, &enc, &histories, &instructions)?;
    // writeln! rather than println!: a closed pipe (`| head`) is an error to report, not a panic.
    let mut out = std::io::stdout().lock();
    writeln!(
        out,
        "{} histories × {} instructions: sensitivity {:.3} (code space {:.3}); the code changes with the instruction in {:.0}% of histories ({:.2} codes per history); {} codes used; instruction–code NMI {:.3}",
        r.histories,
        r.instructions.len(),
        r.sensitivity,
        r.sensitivity_code_space,
        100.0 * r.code_changes,
        r.codes_per_history,
        r.codes_used,
        r.instruction_code_nmi
    )?;
    for (s, code, share) in &r.per_instruction {
        writeln!(out, "  code {code:>3} ({:>3.0}%)  {s}", 100.0 * share)?;
    }
    if let Some(p) = &a.json {
        std::fs::write(p, serde_json::to_string_pretty(&r)? + "\n")?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normalised_mutual_information_of_known_grids() {
        // Each instruction always gets its own code: 1. One code for all: 0.
        assert!((normalised_mi(&[vec![0, 0], vec![1, 1], vec![2, 2]]) - 1.0).abs() < 1e-9);
        assert_eq!(normalised_mi(&[vec![3, 3], vec![3, 3]]), 0.0);
        // Codes independent of the instruction: 0.
        assert!(normalised_mi(&[vec![0, 1], vec![0, 1]]).abs() < 1e-9);
    }

    #[test]
    fn spread_is_relative_to_the_norm() {
        assert_eq!(spread(&[vec![1.0, 0.0], vec![1.0, 0.0]]), 0.0);
        let s = spread(&[vec![1.0, 0.0], vec![-1.0, 0.0]]);
        assert!((s - 2.0).abs() < 1e-9, "{s}");
    }
}
