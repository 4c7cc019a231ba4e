//! The gRPC server against what a careless or hostile client sends: messages that do not
//! decode, broken streams, a deadline that runs out, states far outside the training range,
//! thousands of distinct instructions. Each gets the documented status and the server keeps
//! serving.

mod common;

use common::raw::{self, frame, header_only};
use common::server::{Server, start_episode, step};
use prost::Message;
use skilldiffuser::serve::pb::{self, observation::Kind};
use tonic::Code;

const PLAN: &str = "/skilldiffuser.v1.Policy/Plan";
const PLAN_STREAM: &str = "/skilldiffuser.v1.Policy/PlanStream";
const START: &str = "/skilldiffuser.v1.Policy/StartEpisode";

/// A stream's valid first message.
fn first(id: &str) -> Vec<u8> {
    let req = pb::PlanRequest {
        instruction: common::LEFT.into(),
        seed: Some(1),
        ..step(id, 0.0)
    };
    req.encode_to_vec()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn messages_that_do_not_decode_get_invalid_argument_with_the_decoders_message() {
    let server = Server::start(|_| {}).await;
    let mut c = server.client().await;
    start_episode(&mut c, "ok", common::LEFT, 1).await;
    let cases: [(&str, &str, Vec<u8>, &str); 4] = [
        // Field 1 (episode_id), 2 bytes that are not UTF-8.
        (
            "invalid UTF-8",
            PLAN,
            vec![0x0a, 2, 0xff, 0xfe],
            "episode_id",
        ),
        ("truncated", PLAN, vec![0x0a, 5, b'a'], "PlanRequest"),
        ("garbage", PLAN, vec![0xff; 8], "invalid varint"),
        (
            "garbage start",
            START,
            vec![0x12, 3, 0xc3, 0x28, 0x41],
            "instruction",
        ),
    ];
    for (what, path, msg, needle) in cases {
        let r = raw::call(&server.addr, path, frame(&msg), None, false).await;
        assert_eq!(
            r.status.code(),
            Code::InvalidArgument,
            "{what}: {:?}",
            r.status
        );
        assert!(
            r.status.message().contains("does not decode"),
            "{what}: {:?}",
            r.status
        );
        assert!(
            r.status.message().contains(needle),
            "{what}: {:?}",
            r.status
        );
        // The server keeps serving.
        c.plan(step("ok", 0.0)).await.unwrap();
    }
    // Over the transport's limit (4 × max_message_bytes): OUT_OF_RANGE, before any decoding.
    let r = raw::call(&server.addr, PLAN, header_only(1 << 30), None, false).await;
    assert_eq!(r.status.code(), Code::OutOfRange, "{:?}", r.status);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stream_ends_with_the_status_of_a_message_it_cannot_read() {
    let server = Server::start(|_| {}).await;
    server.client().await; // ready
    let bad = vec![0x0a, 2, 0xff, 0xfe];
    let cases: [(&str, Vec<u8>, usize, Code); 4] = [
        ("bad first message", frame(&bad), 0, Code::InvalidArgument),
        (
            "bad second message",
            [frame(&first("s2")), frame(&bad)].concat(),
            1,
            Code::InvalidArgument,
        ),
        (
            "oversized first message",
            header_only(1 << 30),
            0,
            Code::OutOfRange,
        ),
        (
            "oversized second message",
            [frame(&first("s4")), header_only(1 << 30)].concat(),
            1,
            Code::OutOfRange,
        ),
    ];
    for (what, body, replies, code) in cases {
        let r = raw::call(&server.addr, PLAN_STREAM, body, None, false).await;
        assert_eq!(r.status.code(), code, "{what}: {:?}", r.status);
        assert_eq!(r.messages, replies, "{what}");
    }
    let m = server.metrics().await;
    assert!(
        m.contains("skilldiffuser_errors_total{code=\"InvalidArgument\"} 2"),
        "{m}"
    );
    assert!(
        m.contains("skilldiffuser_errors_total{code=\"OutOfRange\"} 2"),
        "{m}"
    );
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_call_past_its_deadline_gets_deadline_exceeded() {
    let server = Server::start(|_| {}).await;
    server.client().await; // ready
    // The request is held open without its message, so the call cannot finish before its 1 ms
    // deadline, every time; this client does not enforce the deadline, so the status seen is
    // the server's.
    for _ in 0..5 {
        let r = raw::call(&server.addr, PLAN, vec![], Some("1m"), true).await;
        assert_eq!(r.status.code(), Code::DeadlineExceeded, "{:?}", r.status);
    }
    // A deadline that leaves time is no obstacle. (A start: each raw call is a connection of
    // its own, and an episode belongs to the connection that started it.)
    let start = pb::StartEpisodeRequest {
        episode_id: "d".into(),
        instruction: common::LEFT.into(),
        seed: Some(1),
    };
    let ok = raw::call(
        &server.addr,
        START,
        frame(&start.encode_to_vec()),
        Some("10S"),
        false,
    )
    .await;
    assert_eq!(
        (ok.status.code(), ok.messages),
        (Code::Ok, 1),
        "{:?}",
        ok.status
    );
    let m = server.metrics().await;
    assert!(
        m.contains("skilldiffuser_errors_total{code=\"DeadlineExceeded\"} 5"),
        "{m}"
    );
    server.stop().await;
}

fn state(values: Vec<f32>) -> Option<pb::Observation> {
    Some(pb::Observation {
        kind: Some(Kind::State(pb::StateVector { values })),
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn states_far_outside_the_training_range_are_refused_and_replies_stay_finite() {
    let server = Server::start(|_| {}).await;
    let mut c = server.client().await;
    start_episode(&mut c, "x", common::LEFT, 1).await;
    let plan = |values: Vec<f32>| pb::PlanRequest {
        episode_id: "x".into(),
        observation: state(values),
        force_replan: true,
        ..Default::default()
    };
    for (values, dim) in [
        (vec![1e38, 0.0], 0),
        (vec![0.0, -f32::MAX], 1),
        (vec![-3e4, 0.0], 0),
    ] {
        let err = c.plan(plan(values.clone())).await.unwrap_err();
        assert_eq!(
            err.code(),
            Code::InvalidArgument,
            "{values:?}: {}",
            err.message()
        );
        let msg = err.message();
        assert!(msg.contains("observation.state.values"), "{msg}");
        assert!(
            msg.contains(&format!("dimension {dim} (its training range [")),
            "{msg}"
        );
    }
    // y never varied in training (range widened to [−1, 1]): 15 is out of distribution but
    // within reach, and accepted; every number of the reply is finite.
    for values in [vec![0.0, 15.0], vec![-1.0, -20.0]] {
        let r = c.plan(plan(values.clone())).await.unwrap().into_inner();
        let lat = &r.planned_latents.as_ref().unwrap().data;
        assert!(
            r.action.iter().chain(lat).all(|v| v.is_finite()),
            "{values:?}: {r:?}"
        );
    }
    server.stop().await;
}

/// The value of an unlabelled metric.
fn metric(text: &str, name: &str) -> f64 {
    text.lines()
        .find_map(|l| l.strip_prefix(&format!("{name} ")))
        .unwrap_or_else(|| panic!("no {name} in {text}"))
        .parse()
        .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_instruction_cache_stays_within_its_byte_budget_and_is_reported() {
    const BUDGET: usize = 100_000; // ~5 embeddings of a 12-token instruction
    let server = Server::start(|c| c.instruction_cache_bytes = BUDGET).await;
    let mut c = server.client().await;
    for i in 0..40 {
        let id = format!("e{i}");
        start_episode(&mut c, &id, &format!("{} number {i}", common::LEFT), 1).await;
        c.end_episode(pb::EndEpisodeRequest { episode_id: id })
            .await
            .unwrap();
    }
    let m = server.metrics().await;
    let (bytes, entries) = (
        metric(&m, "skilldiffuser_instruction_cache_bytes"),
        metric(&m, "skilldiffuser_instruction_cache_entries"),
    );
    assert!(bytes > 0.0 && bytes <= BUDGET as f64, "{bytes} bytes");
    assert!((1.0..40.0).contains(&entries), "{entries} entries");
    server.stop().await;
}
