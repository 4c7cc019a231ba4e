//! The batcher: gathers concurrent episode steps into one planner call.
//!
//! One task owns the queue. When a step arrives it takes every step already queued, waits at most
//! `max_wait` for more (0 by default: under load, a batch is whatever queued while the model
//! computed the previous one, and an idle server adds no latency), then hands the batch to the
//! model thread, and gathers the next batch while the model computes this one: a batch is handed
//! over only when the previous one is done, so under load it holds everything that queued
//! meanwhile. Steps that override the sampler are batched only with steps of the same sampler.

use super::backend::{PlanJob, Planner};
use crate::policy::Sampler;
use std::collections::VecDeque;
use std::time::Duration;
use tokio::sync::mpsc;

/// A queued step with the sampler it needs.
pub struct Queued {
    /// The sampler of its replan.
    pub sampler: Sampler,
    /// The job.
    pub job: PlanJob,
}

/// Handle for submitting steps.
#[derive(Clone)]
pub struct Batcher {
    tx: mpsc::UnboundedSender<Queued>,
}

impl Batcher {
    /// Starts the batching task in front of `planner`.
    pub fn spawn(planner: impl Planner, max_batch: usize, max_wait: Duration) -> Self {
        let (tx, rx) = mpsc::unbounded_channel();
        tokio::spawn(run(rx, planner, max_batch.max(1), max_wait));
        Self { tx }
    }

    /// Queues one step. (The admission semaphore upstream bounds how many can be queued.)
    pub fn submit(&self, q: Queued) -> Result<(), super::error::ServeError> {
        self.tx
            .send(q)
            .map_err(|_| super::error::ServeError::Internal("the batcher stopped".into()))
    }
}

async fn run(
    mut rx: mpsc::UnboundedReceiver<Queued>,
    planner: impl Planner,
    max_batch: usize,
    max_wait: Duration,
) {
    let mut pending: VecDeque<Queued> = VecDeque::new();
    let mut in_flight: Option<tokio::sync::oneshot::Receiver<()>> = None;
    loop {
        if pending.is_empty() {
            match rx.recv().await {
                Some(q) => pending.push_back(q),
                None => return,
            }
        }
        // One batch at a time: while the model computes, steps queue here and all join the next
        // batch. (Handing batches over as they formed sent every step alone into the model's
        // queue, and concurrent episodes never batched.)
        if let Some(done) = in_flight.take() {
            let _ = done.await;
        }
        // Take what is already queued without waiting: a timer, even one due now, fires only
        // on the runtime's next 1 ms tick, which once cost every step a millisecond.
        while pending.len() < max_batch {
            match rx.try_recv() {
                Ok(q) => pending.push_back(q),
                Err(_) => break,
            }
        }
        // Then gather for up to `max_wait`, or until a full batch is queued.
        if !max_wait.is_zero() {
            let deadline = tokio::time::Instant::now() + max_wait;
            while pending.len() < max_batch {
                match tokio::time::timeout_at(deadline, rx.recv()).await {
                    Ok(Some(q)) => pending.push_back(q),
                    Ok(None) | Err(_) => break,
                }
            }
        }
        pending.retain(|q| !q.job.reply.is_closed());
        let Some(first) = pending.front() else {
            continue;
        };
        let sampler = first.sampler;
        let mut batch = Vec::new();
        let mut rest = VecDeque::new();
        for q in pending.drain(..) {
            if q.sampler == sampler && batch.len() < max_batch {
                batch.push(q.job);
            } else {
                rest.push_back(q);
            }
        }
        pending = rest;
        match planner.plan(sampler, batch).await {
            Ok(done) => in_flight = Some(done),
            Err(_) => return,
        }
    }
}

#[cfg(test)]
mod tests;
