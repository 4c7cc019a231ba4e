//! The `skilldiffuser.v1.Policy` service. Handlers are thin: admit, validate (`convert`),
//! hand the step to the batcher, convert the reply back. Every failure is counted by code.

use super::Limits;
use super::backend::{Backend, ModelInfo, PlanJob, Readiness};
use super::batcher::{Batcher, Queued};
use super::convert;
use super::episodes::EpisodeStore;
use super::error::ServeError;
use super::metrics::Metrics;
use super::pb;
use crate::policy::StepInput;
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

    async fn start(
        &self,
        req: pb::StartEpisodeRequest,
    ) -> Result<pb::StartEpisodeResponse, ServeError> {
        self.info()?;
        let text = convert::instruction(&req.instruction, &self.limits, "instruction")?;
        let id = if req.episode_id.is_empty() {
            new_id()
        } else {
            convert::episode_id(&req.episode_id)?
        };
        let seed = req.seed.unwrap_or_else(random_seed);
        let emb = self.backend.encode(&text).await?;
        self.episodes.start(&id, text, emb, seed)?;
        Ok(pb::StartEpisodeResponse {
            episode_id: id,
            seed,
        })
    }

    /// One step of episode `req.episode_id`.
    async fn step(
        &self,
        req: pb::PlanRequest,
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
        let co = self.episodes.checkout(&id)?;
        if let Some(state) = &co.state {
            tracing::Span::current().record("step", state.step);
        }
        let new_instruction =
            if req.instruction.is_empty() || req.instruction.trim() == co.instruction {
                None
            } else {
                let text = convert::instruction(&req.instruction, &self.limits, "instruction")?;
                let emb = self.backend.encode(&text).await?;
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
        co.commit(done.output.episode, new_instruction);
        Ok(resp)
    }
}

/// The span every log line of one RPC carries: its name, the episode and (once known) the step.
/// (The id is not validated yet: at most as many characters as a valid one are logged.)
fn rpc_span(rpc: &'static str, episode: &str) -> tracing::Span {
    let episode: String = episode.chars().take(128).collect();
    tracing::info_span!("rpc", rpc, episode, step = tracing::field::Empty)
}

fn random_seed() -> u64 {
    let t = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap_or_default();
    let mut r = crate::policy::rng::Rng::new(t.as_nanos() as u64 ^ u64::from(std::process::id()));
    r.next_u64()
}

fn new_id() -> String {
    format!("ep-{:016x}", random_seed())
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
        let req = req.into_inner();
        let span = rpc_span("StartEpisode", &req.episode_id);
        let r = self.start(req).instrument(span).await;
        self.finish("StartEpisode", start, r)
    }

    async fn end_episode(
        &self,
        req: Request<pb::EndEpisodeRequest>,
    ) -> Result<Response<pb::EndEpisodeResponse>, Status> {
        let start = Instant::now();
        let r = convert::episode_id(&req.into_inner().episode_id)
            .and_then(|id| self.episodes.end(&id))
            .map(|steps| pb::EndEpisodeResponse { steps });
        self.finish("EndEpisode", start, r)
    }

    async fn plan(
        &self,
        req: Request<pb::PlanRequest>,
    ) -> Result<Response<pb::PlanResponse>, Status> {
        let start = Instant::now();
        let req = req.into_inner();
        let span = rpc_span("Plan", &req.episode_id);
        let r = self.step(req, start).instrument(span).await;
        self.finish("Plan", start, r)
    }

    type PlanStreamStream = PlanStreamOut;

    async fn plan_stream(
        &self,
        req: Request<Streaming<pb::PlanRequest>>,
    ) -> Result<Response<PlanStreamOut>, Status> {
        let mut inbound = req.into_inner();
        let svc = self.clone();
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        // One task per stream: requests are taken in order and each reply is sent before the
        // next request is read, so replies come back in order. The episode lives as long as
        // the stream.
        tokio::spawn(async move {
            let mut episode: Option<String> = None;
            while let Some(msg) = inbound.next().await {
                let start = Instant::now();
                let Ok(mut msg) = msg else { break };
                if episode.is_none() {
                    let started = svc
                        .start(pb::StartEpisodeRequest {
                            episode_id: msg.episode_id.clone(),
                            instruction: msg.instruction.clone(),
                            seed: msg.seed,
                        })
                        .await;
                    match started {
                        Ok(s) => {
                            msg.episode_id = s.episode_id.clone();
                            msg.seed = None;
                            episode = Some(s.episode_id);
                        }
                        Err(e) => {
                            let _ = tx
                                .send(
                                    svc.finish::<pb::PlanResponse>("PlanStream", start, Err(e))
                                        .map(Response::into_inner),
                                )
                                .await;
                            break;
                        }
                    }
                } else {
                    msg.episode_id = episode.clone().expect("set above");
                }
                let span = rpc_span("PlanStream", &msg.episode_id);
                let r = svc.step(msg, start).instrument(span).await;
                let reply = svc.finish("PlanStream", start, r).map(Response::into_inner);
                if tx.send(reply).await.is_err() {
                    break;
                }
            }
            if let Some(id) = episode {
                let _ = svc.episodes.end(&id);
                svc.metrics.active_episodes.set(svc.episodes.len() as i64);
            }
        });
        Ok(Response::new(Box::pin(
            tokio_stream::wrappers::ReceiverStream::new(rx),
        )))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::serve::backend::BackendConfig;
    use std::time::Duration;

    /// A service whose model never loads (admission does not need one).
    fn service(max_in_flight: usize) -> PolicyService {
        let (backend, ready) = Backend::spawn(BackendConfig {
            checkpoint: "/nonexistent".into(),
            language_encoder: "/nonexistent".into(),
            warmup_runs: 0,
            weights: crate::policy::packed::WeightPrecision::F32,
            sampler: None,
        });
        let limits = Limits {
            max_episodes: 4,
            episode_ttl: Duration::from_secs(60),
            max_batch_size: 4,
            max_in_flight,
            max_instruction_bytes: 64,
            max_message_bytes: 1 << 20,
        };
        PolicyService {
            batcher: Batcher::spawn(backend.clone(), 4, Duration::ZERO),
            backend,
            ready,
            episodes: EpisodeStore::new(4, limits.episode_ttl, |_| {}),
            permits: Arc::new(Semaphore::new(max_in_flight)),
            limits,
            metrics: Metrics::new(),
        }
    }

    #[tokio::test]
    async fn requests_beyond_max_in_flight_get_resource_exhausted_until_one_finishes() {
        let svc = service(2);
        let a = svc.admit().unwrap();
        let _b = svc.admit().unwrap();
        let err = svc.admit().unwrap_err();
        assert!(matches!(err, ServeError::Overloaded(2)), "{err:?}");
        assert_eq!(Status::from(err).code(), tonic::Code::ResourceExhausted);
        drop(a);
        assert!(svc.admit().is_ok(), "a finished request frees its permit");
    }
}
