//! The training loop behind `skilldiffuser train`.
//!
//! The step itself (two optimisers, the EMA) is `step.rs`.
//! An EMA copy of the U-Net is what the planner samples with. Everything random draws from the
//! seeded generator, so the same data, config and seed give the same losses.

use super::adamw::AdamW;
use super::batches::{InstructionTable, LatentData, LatentEpisode};
use super::config::{TrainConfig, TrainFile, check_against_data};
use super::dataset::Dataset;
use super::latents::encode_episodes;
use super::progress::Progress;
use super::snapshot::{CheckpointMeta, keep_checkpoint, load_resume, save_all, training_dir};
pub use super::step::StepLosses;
use super::step::{optimisers, train_step, update_ema, workers};
use crate::policy::ModelConfig;
use crate::policy::checkpoint;
use crate::policy::encoders::efficientnet;
use crate::policy::language::LanguageEncoder;
use crate::policy::model::{SkillDiffuser, UnetWeights, names};
use crate::policy::normalizer::Limits;
use crate::policy::params::ParamStore;
use crate::policy::rng::Rng;
use crate::policy::spec::DataSpec;
use anyhow::{Context, bail};
use candle_core::{Device, Tensor};
use std::collections::HashMap;
use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

/// What to train.
#[derive(Debug, Clone)]
pub struct TrainJob {
    /// Dataset directory.
    pub data: PathBuf,
    /// Config file (`None`: defaults, shaped by the data).
    pub config: Option<PathBuf>,
    /// Checkpoint directory to write.
    pub out: PathBuf,
    /// Continue from the checkpoint in `out`.
    pub resume: bool,
    /// Override `training.steps`.
    pub steps: Option<u64>,
    /// Override `training.threads`.
    pub threads: Option<usize>,
    /// No progress bar or log lines on stderr.
    pub quiet: bool,
    /// EfficientNet-Lite0 weights for image models (`None`: where scripts/setup-encoder.sh
    /// installs them).
    pub image_encoder: Option<PathBuf>,
}

/// What a finished training run reports.
#[derive(Debug, Clone)]
pub struct TrainSummary {
    /// Steps taken in total.
    pub steps: u64,
    /// Wall time of this run.
    pub seconds: f64,
    /// The last step's losses.
    pub last: StepLosses,
}

/// Runs a training job to completion, writing checkpoints into `job.out`.
pub fn train(job: &TrainJob, encoder: &LanguageEncoder) -> anyhow::Result<TrainSummary> {
    let ds = Dataset::open(&job.data)?;
    let spec = ds.manifest.spec();
    let (model_cfg, tcfg) = configs(job, &spec, encoder)?;
    let store = ParamStore::new(tcfg.seed);
    let (data, instructions) = prepare_data(job, encoder, &ds, &model_cfg, &tcfg, &store)?;
    let model = SkillDiffuser::new(store.var_builder(), &model_cfg, UnetWeights::Trained)?;
    for (name, var) in store.vars_with_prefix(&[&names::all_of(names::UNET)]) {
        store.insert(&names::ema_of(&name), var.as_tensor())?;
    }
    let (main_opt, inv_opt) = optimisers(&store, &tcfg)?;
    let mut run = Run {
        main_opt,
        inv_opt,
        rng: Rng::new(tcfg.seed ^ 0x5EED),
        step: 0,
    };
    if job.resume {
        let resumed = load_resume(&job.out, &store, &mut run.main_opt, &mut run.inv_opt)?;
        (run.step, run.rng) = resumed;
    }
    std::fs::create_dir_all(training_dir(&job.out))?;
    let meta = CheckpointMeta {
        model: &model_cfg,
        training: &tcfg,
        spec: &spec,
        fingerprint: ds.fingerprint(),
        encoder,
        instructions: &instructions,
    };
    run.run(job, &meta, &model, &data, &store)
}

/// The model and training configs: the checkpoint's on `--resume`, else the config file's
/// (defaults shaped by the data); `--steps` and `--threads` override.
fn configs(
    job: &TrainJob,
    spec: &DataSpec,
    encoder: &LanguageEncoder,
) -> anyhow::Result<(ModelConfig, TrainConfig)> {
    let (model_cfg, mut tcfg) = if job.resume {
        let ck =
            checkpoint::read_config(&job.out).context("--resume needs a checkpoint in --out")?;
        check_against_data(&ck.model, spec)?;
        (
            ck.model,
            serde_json::from_value::<TrainConfig>(ck.provenance.training)
                .context("checkpoint training config")?,
        )
    } else {
        let f = TrainFile::load(job.config.as_deref(), spec)?;
        (f.model, f.training)
    };
    if let Some(s) = job.steps {
        tcfg.steps = s;
    }
    if let Some(t) = job.threads {
        tcfg.threads = t;
    }
    tcfg.validate()?;
    if encoder.hidden_size() != model_cfg.language.hidden_size {
        bail!(
            "language encoder width {} ≠ model.language.hidden_size {}",
            encoder.hidden_size(),
            model_cfg.language.hidden_size
        );
    }
    if encoder.max_tokens() != model_cfg.language.max_tokens {
        bail!(
            "language encoder truncates at {} tokens, model.language.max_tokens is {} \
             (load the encoder with the model's limit: train::model_config)",
            encoder.max_tokens(),
            model_cfg.language.max_tokens
        );
    }
    Ok((model_cfg, tcfg))
}

/// The model config a job will train (the checkpoint's on `--resume`, else the config file's
/// shaped by the dataset), e.g. to load the language encoder with its `max_tokens`.
pub fn model_config(job: &TrainJob) -> anyhow::Result<ModelConfig> {
    let spec = Dataset::open(&job.data)?.manifest.spec();
    Ok(if job.resume {
        checkpoint::read_config(&job.out)
            .context("--resume needs a checkpoint in --out")?
            .model
    } else {
        TrainFile::load(job.config.as_deref(), &spec)?.model
    })
}

/// The chosen episodes as normalised latents and actions, with their instruction table; stores
/// the latent, action and displacement limits in `store` (the model reads them when built).
fn prepare_data(
    job: &TrainJob,
    encoder: &LanguageEncoder,
    ds: &Dataset,
    model_cfg: &ModelConfig,
    tcfg: &TrainConfig,
    store: &ParamStore,
) -> anyhow::Result<(LatentData, Vec<String>)> {
    let chosen: Vec<usize> = (0..ds.manifest.episodes.len())
        .filter(|&i| tcfg.include_failed || ds.manifest.episodes[i].success)
        .collect();
    if chosen.is_empty() {
        bail!(
            "dataset {} has no successful episodes (set training.include_failed to use failed ones)",
            job.data.display()
        );
    }
    let (instructions, index) = distinct_instructions(ds, &chosen);
    let table = instruction_table(encoder, &instructions, tcfg.threads)?;
    if model_cfg.skill_predictor.standardise_language {
        table
            .language_spread()?
            .store_into(store, names::LANGUAGE_SPREAD)?;
    }
    let pretrained = job
        .image_encoder
        .clone()
        .unwrap_or_else(efficientnet::default_path);
    let latents = encode_episodes(ds, &chosen, model_cfg, store, &pretrained, tcfg, job.quiet)?;
    let raw: Vec<(Vec<f32>, Vec<f32>)> = latents
        .into_iter()
        .zip(&chosen)
        .map(|(l, &i)| Ok((l, ds.actions(i)?)))
        .collect::<anyhow::Result<_>>()?;
    let (d, a) = (model_cfg.observation.latent_dim(), model_cfg.action_dim);
    let latent_limits = Limits::fit(raw.iter().flat_map(|(l, _)| l.chunks(d)), d);
    let action_limits = Limits::fit(raw.iter().flat_map(|(_, x)| x.chunks(a)), a);
    latent_limits.store_into(store, names::LATENT_LIMITS)?;
    action_limits.store_into(store, names::ACTION_LIMITS)?;
    let episodes = chosen
        .iter()
        .zip(raw)
        .map(|(&i, (l, x))| LatentEpisode {
            latents: latent_limits.normalize(&l),
            actions: action_limits.normalize(&x),
            instruction: index[ds.manifest.episodes[i].instruction.as_str()],
            length: ds.manifest.episodes[i].length,
        })
        .collect();
    let mut data = LatentData::new(episodes, table, d, a);
    if data.transitions() == 0 {
        bail!(
            "dataset {} has no episode with at least 2 steps",
            job.data.display()
        );
    }
    // The displacement scale is measured on the normalised latents, so it comes last.
    data.delta_scale = data.displacement_scale(model_cfg.horizon);
    Limits {
        lo: data.delta_scale.iter().map(|m| -m).collect(),
        hi: data.delta_scale.clone(),
    }
    .store_into(store, names::DELTA_LIMITS)?;
    Ok((data, instructions))
}

/// The optimisers and generator of a run, and how far it has come.
struct Run {
    main_opt: AdamW,
    inv_opt: AdamW,
    rng: Rng,
    step: u64,
}

impl Run {
    /// Trains up to `training.steps`, logging, updating the EMA and saving as configured.
    fn run(
        &mut self,
        job: &TrainJob,
        meta: &CheckpointMeta,
        model: &SkillDiffuser,
        data: &LatentData,
        store: &ParamStore,
    ) -> anyhow::Result<TrainSummary> {
        let tcfg = meta.training;
        let mut log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(training_dir(&job.out).join("log.jsonl"))?;
        let progress = Progress::new(tcfg.steps, self.step, job.quiet);
        let started = Instant::now();
        let mut last = StepLosses::default();
        while self.step < tcfg.steps {
            let (main_scale, inverse_scale) = tcfg.lr_scales(self.step);
            self.main_opt.params.lr = tcfg.lr * main_scale;
            self.inv_opt.params.lr = tcfg.inverse_lr * inverse_scale;
            last = train_step(
                model,
                data,
                tcfg,
                &mut self.main_opt,
                &mut self.inv_opt,
                &mut self.rng,
            )?;
            self.step += 1;
            let (step, end) = (self.step, self.step == tcfg.steps);
            if step.is_multiple_of(tcfg.ema_every) || end {
                let decay = if step < tcfg.ema_start {
                    0.0
                } else {
                    tcfg.ema_decay
                };
                update_ema(store, decay)?;
            }
            if step.is_multiple_of(tcfg.log_every) || end {
                let line = serde_json::json!({"step": step, "loss_diffusion": last.diffusion,
                    "loss_commitment": last.commitment, "loss_inverse": last.inverse,
                    "codes_used": last.codes_used, "lr": self.main_opt.params.lr,
                    "elapsed_s": started.elapsed().as_secs_f64()});
                writeln!(log, "{line}")?;
                progress.log(step, &last);
            }
            progress.tick(step, &last);
            if (tcfg.checkpoint_every > 0 && step.is_multiple_of(tcfg.checkpoint_every)) || end {
                save_all(
                    &job.out,
                    meta,
                    store,
                    &self.main_opt,
                    &self.inv_opt,
                    step,
                    &self.rng,
                )?;
                if tcfg.keep_checkpoints {
                    keep_checkpoint(&job.out, step)?;
                }
            }
        }
        progress.finish();
        Ok(TrainSummary {
            steps: self.step,
            seconds: started.elapsed().as_secs_f64(),
            last,
        })
    }
}

/// Distinct instructions of the chosen episodes in first-seen order (varied phrasings give ~10k
/// of them), and each one's index.
fn distinct_instructions<'a>(
    ds: &'a Dataset,
    chosen: &[usize],
) -> (Vec<String>, HashMap<&'a str, usize>) {
    let mut instructions: Vec<String> = Vec::new();
    let mut index: HashMap<&str, usize> = HashMap::new();
    for &i in chosen {
        let s = ds.manifest.episodes[i].instruction.as_str();
        index.entry(s).or_insert_with(|| {
            instructions.push(s.to_owned());
            instructions.len() - 1
        });
    }
    (instructions, index)
}

/// Every instruction's token embeddings, encoded one by one as `serve` encodes them (the same
/// bits), on the training threads: with thousands of phrasings this was most of a short run.
fn instruction_table(
    encoder: &LanguageEncoder,
    instructions: &[String],
    threads: usize,
) -> anyhow::Result<InstructionTable> {
    use rayon::prelude::*;
    let embs = workers(threads)?.install(|| {
        instructions
            .par_iter()
            .map(|s| encoder.encode(s))
            .collect::<anyhow::Result<Vec<_>>>()
    })?;
    let l = embs
        .iter()
        .map(|e| e.tokens.dim(0))
        .collect::<candle_core::Result<Vec<_>>>()?
        .into_iter()
        .max()
        .unwrap_or(1);
    let mut tokens = Vec::new();
    let mut mask = Vec::new();
    for e in &embs {
        let n = e.tokens.dim(0)?;
        tokens.push(e.tokens.pad_with_zeros(0, 0, l - n)?);
        mask.extend((0..l).map(|i| u32::from(i < n)));
    }
    Ok(InstructionTable {
        tokens: Tensor::stack(&tokens, 0)?,
        mask: Tensor::from_vec(mask, (embs.len(), l), &Device::Cpu)?,
    })
}
