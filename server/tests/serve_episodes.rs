//! The gRPC server against a real listener on 127.0.0.1:0, with a model trained in the test: eviction, batching across episodes, streams.

mod common;

use common::server::{Server, start_episode, step};
use skilldiffuser::serve::pb;
use skilldiffuser::serve::pb::policy_client::PolicyClient;
use std::time::Duration;
use tonic::Code;
use tonic::transport::Channel;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idle_episodes_are_evicted_and_counted() {
    let server = Server::start(|c| c.limits.episode_ttl = Duration::from_millis(300)).await;
    let mut c = server.client().await;
    start_episode(&mut c, "idle", common::LEFT, 1).await;
    c.plan(step("idle", 0.0)).await.unwrap();
    tokio::time::sleep(Duration::from_millis(800)).await;
    let err = c.plan(step("idle", 0.0)).await.unwrap_err();
    assert_eq!(err.code(), Code::NotFound);
    assert!(err.message().contains("evicted"), "{}", err.message());
    assert!(
        server
            .metrics()
            .await
            .contains("skilldiffuser_evicted_episodes_total 1")
    );
    server.stop().await;
}

/// Runs `n` episodes for `steps` steps each, concurrently or one after another; returns the
/// actions of every step and the largest batch any step ran in.
async fn run_episodes(
    c: &PolicyClient<Channel>,
    n: usize,
    steps: usize,
    concurrent: bool,
) -> (Vec<Vec<Vec<f32>>>, u32) {
    let one = |i: usize| {
        let mut c = c.clone();
        async move {
            let id = format!("{}-{i}", if concurrent { "par" } else { "seq" });
            let instr = if i.is_multiple_of(2) {
                common::LEFT
            } else {
                common::RIGHT
            };
            start_episode(&mut c, &id, instr, 1000 + i as u64).await;
            let (mut x, mut acts, mut max_batch) = (0.05 * (i % 5) as f32, Vec::new(), 0);
            for _ in 0..steps {
                let r = c.plan(step(&id, x)).await.unwrap().into_inner();
                max_batch = max_batch.max(r.timing.unwrap().batch_size);
                x += 0.1 * r.action[0];
                acts.push(r.action);
            }
            (acts, max_batch)
        }
    };
    let results: Vec<(Vec<Vec<f32>>, u32)> = if concurrent {
        let tasks: Vec<_> = (0..n).map(|i| tokio::spawn(one(i))).collect();
        let mut out = Vec::new();
        for t in tasks {
            out.push(t.await.unwrap());
        }
        out
    } else {
        let mut out = Vec::new();
        for i in 0..n {
            out.push(one(i).await);
        }
        out
    };
    let max = results.iter().map(|r| r.1).max().unwrap_or(0);
    (results.into_iter().map(|r| r.0).collect(), max)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn batching_is_invisible_32_concurrent_episodes_act_as_if_alone() {
    let server = Server::start(|c| c.max_batch_wait = Duration::from_millis(5)).await;
    let c = server.client().await;
    let (alone, max_alone) = run_episodes(&c, 32, 5, false).await;
    let (together, max_together) = run_episodes(&c, 32, 5, true).await;
    assert_eq!(max_alone, 1);
    assert!(
        max_together > 1,
        "concurrent steps were batched (largest batch {max_together})"
    );
    for (i, (a, b)) in alone.iter().zip(&together).enumerate() {
        for (s, (x, y)) in a.iter().zip(b).enumerate() {
            assert!(
                x.iter().zip(y).all(|(p, q)| (p - q).abs() < 1e-4),
                "episode {i} step {s}: {x:?} vs {y:?}"
            );
        }
    }
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stream_is_one_episode_with_replies_in_order() {
    let server = Server::start(|_| {}).await;
    let mut c = server.client().await;
    let first = pb::PlanRequest {
        episode_id: "s1".into(),
        instruction: common::RIGHT.into(),
        seed: Some(5),
        ..step("", 0.0)
    };
    let reqs = std::iter::once(first).chain((1..6).map(|k| step("", 0.02 * k as f32)));
    let mut replies = c
        .plan_stream(tokio_stream::iter(reqs))
        .await
        .unwrap()
        .into_inner();
    let mut steps = Vec::new();
    while let Some(r) = replies.message().await.unwrap() {
        assert_eq!((r.episode_id.as_str(), r.seed), ("s1", 5));
        steps.push(r.step);
    }
    assert_eq!(steps, [0, 1, 2, 3, 4, 5]);
    // The episode ended with its stream.
    tokio::time::sleep(Duration::from_millis(100)).await;
    let err = c
        .end_episode(pb::EndEpisodeRequest {
            episode_id: "s1".into(),
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::NotFound);
    // A stream whose first message is bad gets the status and nothing else.
    let bad = pb::PlanRequest {
        instruction: String::new(),
        ..step("s2", 0.0)
    };
    let mut replies = c
        .plan_stream(tokio_stream::iter([bad]))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        replies.message().await.unwrap_err().code(),
        Code::InvalidArgument
    );
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stream_cannot_restart_or_end_an_episode_it_did_not_start() {
    let server = Server::start(|_| {}).await;
    let mut c = server.client().await;
    start_episode(&mut c, "u", common::LEFT, 1).await;
    for k in 0..2 {
        assert_eq!(c.plan(step("u", 0.0)).await.unwrap().into_inner().step, k);
    }
    // A stream opened with the id of a live episode is refused, and the episode goes on.
    let first = |id: &str| pb::PlanRequest {
        instruction: common::RIGHT.into(),
        ..step(id, 0.0)
    };
    let mut replies = c
        .plan_stream(tokio_stream::iter([first("u")]))
        .await
        .unwrap()
        .into_inner();
    let err = replies.message().await.unwrap_err();
    assert_eq!(err.code(), Code::AlreadyExists, "{}", err.message());
    assert_eq!(c.plan(step("u", 0.0)).await.unwrap().into_inner().step, 2);
    // An episode restarted under a stream's id belongs to whoever restarted it: the stream's
    // next step is refused, and the stream's end leaves the new episode alone.
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    let mut replies = c
        .plan_stream(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    tx.send(first("s")).await.unwrap();
    assert_eq!(replies.message().await.unwrap().unwrap().step, 0);
    start_episode(&mut c, "s", common::LEFT, 9).await;
    tx.send(step("", 0.0)).await.unwrap();
    let err = replies.message().await.unwrap_err();
    assert_eq!(err.code(), Code::Aborted, "{}", err.message());
    drop(tx);
    tokio::time::sleep(Duration::from_millis(100)).await;
    let r = c.plan(step("s", 0.0)).await.unwrap().into_inner();
    assert_eq!((r.step, r.seed), (0, 9));
    server.stop().await;
}
