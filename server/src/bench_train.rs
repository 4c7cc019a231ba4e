//! `skilldiffuser bench-train`: the wall time of the trainer's own step for a model config, on
//! synthetic data of the config's shapes (no dataset or encoder needed), beside the machine's
//! sgemm rate: where making training fast starts (docs/training-speed.md).

use crate::bench::{median, probes, resolve};
use crate::policy::language_mlp::PlannerKind;
use crate::policy::model::{SkillDiffuser, UnetWeights};
use crate::policy::packed::WeightPrecision;
use crate::policy::params::ParamStore;
use crate::policy::rng::Rng;
use crate::train::TrainConfig;
use crate::train::batches::{InstructionTable, LatentData, LatentEpisode};
use crate::train::step::{optimisers, train_step};
use candle_core::{Device, Tensor};
use std::time::Instant;

/// Synthetic episodes: enough windows that batches do not repeat within a run.
const EPISODES: usize = 64;
const EPISODE_LENGTH: usize = 50;
const INSTRUCTIONS: usize = 8;
const TOKENS: usize = 12;

/// `skilldiffuser bench-train`.
#[derive(clap::Args, Debug)]
pub struct BenchTrainArgs {
    /// Model configs to time: `default` (configs/mt10-state.json, run from the repository
    /// root), `paper`, or a JSON file with a `model` section.
    #[arg(long, value_delimiter = ',', default_value = "default,paper")]
    pub configs: Vec<String>,
    /// H-windows per step.
    #[arg(long, default_value_t = TrainConfig::default().batch_size)]
    pub batch_size: usize,
    /// Untimed steps first (first-touch allocations, codebook initialisation).
    #[arg(long, default_value_t = 3)]
    pub warmup: usize,
    /// Timed steps; the median is printed.
    #[arg(long, default_value_t = 10)]
    pub steps: usize,
    /// Threads per step (`training.threads`: data-parallel shards of the batch).
    #[arg(long, default_value_t = TrainConfig::default().threads)]
    pub threads: usize,
}

/// Random normalised latents, actions and instruction tokens of `cfg`'s shapes.
fn synthetic(cfg: &crate::policy::ModelConfig, rng: &mut Rng) -> anyhow::Result<LatentData> {
    let (d, a) = (cfg.observation.latent_dim(), cfg.action_dim);
    let uniform = |rng: &mut Rng, n: usize| -> Vec<f32> {
        (0..n).map(|_| (2.0 * rng.uniform() - 1.0) as f32).collect()
    };
    let episodes = (0..EPISODES)
        .map(|e| LatentEpisode {
            latents: uniform(rng, EPISODE_LENGTH * d),
            actions: uniform(rng, EPISODE_LENGTH * a),
            instruction: e % INSTRUCTIONS,
            length: EPISODE_LENGTH,
        })
        .collect();
    let hidden = cfg.language.hidden_size;
    let table = InstructionTable {
        tokens: Tensor::from_vec(
            rng.normal_vec(INSTRUCTIONS * TOKENS * hidden),
            (INSTRUCTIONS, TOKENS, hidden),
            &Device::Cpu,
        )?,
        mask: Tensor::ones(
            (INSTRUCTIONS, TOKENS),
            candle_core::DType::U32,
            &Device::Cpu,
        )?,
    };
    let mut data = LatentData::new(episodes, table, d, a);
    data.delta_scale = data.displacement_scale(cfg.horizon);
    Ok(data)
}

/// Multiply-adds of one window's forward pass, counted from the layer shapes: the U-Net (as
/// planning counts it: convolutions and embedding projections), the skill predictor's
/// projections and attention over `tokens` language tokens, and Ψ. A training step costs about
/// three forwards (the backward computes the input's and the weights' gradients).
fn forward_macs(model: &SkillDiffuser, tokens: usize) -> anyhow::Result<usize> {
    let cfg = &model.cfg;
    let Some(unet) = model.unet() else {
        anyhow::bail!("bench-train times diffusion planners; this config is flat_bc")
    };
    let unet = unet
        .frozen(WeightPrecision::F32, cfg.diffusion.schedule.timesteps)?
        .cost_per_sample(cfg.horizon)?
        .0;
    let d = cfg.observation.latent_dim();
    let skills = if cfg.planner == PlannerKind::SkillDiffuser {
        let sp = &cfg.skill_predictor;
        let (w, n) = (sp.dim, tokens + sp.context);
        let per_token = 4 * w * w + 2 * w * sp.mlp_dim;
        let embed = tokens * cfg.language.hidden_size * w + sp.context * d * w;
        // The last block keeps one position: keys and values of all n, the rest of one.
        let last = n * 2 * w * w + per_token - 2 * w * w + 2 * n * w;
        let blocks = sp.layers.saturating_sub(1) * (n * per_token + 2 * n * n * w) + last;
        embed + blocks + w * sp.skill_dim
    } else {
        0
    };
    let id = &cfg.inverse_dynamics;
    let psi = (2 + id.history) * d * id.hidden_dim
        + id.layers.saturating_sub(1) * id.hidden_dim * id.hidden_dim
        + id.hidden_dim * cfg.action_dim;
    Ok(unet + skills + psi)
}

/// Median milliseconds per training step of one config, and its counted GFLOP.
fn time_config(name: &str, args: &BenchTrainArgs) -> anyhow::Result<(usize, f64, f64)> {
    let cfg = resolve(name)?;
    cfg.validate()?;
    let tcfg = TrainConfig {
        batch_size: args.batch_size,
        threads: args.threads,
        ..Default::default()
    };
    tcfg.validate()?;
    let mut rng = Rng::new(tcfg.seed);
    let data = synthetic(&cfg, &mut rng)?;
    let store = ParamStore::new(tcfg.seed);
    let model = SkillDiffuser::new(store.var_builder(), &cfg, UnetWeights::Trained)?;
    let (mut main, mut inverse) = optimisers(&store, &tcfg)?;
    let parameters = store.count(&[""]);
    let gflop = 6.0 * (forward_macs(&model, TOKENS)? * args.batch_size) as f64 / 1e9;
    let mut step = || train_step(&model, &data, &tcfg, &mut main, &mut inverse, &mut rng);
    for _ in 0..args.warmup {
        step()?;
    }
    let mut times = Vec::with_capacity(args.steps);
    for _ in 0..args.steps.max(1) {
        let t = Instant::now();
        step()?;
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    Ok((parameters, median(times), gflop))
}

/// Times every config and prints one table row each.
pub fn run(args: &BenchTrainArgs) -> anyhow::Result<()> {
    let p = probes()?;
    println!(
        "sgemm {:.0} GFLOP/s on {} thread(s); batch {} on {} training thread(s), median of {} steps after {} untimed",
        p.sgemm_gflops, p.threads, args.batch_size, args.threads, args.steps, args.warmup
    );
    println!(
        "\n| config | parameters | ms / step | steps / hour | GFLOP / step | GFLOP/s | × floor |\n\
         |---|---|---|---|---|---|---|"
    );
    for name in &args.configs {
        let (parameters, ms, gflop) = time_config(name, args)?;
        // The floor: the counted FLOP at the probe's one-thread sgemm rate on every thread.
        let floor_ms = gflop / (p.sgemm_gflops * args.threads as f64) * 1e3;
        println!(
            "| {name} | {:.2} M | {ms:.1} | {:.0} | {gflop:.2} | {:.1} | {:.1} |",
            parameters as f64 / 1e6,
            3.6e6 / ms,
            gflop / ms * 1e3,
            ms / floor_ms
        );
    }
    Ok(())
}
