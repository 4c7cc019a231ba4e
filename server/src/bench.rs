//! `skilldiffuser bench`: the time of one replan (skill prediction + sampling + inverse
//! dynamics) for a model configuration, at several batch sizes and samplers. Random weights:
//! the cost does not depend on their values. Medians over repeated runs (the machine is noisy).

use crate::policy::language::InstructionEmbedding;
use crate::policy::model::{SkillDiffuser, UnetWeights};
use crate::policy::params::ParamStore;
use crate::policy::planner::{EpisodeState, Observation, StepInput, plan_step};
use crate::policy::{ModelConfig, Sampler};
use candle_core::{Device, Tensor};
use std::sync::Arc;
use std::time::Instant;

/// `skilldiffuser bench` flags.
#[derive(Debug, Clone, clap::Args)]
pub struct BenchArgs {
    /// Model configs to time: `default` (configs/mt10-state.json, run from the repository
    /// root), `paper`, or a JSON file with a `model` section.
    #[arg(long, value_delimiter = ',', default_value = "default,paper")]
    pub configs: Vec<String>,
    /// Batch sizes (concurrent episodes replanning together).
    #[arg(long, value_delimiter = ',', default_value = "1,16")]
    pub batches: Vec<usize>,
    /// DDIM step counts to time besides DDPM over all T steps.
    #[arg(long, value_delimiter = ',', default_value = "10")]
    pub ddim_steps: Vec<usize>,
    /// Timed repetitions per cell (the median is printed).
    #[arg(long, default_value_t = 3)]
    pub repeats: usize,
    /// Skip DDPM for configs with more than this many U-Net parameters (it takes minutes).
    #[arg(long, default_value_t = usize::MAX)]
    pub ddpm_max_params: usize,
}

fn resolve(name: &str) -> anyhow::Result<ModelConfig> {
    Ok(match name {
        // The shipped default: the model section of configs/mt10-state.json on MT10's specs.
        "default" => {
            let v: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string("configs/mt10-state.json")?)?;
            let mut m = v.get("model").cloned().unwrap_or_default();
            m["observation"] = serde_json::json!({"kind": "state", "dim": 39});
            m["action_dim"] = 4.into();
            m["action_low"] = serde_json::json!([-1.0, -1.0, -1.0, -1.0]);
            m["action_high"] = serde_json::json!([1.0, 1.0, 1.0, 1.0]);
            serde_json::from_value(m)?
        }
        // The paper's LOReL planner: 128-d latents, 5-d actions, every module at its default.
        "paper" => ModelConfig {
            observation: crate::policy::encoders::ObservationConfig::State { dim: 128 },
            ..Default::default()
        },
        path => {
            let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(path)?)?;
            serde_json::from_value(v.get("model").cloned().unwrap_or(v))?
        }
    })
}

fn median(mut xs: Vec<f64>) -> f64 {
    xs.sort_by(f64::total_cmp);
    xs[xs.len() / 2]
}

/// Runs the benchmark and prints a table.
pub fn run(args: &BenchArgs) -> anyhow::Result<()> {
    println!(
        "| config | U-Net params | sampler | batch | ms per replan (median) | ms per episode |"
    );
    println!("|---|---|---|---|---|---|");
    for name in &args.configs {
        let cfg = resolve(name)?;
        cfg.validate()?;
        let store = ParamStore::new(0);
        let model = SkillDiffuser::new(store.var_builder(), &cfg, UnetWeights::Ema)?;
        let params = store.count(&["ema_unet."]);
        let d = cfg.observation.latent_dim();
        let tokens = Tensor::zeros(
            (8, cfg.language.hidden_size),
            candle_core::DType::F32,
            &Device::Cpu,
        )?;
        let inst = Arc::new(InstructionEmbedding {
            tokens,
            pooled: vec![],
        });
        let mut samplers = Vec::new();
        if params <= args.ddpm_max_params {
            samplers.push(Sampler::Ddpm);
        }
        samplers.extend(args.ddim_steps.iter().map(|&k| Sampler::Ddim { steps: k }));
        for sampler in samplers {
            for &b in &args.batches {
                let inputs = || -> Vec<StepInput> {
                    (0..b)
                        .map(|i| StepInput {
                            episode: EpisodeState::new(i as u64),
                            observation: Observation::State(vec![0.1; d]),
                            instruction: inst.clone(),
                            force_replan: true,
                        })
                        .collect()
                };
                plan_step(&model, sampler, inputs())?; // warm-up
                let mut times = Vec::new();
                for _ in 0..args.repeats.max(1) {
                    let t = Instant::now();
                    plan_step(&model, sampler, inputs())?;
                    times.push(t.elapsed().as_secs_f64() * 1e3);
                }
                let ms = median(times);
                let label = match sampler {
                    Sampler::Ddpm => format!("DDPM-{}", cfg.diffusion.schedule.timesteps),
                    Sampler::Ddim { steps } => format!("DDIM-{steps}"),
                };
                println!(
                    "| {name} | {:.2} M | {label} | {b} | {ms:.1} | {:.1} |",
                    params as f64 / 1e6,
                    ms / b as f64
                );
            }
        }
    }
    Ok(())
}
