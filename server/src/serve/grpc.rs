//! The `skilldiffuser.v1.Policy` service. Handlers are thin: admit, validate (`convert`),
//! hand the step to the batcher, convert the reply back. Every failure is counted by code.

use super::Limits;
use super::backend::{Backend, ModelInfo, PlanJob, Readiness};
use super::batcher::{Batcher, Queued};
use super::convert;
use super::episodes::{EpisodeKey, EpisodeStore, IfLive};
use super::error::ServeError;
use super::metrics::Metrics;
use super::owner::Owner;
use super::pb;
use crate::policy::StepInput;
use crate::policy::language::InstructionEmbedding;
use std::pin::Pin;
use std::sync::Arc;
use std::time::Instant;
use tokio::sync::{Semaphore, oneshot};
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};
use tracing::Instrument;

/// Everything the handlers share.
#[derive(Clone)]
pub struct PolicyService {
    /// The model thread.
    pub backend: Backend,
    /// The batcher in front of it.
    pub batcher: Batcher,
    /// The served model, once loaded.
    pub ready: Readiness,
    /// Live episodes.
    pub episodes: Arc<EpisodeStore>,
    /// Admission control: one permit per request in flight (`limits.max_in_flight`).
    pub permits: Arc<Semaphore>,
    /// Request limits (enforced here, published in `GetPolicyInfo`).
    pub limits: Limits,
    /// Metrics.
    pub metrics: Arc<Metrics>,
}

impl PolicyService {
    fn info(&self) -> Result<Arc<ModelInfo>, ServeError> {
        match &*self.ready.borrow() {
            Some(Ok(info)) => Ok(info.clone()),
            _ => Err(ServeError::NotReady),
        }
    }

    fn admit(&self) -> Result<tokio::sync::OwnedSemaphorePermit, ServeError> {
        self.permits
            .clone()
            .try_acquire_owned()
            .map_err(|_| ServeError::Overloaded(self.limits.max_in_flight))
    }

    /// Records the outcome of an RPC.
    fn finish<T>(
        &self,
        rpc: &str,
        start: Instant,
        r: Result<T, ServeError>,
    ) -> Result<Response<T>, Status> {
        self.metrics
            .rpc_seconds
            .with_label_values(&[rpc])
            .observe(start.elapsed().as_secs_f64());
        self.metrics.active_episodes.set(self.episodes.len() as i64);
        r.map(Response::new).map_err(|e| {
            self.metrics
                .errors
                .with_label_values(&[&format!("{:?}", e.code())])
                .inc();
            if let ServeError::Internal(msg) = &e {
                tracing::error!(rpc, error = %msg, "internal error");
            }
            e.into()
        })
    }

    /// Encodes an instruction on the model thread and publishes the cache's size.
    async fn encode(&self, text: &str) -> Result<Arc<InstructionEmbedding>, ServeError> {
        let (emb, cache) = self.backend.encode(text).await?;
        self.metrics.record_instruction_cache(cache);
        Ok(emb)
    }

    /// Starts an episode of `owner`'s; returns it with its generation (what a stream owns).
    async fn start(
        &self,
        owner: Owner,
        req: pb::StartEpisodeRequest,
        if_live: IfLive,
    ) -> Result<(pb::StartEpisodeResponse, u64), ServeError> {
        self.info()?;
        let text = convert::instruction(&req.instruction, &self.limits, "instruction")?;
        let id = if req.episode_id.is_empty() {
            new_id()?
        } else {
            convert::episode_id(&req.episode_id)?
        };
        let seed = req.seed.unwrap_or_else(random_seed);
        let emb = self.encode(&text).await?;
        let key = EpisodeKey::new(owner, id);
        let generation = self.episodes.start(&key, text, emb, seed, if_live)?;
        let resp = pb::StartEpisodeResponse {
            episode_id: key.id,
            seed,
        };
        Ok((resp, generation))
    }

    /// One step of `owner`'s episode `req.episode_id`; a stream passes the generation it started
    /// (`own`), so that it never steps an episode someone else restarted under its id.
    async fn step(
        &self,
        owner: Owner,
        req: pb::PlanRequest,
        own: Option<u64>,
        started: Instant,
    ) -> Result<pb::PlanResponse, ServeError> {
        let info = self.info()?;
        let _permit = self.admit()?;
        convert::message_size(prost::Message::encoded_len(&req), &self.limits)?;
        let id = convert::episode_id(&req.episode_id)?;
        let observation = convert::observation(req.observation.as_ref(), &info)?;
        let sampler = convert::sampler(
            req.sampler.as_ref(),
            info.model.diffusion.schedule.timesteps,
        )?
        .unwrap_or(info.model.diffusion.sampler);
        let co = self
            .episodes
            .checkout(&EpisodeKey::new(owner, id.clone()))?;
        if own.is_some_and(|g| g != co.generation) {
            return Err(ServeError::EpisodeSuperseded(id, "restarted"));
        }
        if let Some(state) = &co.state {
            tracing::Span::current().record("step", state.step);
        }
        let new_instruction =
            if req.instruction.is_empty() || req.instruction.trim() == co.instruction {
                None
            } else {
                let text = convert::instruction(&req.instruction, &self.limits, "instruction")?;
                let emb = self.encode(&text).await?;
                Some((text, emb))
            };
        let mut episode = co
            .state
            .clone()
            .expect("checked out with its state: this is a bug");
        if let Some(seed) = req.seed {
            episode.reseed(seed);
        }
        let instruction = new_instruction
            .as_ref()
            .map_or_else(|| co.embedding.clone(), |(_, e)| e.clone());
        let (reply, rx) = oneshot::channel();
        let input = StepInput {
            episode,
            observation,
            instruction,
            force_replan: req.force_replan || new_instruction.is_some(),
        };
        self.batcher.submit(Queued {
            sampler,
            job: PlanJob {
                input,
                enqueued: Instant::now(),
                reply,
            },
        })?;
        let done = rx
            .await
            .map_err(|_| ServeError::Internal("the model dropped the step".into()))??;
        self.metrics.record_step(&done);
        let seed = done.output.episode.seed;
        let resp =
            convert::plan_response(&id, &done, &info, seed, started.elapsed().as_nanos() as u64);
        // Validation keeps inputs within reach of the training range, so this is a bug if it
        // fires; the check keeps an infinite or NaN action from ever reaching a robot.
        if !convert::all_finite(&resp) {
            return Err(ServeError::Internal(
                "the planner produced a non-finite value: this is a bug".into(),
            ));
        }
        co.commit(done.output.episode, new_instruction)?;
        Ok(resp)
    }
}

/// The span every log line of one RPC carries: its name, the episode and (once known) the step.
/// (The id is not validated yet: at most as many characters as a valid one are logged.)
fn rpc_span(rpc: &'static str, episode: &str) -> tracing::Span {
    let episode: String = episode.chars().take(128).collect();
    tracing::info_span!("rpc", rpc, episode, step = tracing::field::Empty)
}

/// A seed from the OS random source (time-based if it fails: a seed need not be secret).
fn random_seed() -> u64 {
    getrandom::u64().unwrap_or_else(|_| {
        let t = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap_or_default();
        let mut r =
            crate::policy::rng::Rng::new(t.as_nanos() as u64 ^ u64::from(std::process::id()));
        r.next_u64()
    })
}

/// An unguessable episode id: 128 bits from the OS random source (`ep-` and 32 hex digits).
/// Ids are how calls name episodes, so one that could be guessed from the time or from other ids
/// would let a caller step or end episodes that are not its own wherever ownership is off.
fn new_id() -> Result<String, ServeError> {
    let mut bytes = [0u8; 16];
    getrandom::fill(&mut bytes)
        .map_err(|e| ServeError::Internal(format!("the OS random source failed: {e}")))?;
    Ok(format!("ep-{:032x}", u128::from_be_bytes(bytes)))
}

type PlanStreamOut = Pin<Box<dyn Stream<Item = Result<pb::PlanResponse, Status>> + Send + 'static>>;

#[tonic::async_trait]
impl pb::policy_server::Policy for PolicyService {
    async fn get_policy_info(
        &self,
        _: Request<pb::GetPolicyInfoRequest>,
    ) -> Result<Response<pb::PolicyInfo>, Status> {
        let start = Instant::now();
        let r = self
            .info()
            .map(|info| convert::policy_info(&info, &self.limits));
        self.finish("GetPolicyInfo", start, r)
    }

    async fn start_episode(
        &self,
        req: Request<pb::StartEpisodeRequest>,
    ) -> Result<Response<pb::StartEpisodeResponse>, Status> {
        let start = Instant::now();
        let owner = Owner::of_request(&req);
        let req = req.into_inner();
        let span = rpc_span("StartEpisode", &req.episode_id);
        let r = self
            .start(owner, req, IfLive::Restart)
            .instrument(span)
            .await
            .map(|(resp, _)| resp);
        self.finish("StartEpisode", start, r)
    }

    async fn end_episode(
        &self,
        req: Request<pb::EndEpisodeRequest>,
    ) -> Result<Response<pb::EndEpisodeResponse>, Status> {
        let start = Instant::now();
        let owner = Owner::of_request(&req);
        let r = convert::episode_id(&req.into_inner().episode_id)
            .and_then(|id| self.episodes.end(&EpisodeKey::new(owner, id)))
            .map(|steps| pb::EndEpisodeResponse { steps });
        self.finish("EndEpisode", start, r)
    }

    async fn plan(
        &self,
        req: Request<pb::PlanRequest>,
    ) -> Result<Response<pb::PlanResponse>, Status> {
        let start = Instant::now();
        let owner = Owner::of_request(&req);
        let req = req.into_inner();
        let span = rpc_span("Plan", &req.episode_id);
        let r = self.step(owner, req, None, start).instrument(span).await;
        self.finish("Plan", start, r)
    }

    type PlanStreamStream = PlanStreamOut;

    async fn plan_stream(
        &self,
        req: Request<Streaming<pb::PlanRequest>>,
    ) -> Result<Response<PlanStreamOut>, Status> {
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        let owner = Owner::of_request(&req);
        tokio::spawn(self.clone().run_stream(owner, req.into_inner(), tx));
        Ok(Response::new(Box::pin(
            tokio_stream::wrappers::ReceiverStream::new(rx),
        )))
    }
}

/// Where a stream's replies go.
type Replies = tokio::sync::mpsc::Sender<Result<pb::PlanResponse, Status>>;

impl PolicyService {
    /// One task per stream: requests are taken in order and each reply is sent before the next
    /// request is read, so replies come back in order. The first failure, of a step or of a
    /// message that cannot be read, is the stream's final status (gRPC ends a stream with its
    /// first error), so the task stops there. The episode lives as long as the stream, and is
    /// `owner`'s, as a unary call's would be.
    async fn run_stream(self, owner: Owner, mut inbound: Streaming<pb::PlanRequest>, tx: Replies) {
        let mut own: Option<(EpisodeKey, u64)> = None;
        while let Some(msg) = inbound.next().await {
            let start = Instant::now();
            let r = match msg {
                Ok(msg) => self.stream_step(&owner, msg, &mut own, start).await,
                Err(status) => Err(ServeError::Request(super::call::request_status(status))),
            };
            let failed = r.is_err();
            let reply = self
                .finish("PlanStream", start, r)
                .map(Response::into_inner);
            if tx.send(reply).await.is_err() || failed {
                break;
            }
        }
        if let Some((key, generation)) = own {
            self.episodes.end_generation(&key, generation);
            self.metrics.active_episodes.set(self.episodes.len() as i64);
        }
    }

    /// One message of a stream: the first starts the stream's own episode (never one that is
    /// live: a stream must not restart, nor at its end delete, an episode it did not start).
    async fn stream_step(
        &self,
        owner: &Owner,
        mut msg: pb::PlanRequest,
        own: &mut Option<(EpisodeKey, u64)>,
        start: Instant,
    ) -> Result<pb::PlanResponse, ServeError> {
        let generation = match own {
            Some((key, generation)) => {
                msg.episode_id = key.id.clone();
                *generation
            }
            None => {
                let req = pb::StartEpisodeRequest {
                    episode_id: msg.episode_id.clone(),
                    instruction: msg.instruction.clone(),
                    seed: msg.seed,
                };
                let (started, generation) = self
                    .start(owner.clone(), req, IfLive::Refuse)
                    .instrument(rpc_span("PlanStream", &msg.episode_id))
                    .await?;
                msg.episode_id = started.episode_id.clone();
                msg.seed = None;
                *own = Some((
                    EpisodeKey::new(owner.clone(), started.episode_id),
                    generation,
                ));
                generation
            }
        };
        let span = rpc_span("PlanStream", &msg.episode_id);
        self.step(owner.clone(), msg, Some(generation), start)
            .instrument(span)
            .await
    }
}

#[cfg(test)]
mod tests;
