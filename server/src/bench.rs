//! `skilldiffuser bench`: the cost of one replan (skill prediction + sampling + inverse
//! dynamics) against the machine's limits, for model configurations, batch sizes, samplers and
//! weight precisions. Random weights: the cost does not depend on their values.
//!
//! Two probes, in the same process and thread setting: an sgemm (candle's matmul, 1024³) for peak
//! arithmetic, and a sequential read of 256 MiB for memory bandwidth. They run once at the start
//! (the header line) and again before every timed repeat, because a shared VM's speed moves
//! within seconds (the sgemm probe read 65–186 GFLOP/s in one session): a repeat is compared
//! with the limits measured beside it. Each row reports the achieved GFLOP/s (multiply-adds of
//! the U-Net's convolutions and embedding projections, ×2) and GB/s (packed weights streamed once
//! per denoising step, whatever the batch, since guidance runs as one forward of 2B), the floor
//! those two limits put on the replan, and the measured time as a multiple of it: medians over
//! the repeats of the time, of each repeat's floor and of each repeat's ratio.

use crate::policy::language::InstructionEmbedding;
use crate::policy::model::{SkillDiffuser, UnetWeights};
use crate::policy::packed::WeightPrecision;
use crate::policy::params::ParamStore;
use crate::policy::planner::{EpisodeState, Observation, StepInput, plan_step};
use crate::policy::{ModelConfig, Sampler};
use anyhow::Context;
use candle_core::{DType, Device, Tensor};
use rayon::prelude::*;
use serde::Serialize;
use std::path::PathBuf;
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
    /// Skip DDPM for configs with more than this many U-Net parameters.
    #[arg(long, default_value_t = usize::MAX)]
    pub ddpm_max_params: usize,
    /// Weight precisions of the planning U-Net.
    #[arg(long, value_delimiter = ',', default_value = "f32")]
    pub weights: Vec<WeightPrecision>,
    /// Timed repetitions per cell (the median is printed).
    #[arg(long, default_value_t = 3)]
    pub repeats: usize,
    /// Threads for the matrix products and the probes (the floor is then both cores'). Default
    /// 1, or `RAYON_NUM_THREADS`.
    #[arg(long)]
    pub threads: Option<usize>,
    /// Also write the probes and rows as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// The machine's measured limits.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Probes {
    /// Threads candle's matmul uses (`RAYON_NUM_THREADS`).
    pub threads: usize,
    /// Median sgemm rate, 1024³ f32.
    pub sgemm_gflops: f64,
    /// Median sequential read rate over 256 MiB.
    pub read_gbs: f64,
}

/// One timed cell.
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    pub config: String,
    pub unet_params: usize,
    pub weights: WeightPrecision,
    pub sampler: String,
    pub batch: usize,
    pub ms_per_replan: f64,
    pub ms_per_denoise_step: f64,
    pub gflop_per_replan: f64,
    pub gb_per_replan: f64,
    pub gflops: f64,
    pub gbs: f64,
    /// `bandwidth` or `flops`: which limit the floor comes from.
    pub bound: &'static str,
    pub floor_ms: f64,
    pub times_floor: f64,
}

/// The median of `xs` (the upper one of an even count).
pub(crate) fn median(mut xs: Vec<f64>) -> f64 {
    xs.sort_by(f64::total_cmp);
    xs[xs.len() / 2]
}

fn time_ms(repeats: usize, mut f: impl FnMut() -> anyhow::Result<()>) -> anyhow::Result<f64> {
    f()?; // warm-up
    let mut times = Vec::with_capacity(repeats);
    for _ in 0..repeats.max(1) {
        let t = Instant::now();
        f()?;
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    Ok(median(times))
}

/// The probes' inputs, made once and measured as often as needed.
pub struct Prober {
    a: Tensor,
    b: Tensor,
    buf: Vec<f32>,
}

/// sgemm size of the arithmetic probe.
const PROBE_N: usize = 1024;
/// Runs of each probe at the start, and beside each timed repeat.
const PROBE_RUNS: usize = 5;
const PROBE_RUNS_BESIDE: usize = 3;

impl Prober {
    pub fn new() -> anyhow::Result<Self> {
        let n = PROBE_N;
        Ok(Self {
            a: Tensor::ones((n, n), DType::F32, &Device::Cpu)?,
            b: Tensor::ones((n, n), DType::F32, &Device::Cpu)?,
            buf: (0..64 << 20).map(|i| (i % 7) as f32).collect(),
        })
    }

    /// Medians of `runs` sgemms and `runs` reads.
    pub fn measure(&self, runs: usize) -> anyhow::Result<Probes> {
        let n = PROBE_N;
        let ms = time_ms(runs, || {
            self.a.matmul(&self.b)?;
            Ok(())
        })?;
        let sgemm_gflops = 2.0 * (n * n * n) as f64 / (ms * 1e6);
        // Sixteen independent accumulators so the loop vectorises and is not latency bound; one
        // share of the buffer per thread, as the packed kernels split their weights.
        let share = self.buf.len().div_ceil(rayon::current_num_threads());
        let mut sink = 0f32;
        let ms = time_ms(runs, || {
            sink += self
                .buf
                .par_chunks(share)
                .map(|part| {
                    let mut acc = [0f32; 16];
                    for chunk in part.chunks_exact(16) {
                        for (a, x) in acc.iter_mut().zip(chunk) {
                            *a += x;
                        }
                    }
                    acc.iter().sum::<f32>()
                })
                .sum::<f32>();
            Ok(())
        })?;
        std::hint::black_box(sink);
        Ok(Probes {
            threads: candle_core::utils::get_num_threads(),
            sgemm_gflops,
            read_gbs: (self.buf.len() * 4) as f64 / (ms * 1e6),
        })
    }
}

/// Runs the sgemm and memory-read probes once.
pub fn probes() -> anyhow::Result<Probes> {
    Prober::new()?.measure(PROBE_RUNS)
}

/// `repeats` timed runs of `f` (after one warm-up), each right after its own probes: each run's
/// milliseconds and the limits measured beside it.
fn time_beside_probes(
    prober: &Prober,
    repeats: usize,
    mut f: impl FnMut() -> anyhow::Result<()>,
) -> anyhow::Result<Vec<(f64, Probes)>> {
    f()?;
    (0..repeats.max(1))
        .map(|_| {
            let p = prober.measure(PROBE_RUNS_BESIDE)?;
            let t = Instant::now();
            f()?;
            Ok((t.elapsed().as_secs_f64() * 1e3, p))
        })
        .collect()
}

/// A config name of `--configs` (`default`, `paper` or a JSON file) as a model config.
pub(crate) fn resolve(name: &str) -> anyhow::Result<ModelConfig> {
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

/// Times every cell of one model configuration.
fn bench_config(name: &str, args: &BenchArgs, prober: &Prober) -> anyhow::Result<Vec<Row>> {
    let cfg = resolve(name)?;
    cfg.validate()?;
    let store = ParamStore::new(0);
    let unet_params = store_params(&store, &cfg)?;
    let d = cfg.observation.latent_dim();
    let tokens = Tensor::zeros((8, cfg.language.hidden_size), DType::F32, &Device::Cpu)?;
    let inst = Arc::new(InstructionEmbedding {
        tokens,
        pooled: vec![],
    });
    let mut samplers = Vec::new();
    if unet_params <= args.ddpm_max_params {
        samplers.push(Sampler::Ddpm { steps: None });
    }
    samplers.extend(args.ddim_steps.iter().map(|&k| Sampler::Ddim { steps: k }));
    let guided = cfg.diffusion.guidance_weight != 1.0;
    let mut rows = Vec::new();
    for &precision in &args.weights {
        let mut model = SkillDiffuser::new(store.var_builder(), &cfg, UnetWeights::Ema)?;
        model.freeze_unet(precision)?;
        let (macs, bytes) = model
            .unet()
            .context("bench measures diffusion planners; this config is flat_bc")?
            .cost_per_sample(cfg.horizon)?;
        for &sampler in &samplers {
            let steps = sampler.steps(cfg.diffusion.schedule.timesteps);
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
                let runs = time_beside_probes(prober, args.repeats, || {
                    plan_step(&model, sampler, inputs())?;
                    Ok(())
                })?;
                let samples = b * if guided { 2 } else { 1 };
                let gflop = (steps * samples * 2 * macs) as f64 / 1e9;
                let gb = (steps * bytes) as f64 / 1e9;
                let v = against_floor(&runs, gflop, gb);
                rows.push(Row {
                    config: name.into(),
                    unet_params,
                    weights: precision,
                    sampler: match sampler {
                        Sampler::Ddpm { .. } => format!("DDPM-{steps}"),
                        Sampler::Ddim { .. } => format!("DDIM-{steps}"),
                    },
                    batch: b,
                    ms_per_replan: v.ms,
                    ms_per_denoise_step: v.ms / steps as f64,
                    gflop_per_replan: gflop,
                    gb_per_replan: gb,
                    gflops: gflop / v.ms * 1e3,
                    gbs: gb / v.ms * 1e3,
                    bound: v.bound,
                    floor_ms: v.floor_ms,
                    times_floor: v.times_floor,
                });
                print_row(rows.last().expect("just pushed"));
            }
        }
    }
    Ok(rows)
}

/// A cell's repeats against the floors measured beside them: medians of the time, of each
/// repeat's floor and of each repeat's ratio, and which limit binds by the median probes.
struct Verdict {
    ms: f64,
    floor_ms: f64,
    times_floor: f64,
    bound: &'static str,
}

/// `runs` of a replan that does `gflop` of arithmetic and streams `gb` of weights.
fn against_floor(runs: &[(f64, Probes)], gflop: f64, gb: f64) -> Verdict {
    let limits = |p: &Probes| (gflop / p.sgemm_gflops * 1e3, gb / p.read_gbs * 1e3);
    let floor = |p: &Probes| {
        let (flop_ms, read_ms) = limits(p);
        flop_ms.max(read_ms)
    };
    let of = |f: &dyn Fn(&(f64, Probes)) -> f64| median(runs.iter().map(f).collect());
    let (flop_ms, read_ms) = limits(&Probes {
        threads: runs[0].1.threads,
        sgemm_gflops: of(&|r| r.1.sgemm_gflops),
        read_gbs: of(&|r| r.1.read_gbs),
    });
    Verdict {
        ms: of(&|r| r.0),
        floor_ms: of(&|r| floor(&r.1)),
        times_floor: of(&|r| r.0 / floor(&r.1)),
        bound: if read_ms >= flop_ms {
            "bandwidth"
        } else {
            "flops"
        },
    }
}

fn store_params(store: &ParamStore, cfg: &ModelConfig) -> anyhow::Result<usize> {
    SkillDiffuser::new(store.var_builder(), cfg, UnetWeights::Ema)?;
    Ok(store.count(&[&crate::policy::model::names::all_of(
        crate::policy::model::names::EMA_UNET,
    )]))
}

fn print_row(r: &Row) {
    println!(
        "| {} | {:.2} M | {:?} | {} | {} | {:.1} | {:.2} | {:.1} | {:.1} | {} | {:.1} | {:.2} |",
        r.config,
        r.unet_params as f64 / 1e6,
        r.weights,
        r.sampler,
        r.batch,
        r.ms_per_replan,
        r.ms_per_denoise_step,
        r.gflops,
        r.gbs,
        r.bound,
        r.floor_ms,
        r.times_floor
    );
}

/// Runs the probes and the benchmark, prints a table, optionally writes JSON.
pub fn run(args: &BenchArgs) -> anyhow::Result<()> {
    let prober = Prober::new()?;
    let p = prober.measure(PROBE_RUNS)?;
    println!(
        "machine ({} matmul thread(s)): sgemm 1024³ {:.0} GFLOP/s, sequential read 256 MiB {:.1} GB/s\n",
        p.threads, p.sgemm_gflops, p.read_gbs
    );
    println!(
        "| config | U-Net params | weights | sampler | batch | ms per replan | ms per denoise step \
         | GFLOP/s | GB/s | bound | floor ms | × floor |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|");
    let mut rows = Vec::new();
    for name in &args.configs {
        rows.extend(bench_config(name, args, &prober)?);
    }
    if let Some(path) = &args.json {
        let doc = serde_json::json!({"probes": p, "rows": rows});
        std::fs::write(path, serde_json::to_string_pretty(&doc)? + "\n")?;
        println!("\nwrote {}", path.display());
    }
    Ok(())
}
