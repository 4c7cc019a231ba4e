//! Shared test helpers: the language encoder and a tiny synthetic "left / right" task.
#![allow(dead_code)]

pub mod raw;
pub mod server;

use skilldiffuser::policy::language::{LanguageEncoder, default_dir};
use skilldiffuser::policy::spec::{ActionSpec, Dtype, ObservationKind, ObservationSpec};
use skilldiffuser::train::dataset::{self, EpisodeData, EpisodeMeta, Observations};
use skilldiffuser::train::{TrainJob, train};
use std::path::Path;
use std::path::PathBuf;
use std::sync::{Arc, OnceLock};

/// Trains a model on the left/right task with `config` (JSON) into `dir/name`; returns it.
pub fn train_left_right(
    dir: &Path,
    name: &str,
    config: &str,
    per_side: usize,
    len: usize,
) -> PathBuf {
    let data = dir.join(format!("{name}-data"));
    write_left_right(&data, per_side, len);
    train_on(dir, name, config, data)
}

/// A quiet training job on `data` into `out` (`cfg`: a config file; `steps`: the override).
pub fn job(
    data: &Path,
    cfg: Option<PathBuf>,
    out: &Path,
    resume: bool,
    steps: Option<u64>,
) -> TrainJob {
    TrainJob {
        data: data.into(),
        config: cfg,
        out: out.into(),
        resume,
        steps,
        threads: None,
        quiet: true,
        image_encoder: None,
    }
}

/// Trains `config` (JSON) on the dataset in `data` into `dir/name`; returns the checkpoint.
pub fn train_on(dir: &Path, name: &str, config: &str, data: PathBuf) -> PathBuf {
    let cfg = dir.join(format!("{name}-config.json"));
    std::fs::write(&cfg, config).unwrap();
    let out = dir.join(name);
    let summary = train(&job(&data, Some(cfg), &out, false, None), &encoder()).expect("training");
    eprintln!(
        "trained {name}: {} steps in {:.1}s: {:?}",
        summary.steps, summary.seconds, summary.last
    );
    out
}

/// The tiny left/right model, trained once per test binary; returns its checkpoint directory.
pub fn trained() -> &'static (tempfile::TempDir, PathBuf) {
    static CK: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    CK.get_or_init(|| {
        let tmp = tempfile::tempdir().unwrap();
        let out = train_left_right(tmp.path(), "model", TINY_CONFIG, 16, 12);
        (tmp, out)
    })
}

/// The installed encoder (`bash scripts/setup-encoder.sh`), loaded once per test binary.
pub fn encoder() -> Arc<LanguageEncoder> {
    static ENC: OnceLock<Arc<LanguageEncoder>> = OnceLock::new();
    ENC.get_or_init(|| {
        Arc::new(
            LanguageEncoder::load(
                &default_dir(),
                skilldiffuser::policy::config::LanguageConfig::default().max_tokens,
            )
            .expect("run `bash scripts/setup-encoder.sh` first"),
        )
    })
    .clone()
}

pub const LEFT: &str = "move the point to the left";
pub const RIGHT: &str = "move the point to the right";

/// A 2-d point that starts anywhere on x ∈ [−0.5, 0.5]; "left" episodes push x by −1 per step
/// (0.1 units), "right" ones by +1. Both directions pass through every state, so only the
/// instruction tells which action to take.
pub fn write_left_right(dir: &Path, episodes_per_side: usize, len: usize) {
    let mut eps = Vec::new();
    let mut rng = skilldiffuser::policy::rng::Rng::new(11);
    for e in 0..2 * episodes_per_side {
        let dir_x = if e % 2 == 0 { -1.0f32 } else { 1.0 };
        let (mut x, mut y) = ((rng.uniform() - 0.5) as f32, 0.0f32);
        let (mut obs, mut act) = (Vec::new(), Vec::new());
        for _ in 0..len {
            obs.extend([x, y]);
            let a = [dir_x, 0.0];
            act.extend(a);
            x += 0.1 * a[0];
            y += 0.1 * a[1];
        }
        let (instruction, task) = if dir_x < 0.0 {
            (LEFT, "left")
        } else {
            (RIGHT, "right")
        };
        eps.push(point_episode(instruction, task, obs, act));
    }
    write_points(dir, eps);
}

/// One successful episode of a 2-d point task: `obs` and `act` are `T × 2`, row-major.
pub fn point_episode(instruction: &str, task: &str, obs: Vec<f32>, act: Vec<f32>) -> EpisodeData {
    EpisodeData {
        meta: EpisodeMeta {
            shard: 0,
            key: String::new(),
            instruction: instruction.into(),
            task: task.into(),
            length: act.len() / 2,
            success: true,
        },
        observations: Observations::State(obs),
        actions: act,
    }
}

/// Writes a synthetic dataset of 2-d point episodes (2-d states, 2-d actions in [−1, 1]).
pub fn write_points(dir: &Path, eps: Vec<EpisodeData>) {
    let obs = ObservationSpec {
        kind: ObservationKind::State,
        shape: vec![2],
        dtype: Dtype::Float32,
    };
    let act = ActionSpec {
        shape: vec![2],
        dtype: Dtype::Float32,
        low: vec![-1.0, -1.0],
        high: vec![1.0, 1.0],
    };
    dataset::write(dir, "synthetic", obs, act, eps).expect("writing the synthetic dataset");
}

/// A config small enough to train in seconds.
pub const TINY_CONFIG: &str = r#"{
  "model": {
    "horizon": 4, "replan_every": 3,
    "skill_predictor": {"dim": 32, "heads": 4, "mlp_dim": 64, "context": 4, "skill_dim": 32, "dropout": 0.0},
    "vq": {"num_codes": 8, "code_dim": 8},
    "unet": {"dim": 32, "dim_mults": [1, 2], "groups": 8},
    "diffusion": {"schedule": {"timesteps": 20}, "sampler": {"kind": "ddim", "steps": 10}},
    "inverse_dynamics": {"hidden_dim": 64}
  },
  "training": {"steps": 600, "batch_size": 32, "lr": 1e-3, "warmup_steps": 20, "ema_start": 300,
               "checkpoint_every": 0, "log_every": 100, "seed": 3}
}"#;
