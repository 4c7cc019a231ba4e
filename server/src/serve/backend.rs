//! The model's own thread: it owns the checkpoint and the language encoder and runs every
//! forward pass; async code talks to it through a cheap, cloneable [`Backend`] handle.
//!
//! Why a thread and not `spawn_blocking`: candle work is long, CPU-bound and wants one core; a
//! dedicated thread keeps it off the async runtime's workers and makes "one batch at a time" a
//! property of the design instead of a lock. Commands carry a `oneshot` for the reply.

use super::error::ServeError;
use crate::policy::ModelConfig;
use crate::policy::checkpoint::{self, LoadedModel};
use crate::policy::grounding::Grounding;
use crate::policy::language::{CacheStats, InstructionEmbedding, LanguageEncoder};
use crate::policy::packed::WeightPrecision;
use crate::policy::planner::{StageTimes, StepInput, StepOutput, plan_step};
use crate::policy::{EpisodeState, Observation, Sampler};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;
use tokio::sync::{mpsc, oneshot, watch};

/// What identifies and describes the served model, known once it has loaded.
#[derive(Clone)]
pub struct ModelInfo {
    /// The served model's config (the checkpoint's, with `--sampler` applied).
    pub model: ModelConfig,
    /// Where the checkpoint came from.
    pub provenance: checkpoint::Provenance,
    /// sha256 of model.safetensors.
    pub sha256: String,
    /// The checkpoint directory's name.
    pub model_id: String,
    /// Tokens per instruction, at most.
    pub max_tokens: usize,
    /// Precision of the planning U-Net's weights.
    pub weights: WeightPrecision,
    /// A state model's training range per dimension (the latent normaliser's limits: a state
    /// model's latent is its state), which requests are checked against; `None` for images.
    pub state_range: Option<crate::policy::normalizer::Limits>,
}

/// One episode step waiting for the model.
pub struct PlanJob {
    /// The planner input.
    pub input: StepInput,
    /// When it was queued.
    pub enqueued: Instant,
    /// Where the result goes.
    pub reply: oneshot::Sender<Result<PlanDone, ServeError>>,
}

/// A computed step.
pub struct PlanDone {
    /// The planner's output.
    pub output: StepOutput,
    /// Stage times of the batch it ran in.
    pub stages: StageTimes,
    /// Time between queueing and the batch starting.
    pub queue_ns: u64,
    /// Episodes in that batch.
    pub batch_size: usize,
}

enum Command {
    Encode {
        text: String,
        reply: oneshot::Sender<Result<Encoded, ServeError>>,
    },
    Plan {
        sampler: Sampler,
        jobs: Vec<PlanJob>,
        /// Fired when the batch is done.
        done: oneshot::Sender<()>,
    },
}

/// An encoded instruction, with what the instruction cache holds after it.
type Encoded = (Arc<InstructionEmbedding>, CacheStats);

/// The model's readiness: `None` while loading, then its info or the load error.
pub type Readiness = watch::Receiver<Option<Result<Arc<ModelInfo>, String>>>;

/// The handle async code holds.
#[derive(Clone)]
pub struct Backend {
    tx: mpsc::Sender<Command>,
}

/// Where the model comes from.
#[derive(Debug, Clone)]
pub struct BackendConfig {
    /// Checkpoint directory.
    pub checkpoint: PathBuf,
    /// Language encoder directory.
    pub language_encoder: PathBuf,
    /// Warm-up plans to run before reporting ready.
    pub warmup_runs: usize,
    /// Precision of the planning U-Net's packed weights.
    pub weights: WeightPrecision,
    /// Default sampler instead of the checkpoint's.
    pub sampler: Option<crate::policy::Sampler>,
    /// Budget of the instruction-embedding cache, in bytes.
    pub instruction_cache_bytes: usize,
}

impl Backend {
    /// Starts the thread. It loads the model, runs the warm-up, then publishes the model's info
    /// on the returned watch (`Some(Ok)`), or the load error (`Some(Err)`).
    pub fn spawn(cfg: BackendConfig) -> (Self, Readiness) {
        let (tx, mut rx) = mpsc::channel::<Command>(16);
        let (ready_tx, ready_rx) = watch::channel(None);
        std::thread::Builder::new()
            .name("skilldiffuser-model".into())
            .spawn(move || {
                let (loaded, instructions, info) = match load(&cfg) {
                    Ok(x) => x,
                    Err(e) => {
                        let _ = ready_tx.send(Some(Err(format!("{e:#}"))));
                        return;
                    }
                };
                let _ = ready_tx.send(Some(Ok(Arc::new(info))));
                while let Some(cmd) = rx.blocking_recv() {
                    match cmd {
                        Command::Encode { text, reply } => {
                            let r = instructions
                                .encode(&text)
                                .map(|e| (e, instructions.encoder.cache_stats()));
                            let _ = reply.send(r);
                        }
                        Command::Plan {
                            sampler,
                            jobs,
                            done,
                        } => {
                            run_batch(&loaded, sampler, jobs);
                            let _ = done.send(());
                        }
                    }
                }
            })
            .expect("spawning the model thread");
        (Self { tx }, ready_rx)
    }

    /// Encodes an instruction (cached on the model thread); with the cache's size after it.
    pub async fn encode(&self, text: &str) -> Result<Encoded, ServeError> {
        let (reply, rx) = oneshot::channel();
        self.tx
            .send(Command::Encode {
                text: text.to_owned(),
                reply,
            })
            .await
            .map_err(|_| ServeError::NotReady)?;
        rx.await
            .map_err(|_| ServeError::Internal("the model thread stopped".into()))?
    }
}

/// The language side of the model thread: the encoder and, when the checkpoint asks for it,
/// the grounding of unseen instructions.
struct Instructions {
    encoder: LanguageEncoder,
    grounding: Option<Grounding>,
}

impl Instructions {
    /// The embedding to plan `text` with (checked against the token limit first).
    fn encode(&self, text: &str) -> Result<Arc<InstructionEmbedding>, ServeError> {
        let n = self.encoder.token_count(text)?;
        if n > self.encoder.max_tokens() {
            return Err(ServeError::invalid(
                "instruction",
                format!(
                    "{n} tokens, at most {} are allowed",
                    self.encoder.max_tokens()
                ),
            ));
        }
        let emb = self.encoder.encode(text)?;
        let Some(grounding) = &self.grounding else {
            return Ok(emb);
        };
        // Parts of a composition are encoded through the cache like any instruction.
        let target = grounding.ground(text, |t| {
            Ok(if t == text {
                emb.pooled.clone()
            } else {
                self.encoder.encode(t)?.pooled.clone()
            })
        })?;
        if target == text {
            return Ok(emb);
        }
        tracing::debug!(
            instruction = text,
            grounded = target,
            "instruction grounded"
        );
        Ok(self.encoder.encode(&target)?)
    }
}

fn load(cfg: &BackendConfig) -> anyhow::Result<(LoadedModel, Instructions, ModelInfo)> {
    let mut loaded = checkpoint::load(&cfg.checkpoint)?;
    loaded.model.freeze_unet(cfg.weights)?;
    if let Some(sampler) = cfg.sampler {
        loaded.model.cfg.diffusion.sampler = sampler;
    }
    let max_tokens = loaded.model.cfg.language.max_tokens;
    let encoder = LanguageEncoder::load(&cfg.language_encoder, max_tokens)?
        .with_cache_bytes(cfg.instruction_cache_bytes);
    let want = &loaded.provenance.language_encoder;
    if want.sha256 != encoder.sha256() {
        anyhow::bail!(
            "the checkpoint was trained with language encoder {} (sha256 {}), but {} holds sha256 {}",
            want.name,
            want.sha256,
            cfg.language_encoder.display(),
            encoder.sha256()
        );
    }
    // Warm-up: real plans through every module, so the first request pays no first-touch cost
    // and a model that cannot plan never reports healthy.
    let emb = encoder.encode("warm up")?;
    let obs = match &loaded.model.cfg.observation {
        crate::policy::encoders::ObservationConfig::State { dim } => {
            Observation::State(vec![0.0; *dim])
        }
        crate::policy::encoders::ObservationConfig::Image(c) => Observation::Image {
            height: c.height,
            width: c.width,
            rgb: vec![0; c.height * c.width * 3],
        },
    };
    for i in 0..cfg.warmup_runs.max(1) {
        let input = StepInput {
            episode: EpisodeState::new(i as u64),
            observation: obs.clone(),
            instruction: emb.clone(),
            force_replan: true,
        };
        plan_step(
            &loaded.model,
            loaded.model.cfg.diffusion.sampler,
            vec![input],
        )?;
    }
    let model_id = cfg
        .checkpoint
        .file_name()
        .map_or_else(|| "model".into(), |n| n.to_string_lossy().into_owned());
    let state_range = match loaded.model.cfg.observation {
        crate::policy::encoders::ObservationConfig::State { .. } => {
            Some(loaded.model.latent_norm.limits()?)
        }
        crate::policy::encoders::ObservationConfig::Image(_) => None,
    };
    let info = ModelInfo {
        state_range,
        model: loaded.model.cfg.clone(),
        provenance: loaded.provenance.clone(),
        sha256: loaded.sha256.clone(),
        model_id,
        max_tokens,
        weights: cfg.weights,
    };
    let grounding = if loaded.model.cfg.language.ground_to_training {
        let training = &loaded.provenance.instructions;
        Some(Grounding::new(training, encoder.pooled_many(training)?))
    } else {
        None
    };
    let instructions = Instructions { encoder, grounding };
    Ok((loaded, instructions, info))
}

fn run_batch(loaded: &LoadedModel, sampler: Sampler, jobs: Vec<PlanJob>) {
    // A caller that went away while its job was queued is not computed.
    let jobs: Vec<PlanJob> = jobs.into_iter().filter(|j| !j.reply.is_closed()).collect();
    if jobs.is_empty() {
        return;
    }
    let start = Instant::now();
    let n = jobs.len();
    let (inputs, rest): (Vec<StepInput>, Vec<_>) = jobs
        .into_iter()
        .map(|j| (j.input, (j.enqueued, j.reply)))
        .unzip();
    match plan_step(&loaded.model, sampler, inputs) {
        Ok((outputs, stages)) => {
            for (output, (enqueued, reply)) in outputs.into_iter().zip(rest) {
                let queue_ns = start.saturating_duration_since(enqueued).as_nanos() as u64;
                let _ = reply.send(Ok(PlanDone {
                    output,
                    stages,
                    queue_ns,
                    batch_size: n,
                }));
            }
        }
        Err(e) => {
            tracing::error!(error = %e, "planner failed");
            for (_, reply) in rest {
                let _ = reply.send(Err(ServeError::Internal(format!("planner failed: {e}"))));
            }
        }
    }
}

/// What the batcher hands batches to: the model thread in the server, a fake in the batcher's
/// tests.
pub trait Planner: Clone + Send + Sync + 'static {
    /// Hands one batch (all with the same sampler) over; the receiver resolves when the batch
    /// is done (each job's result goes to its own `reply`).
    fn plan(
        &self,
        sampler: Sampler,
        jobs: Vec<PlanJob>,
    ) -> impl Future<Output = Result<oneshot::Receiver<()>, ServeError>> + Send;
}

impl Planner for Backend {
    async fn plan(
        &self,
        sampler: Sampler,
        jobs: Vec<PlanJob>,
    ) -> Result<oneshot::Receiver<()>, ServeError> {
        let (done, finished) = oneshot::channel();
        self.tx
            .send(Command::Plan {
                sampler,
                jobs,
                done,
            })
            .await
            .map_err(|_| ServeError::Internal("the model thread stopped".into()))?;
        Ok(finished)
    }
}
