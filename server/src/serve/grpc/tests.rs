//! The handlers against a gated fake planner: admission, and EndEpisode / StartEpisode racing a
//! step that is with the model (held there, deterministically, until the test lets it finish).

use super::*;
use crate::policy::checkpoint::{EncoderIdentity, Provenance};
use crate::policy::encoders::ObservationConfig;
use crate::policy::normalizer::Limits as Range;
use crate::policy::planner::{StageTimes, StepOutput};
use crate::policy::spec::{ActionSpec, DataSpec, Dtype, ObservationKind, ObservationSpec};
use crate::policy::{ModelConfig, Sampler};
use crate::serve::backend::{BackendConfig, PlanDone, Planner};
use pb::policy_server::Policy;
use std::time::Duration;
use tokio::sync::{Semaphore as Gate, mpsc};
use tonic::Code;

/// A planner that tells the test when a batch arrives and finishes it only when the test adds
/// a permit to its gate; each step advances its episode by one and returns zeros.
#[derive(Clone)]
struct GatedPlanner {
    gate: Arc<Gate>,
    arrived: mpsc::UnboundedSender<usize>,
}

impl Planner for GatedPlanner {
    async fn plan(
        &self,
        _: Sampler,
        jobs: Vec<PlanJob>,
    ) -> Result<oneshot::Receiver<()>, ServeError> {
        let _ = self.arrived.send(jobs.len());
        let (done, finished) = oneshot::channel();
        let gate = self.gate.clone();
        tokio::spawn(async move {
            gate.acquire().await.expect("gate open").forget();
            for job in jobs {
                let mut episode = job.input.episode;
                episode.step += 1;
                let output = StepOutput {
                    episode,
                    skill: 0,
                    replanned: true,
                    plan: vec![0.0; 2],
                    action: vec![0.0; 2],
                };
                let _ = job.reply.send(Ok(PlanDone {
                    output,
                    stages: StageTimes::default(),
                    queue_ns: 0,
                    batch_size: 1,
                }));
            }
            let _ = done.send(());
        });
        Ok(finished)
    }
}

/// A 2-d state model, as the handlers see it.
fn model_info() -> ModelInfo {
    let model = ModelConfig {
        observation: ObservationConfig::State { dim: 2 },
        action_dim: 2,
        action_low: vec![-1.0; 2],
        action_high: vec![1.0; 2],
        ..ModelConfig::default()
    };
    let observation = ObservationSpec {
        kind: ObservationKind::State,
        shape: vec![2],
        dtype: Dtype::Float32,
    };
    let action = ActionSpec {
        shape: vec![2],
        dtype: Dtype::Float32,
        low: vec![-1.0; 2],
        high: vec![1.0; 2],
    };
    let provenance = Provenance {
        training: serde_json::Value::Null,
        data: DataSpec {
            suite: "fake".into(),
            observation,
            action,
        },
        dataset_fingerprint: String::new(),
        code_revision: String::new(),
        language_encoder: EncoderIdentity {
            name: "none".into(),
            sha256: String::new(),
        },
        steps: 0,
        instructions: vec![],
    };
    ModelInfo {
        model,
        provenance,
        sha256: String::new(),
        model_id: "fake".into(),
        max_tokens: 64,
        weights: crate::policy::packed::WeightPrecision::F32,
        state_range: Some(Range {
            lo: vec![-1.0; 2],
            hi: vec![1.0; 2],
        }),
    }
}

/// The service in front of the gated planner (its batches arrive on the receiver), with a
/// model thread that never loads (nothing here encodes).
fn service(max_in_flight: usize) -> (PolicyService, Arc<Gate>, mpsc::UnboundedReceiver<usize>) {
    let (backend, _) = Backend::spawn(BackendConfig {
        checkpoint: "/nonexistent".into(),
        language_encoder: "/nonexistent".into(),
        warmup_runs: 0,
        weights: crate::policy::packed::WeightPrecision::F32,
        sampler: None,
        instruction_cache_bytes: 0,
    });
    let (_, ready) = tokio::sync::watch::channel(Some(Ok(Arc::new(model_info()))));
    let limits = Limits {
        max_episodes: 4,
        episode_ttl: Duration::from_secs(60),
        max_batch_size: 4,
        max_in_flight,
        max_instruction_bytes: 64,
        max_message_bytes: 1 << 20,
    };
    let gate = Arc::new(Gate::new(0));
    let (arrived, batches) = mpsc::unbounded_channel();
    let planner = GatedPlanner {
        gate: gate.clone(),
        arrived,
    };
    let svc = PolicyService {
        batcher: Batcher::spawn(planner, 4, Duration::ZERO),
        backend,
        ready,
        episodes: EpisodeStore::new(4, limits.episode_ttl, |_| {}),
        permits: Arc::new(Semaphore::new(max_in_flight)),
        limits,
        metrics: Metrics::new(),
    };
    (svc, gate, batches)
}

/// Episode `id` of the shared owner (what a call without the auth layer's owner is).
fn k(id: &str) -> EpisodeKey {
    EpisodeKey::new(Owner::Shared, id)
}

fn embedding() -> Arc<InstructionEmbedding> {
    Arc::new(InstructionEmbedding {
        tokens: candle_core::Tensor::zeros(
            (1, 4),
            candle_core::DType::F32,
            &candle_core::Device::Cpu,
        )
        .unwrap(),
        pooled: vec![0.0; 4],
    })
}

fn step_request(id: &str) -> pb::PlanRequest {
    pb::PlanRequest {
        episode_id: id.into(),
        observation: Some(pb::Observation {
            kind: Some(pb::observation::Kind::State(pb::StateVector {
                values: vec![0.0, 0.0],
            })),
        }),
        ..Default::default()
    }
}

/// Starts episode "e" (seed 1) and takes three steps through the gate.
async fn three_steps(svc: &PolicyService, gate: &Gate) {
    svc.episodes
        .start(&k("e"), "go".into(), embedding(), 1, IfLive::Restart)
        .unwrap();
    gate.add_permits(3);
    for k in 0..3 {
        let r = svc
            .step(Owner::Shared, step_request("e"), None, Instant::now())
            .await
            .unwrap();
        assert_eq!(r.step, k);
    }
}

/// Sends step 3 of "e" and returns once the model holds it.
async fn step_in_flight(
    svc: &PolicyService,
    batches: &mut mpsc::UnboundedReceiver<usize>,
) -> tokio::task::JoinHandle<Result<pb::PlanResponse, ServeError>> {
    for _ in 0..3 {
        batches.recv().await.unwrap();
    }
    let in_flight = tokio::spawn({
        let svc = svc.clone();
        async move {
            svc.step(Owner::Shared, step_request("e"), None, Instant::now())
                .await
        }
    });
    assert_eq!(batches.recv().await, Some(1), "the step reached the model");
    in_flight
}

#[tokio::test]
async fn ending_an_episode_while_its_step_is_in_flight_counts_its_steps_and_fails_the_step() {
    let (svc, gate, mut batches) = service(8);
    three_steps(&svc, &gate).await;
    let in_flight = step_in_flight(&svc, &mut batches).await;
    let end = svc
        .end_episode(Request::new(pb::EndEpisodeRequest {
            episode_id: "e".into(),
        }))
        .await
        .unwrap();
    assert_eq!(end.into_inner().steps, 3, "the steps it completed");
    gate.add_permits(1);
    let err = in_flight.await.unwrap().unwrap_err();
    assert_eq!(Status::from(err).code(), Code::Aborted);
    let err = svc
        .step(Owner::Shared, step_request("e"), None, Instant::now())
        .await
        .unwrap_err();
    assert_eq!(
        Status::from(err).code(),
        Code::NotFound,
        "the episode stays ended"
    );
}

#[tokio::test]
async fn restarting_an_episode_while_its_step_is_in_flight_is_never_lost() {
    let (svc, gate, mut batches) = service(8);
    three_steps(&svc, &gate).await;
    let in_flight = step_in_flight(&svc, &mut batches).await;
    svc.episodes
        .start(&k("e"), "go".into(), embedding(), 2, IfLive::Restart)
        .unwrap();
    gate.add_permits(2);
    let err = Status::from(in_flight.await.unwrap().unwrap_err());
    assert_eq!(err.code(), Code::Aborted);
    assert!(err.message().contains("restarted"), "{}", err.message());
    // The old step's result did not land in the new episode: it starts at step 0, seed 2.
    let r = svc
        .step(Owner::Shared, step_request("e"), None, Instant::now())
        .await
        .unwrap();
    assert_eq!((r.step, r.seed), (0, 2));
}

#[tokio::test]
async fn requests_beyond_max_in_flight_get_resource_exhausted_until_one_finishes() {
    let (svc, _, _) = service(2);
    let a = svc.admit().unwrap();
    let _b = svc.admit().unwrap();
    let err = svc.admit().unwrap_err();
    assert!(matches!(err, ServeError::Overloaded(2)), "{err:?}");
    assert_eq!(Status::from(err).code(), Code::ResourceExhausted);
    drop(a);
    assert!(svc.admit().is_ok(), "a finished request frees its permit");
}
