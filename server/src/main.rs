//! The `skilldiffuser` command: `train`, `bench` (and, with the server, `serve`).

use clap::{Parser, Subcommand};
use skilldiffuser::bench::BenchArgs;
use skilldiffuser::policy::language::{LanguageEncoder, default_dir};
use skilldiffuser::train::{TrainJob, train};
use std::path::PathBuf;
use std::process::ExitCode;

/// SkillDiffuser: skill-conditioned diffusion planning, trained and served on CPU.
#[derive(Parser)]
#[command(version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Train a model on a dataset written by `skilldiffuser-collect` (see docs/dataset.md).
    Train(TrainArgs),
    /// Time one replan for the default and the paper's network (random weights).
    Bench(BenchArgs),
}

/// `skilldiffuser train`.
#[derive(clap::Args)]
struct TrainArgs {
    /// Dataset directory (with manifest.json).
    #[arg(long, env = "SKILLDIFFUSER_DATA")]
    data: PathBuf,
    /// JSON config: {"model": {...}, "training": {...}}; omitted fields take their defaults and
    /// the observation/action specs come from the dataset.
    #[arg(long, env = "SKILLDIFFUSER_CONFIG")]
    config: Option<PathBuf>,
    /// Checkpoint directory to write (config.json, model.safetensors, training/).
    #[arg(long, env = "SKILLDIFFUSER_OUT")]
    out: PathBuf,
    /// Continue the training run whose checkpoint is in --out.
    #[arg(long)]
    resume: bool,
    /// Override training.steps (e.g. to extend a resumed run).
    #[arg(long)]
    steps: Option<u64>,
    /// Language encoder directory (default: where scripts/setup-encoder.sh installs it).
    #[arg(long, env = "SKILLDIFFUSER_LANGUAGE_ENCODER")]
    language_encoder: Option<PathBuf>,
    /// No progress output.
    #[arg(long)]
    quiet: bool,
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Train(a) => {
            let enc = LanguageEncoder::load(&a.language_encoder.unwrap_or_else(default_dir), 64)?;
            let job = TrainJob {
                data: a.data,
                config: a.config,
                out: a.out.clone(),
                resume: a.resume,
                steps: a.steps,
                quiet: a.quiet,
            };
            let s = train(&job, &enc)?;
            eprintln!(
                "trained {} steps in {:.0} s (diffusion {:.4}, commitment {:.4}, inverse {:.4}); checkpoint: {}",
                s.steps,
                s.seconds,
                s.last.diffusion,
                s.last.commitment,
                s.last.inverse,
                a.out.display()
            );
            Ok(())
        }
        Command::Bench(a) => skilldiffuser::bench::run(&a),
    }
}

fn main() -> ExitCode {
    // One thread is fastest for these small kernels on 2 cores (shared/reference/rust-stack.md).
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        // SAFETY: set before any other thread exists.
        unsafe { std::env::set_var("RAYON_NUM_THREADS", "1") };
    }
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
