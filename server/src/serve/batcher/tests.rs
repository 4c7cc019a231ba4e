//! The batcher alone, against a fake planner that takes `COMPUTE` per batch, under paused time.

use super::*;
use crate::policy::language::InstructionEmbedding;
use crate::policy::planner::{EpisodeState, Observation, StepInput};
use crate::serve::backend::PlanDone;
use crate::serve::error::ServeError;
use std::sync::{Arc, Mutex};
use std::time::Instant;
use tokio::sync::oneshot;

const COMPUTE: Duration = Duration::from_millis(10);
const DDIM: Sampler = Sampler::Ddim { steps: 2 };
const DDPM: Sampler = Sampler::Ddpm { steps: None };

/// Records every batch it is handed as (sampler, jobs) and finishes it after `COMPUTE`.
#[derive(Clone, Default)]
struct FakePlanner {
    batches: Arc<Mutex<Vec<(Sampler, usize)>>>,
}

impl Planner for FakePlanner {
    async fn plan(
        &self,
        sampler: Sampler,
        jobs: Vec<PlanJob>,
    ) -> Result<oneshot::Receiver<()>, ServeError> {
        self.batches.lock().unwrap().push((sampler, jobs.len()));
        let (done, finished) = oneshot::channel();
        tokio::spawn(async move {
            tokio::time::sleep(COMPUTE).await;
            drop(jobs);
            let _ = done.send(());
        });
        Ok(finished)
    }
}

/// Where a step's result would go (kept alive, or the step counts as cancelled).
type Reply = oneshot::Receiver<Result<PlanDone, ServeError>>;

/// A queued step and the receiver its reply would go to (kept, or the step counts as cancelled).
fn step(
    sampler: Sampler,
) -> (
    Queued,
    oneshot::Receiver<Result<super::super::backend::PlanDone, crate::serve::error::ServeError>>,
) {
    let (reply, rx) = oneshot::channel();
    let instruction = Arc::new(InstructionEmbedding {
        tokens: candle_core::Tensor::zeros(
            (1, 1),
            candle_core::DType::F32,
            &candle_core::Device::Cpu,
        )
        .unwrap(),
        pooled: vec![0.0],
    });
    let job = PlanJob {
        input: StepInput {
            episode: EpisodeState::new(0),
            observation: Observation::State(vec![0.0]),
            instruction,
            force_replan: false,
        },
        enqueued: Instant::now(),
        reply,
    };
    (Queued { sampler, job }, rx)
}

/// Lets the batcher task run until it waits (paused time advances only when all tasks idle).
async fn settle() {
    tokio::time::sleep(Duration::from_micros(1)).await;
}

fn submit_n(b: &Batcher, n: usize, sampler: Sampler, keep: &mut Vec<Reply>) {
    for _ in 0..n {
        let (q, rx) = step(sampler);
        b.submit(q).unwrap();
        keep.push(rx);
    }
}

#[tokio::test(start_paused = true)]
async fn steps_that_queue_while_the_model_computes_join_one_batch() {
    let fake = FakePlanner::default();
    let b = Batcher::spawn(fake.clone(), 64, Duration::ZERO);
    let mut keep: Vec<Reply> = Vec::new();
    submit_n(&b, 1, DDIM, &mut keep);
    settle().await;
    submit_n(&b, 5, DDIM, &mut keep);
    tokio::time::sleep(3 * COMPUTE).await;
    assert_eq!(*fake.batches.lock().unwrap(), vec![(DDIM, 1), (DDIM, 5)]);
}

#[tokio::test(start_paused = true)]
async fn a_batch_holds_at_most_max_batch_steps() {
    let fake = FakePlanner::default();
    let b = Batcher::spawn(fake.clone(), 4, Duration::ZERO);
    let mut keep: Vec<Reply> = Vec::new();
    submit_n(&b, 10, DDIM, &mut keep);
    tokio::time::sleep(5 * COMPUTE).await;
    assert_eq!(
        *fake.batches.lock().unwrap(),
        vec![(DDIM, 4), (DDIM, 4), (DDIM, 2)]
    );
}

#[tokio::test(start_paused = true)]
async fn steps_with_other_samplers_wait_for_their_own_batch() {
    let fake = FakePlanner::default();
    let b = Batcher::spawn(fake.clone(), 64, Duration::ZERO);
    let mut keep: Vec<Reply> = Vec::new();
    for s in [DDIM, DDPM, DDIM, DDPM, DDIM] {
        submit_n(&b, 1, s, &mut keep);
    }
    tokio::time::sleep(4 * COMPUTE).await;
    assert_eq!(*fake.batches.lock().unwrap(), vec![(DDIM, 3), (DDPM, 2)]);
}

#[tokio::test(start_paused = true)]
async fn cancelled_steps_never_reach_the_model() {
    let fake = FakePlanner::default();
    let b = Batcher::spawn(fake.clone(), 64, Duration::ZERO);
    let mut keep: Vec<Reply> = Vec::new();
    submit_n(&b, 1, DDIM, &mut keep);
    settle().await;
    // Three queue behind the first batch; the client of one of them goes away.
    submit_n(&b, 3, DDIM, &mut keep);
    drop(keep.pop());
    tokio::time::sleep(3 * COMPUTE).await;
    assert_eq!(*fake.batches.lock().unwrap(), vec![(DDIM, 1), (DDIM, 2)]);
}

#[tokio::test(start_paused = true)]
async fn max_wait_gathers_steps_that_arrive_soon_after() {
    for (wait, expected) in [
        (Duration::ZERO, vec![(DDIM, 1), (DDIM, 1)]),
        (Duration::from_millis(5), vec![(DDIM, 2)]),
    ] {
        let fake = FakePlanner::default();
        let b = Batcher::spawn(fake.clone(), 64, wait);
        let mut keep: Vec<Reply> = Vec::new();
        submit_n(&b, 1, DDIM, &mut keep);
        tokio::time::sleep(Duration::from_millis(2)).await;
        submit_n(&b, 1, DDIM, &mut keep);
        tokio::time::sleep(4 * COMPUTE).await;
        assert_eq!(*fake.batches.lock().unwrap(), expected, "max_wait {wait:?}");
    }
}
