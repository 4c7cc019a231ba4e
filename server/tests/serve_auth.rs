//! Who may call and whose an episode is: API keys (UNAUTHENTICATED, saying nothing), health and
//! reflection open or closed by flag, episodes owned by their key or their connection (anyone
//! else: NOT_FOUND, as for an id nobody uses), and server-generated ids nobody can guess.

mod common;

use common::server::{Server, start_episode, step};
use skilldiffuser::serve::auth::UNAUTHENTICATED;
use skilldiffuser::serve::owner::EpisodeOwner;
use skilldiffuser::serve::pb::{self, policy_client::PolicyClient};
use std::time::Duration;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;
use tonic::{Code, Request, Status};
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_client::HealthClient;

/// `msg` with `authorization: Bearer key`.
fn with_key<T>(msg: T, key: &str) -> Request<T> {
    with_header(msg, &format!("Bearer {key}"))
}

fn with_header<T>(msg: T, authorization: &str) -> Request<T> {
    let mut r = Request::new(msg);
    r.metadata_mut()
        .insert("authorization", authorization.parse().unwrap());
    r
}

/// A client on a connection of its own.
async fn connect(server: &Server) -> PolicyClient<Channel> {
    let ch = Channel::from_shared(server.addr.clone())
        .unwrap()
        .connect()
        .await
        .unwrap();
    PolicyClient::new(ch)
}

fn keys(list: &[&str]) -> Vec<skilldiffuser::serve::auth::ApiKey> {
    list.iter().map(|k| k.parse().unwrap()).collect()
}

fn start(id: &str, seed: u64) -> pb::StartEpisodeRequest {
    pb::StartEpisodeRequest {
        episode_id: id.into(),
        instruction: common::LEFT.into(),
        seed: Some(seed),
    }
}

fn first(id: &str) -> pb::PlanRequest {
    pb::PlanRequest {
        instruction: common::LEFT.into(),
        seed: Some(5),
        ..step(id, 0.0)
    }
}

/// The NOT_FOUND of an id nobody uses, for the id `id`: what another owner's episode must look
/// like (`probe` is an id that is nobody's).
async fn unknown_for(c: &mut PolicyClient<Channel>, key: Option<&str>, id: &str) -> Status {
    let probe = "nobody-uses-this-id";
    let req = step(probe, 0.0);
    let err = match key {
        Some(k) => c.plan(with_key(req, k)).await,
        None => c.plan(req).await,
    }
    .unwrap_err();
    assert_eq!(err.code(), Code::NotFound);
    Status::new(
        err.code(),
        err.message()
            .replace(&format!("{probe:?}"), &format!("{id:?}")),
    )
}

fn assert_same(err: Status, expected: &Status, what: &str) {
    assert_eq!(
        (err.code(), err.message()),
        (expected.code(), expected.message()),
        "{what}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_missing_or_wrong_key_gets_unauthenticated_saying_nothing_and_a_right_key_works() {
    let server = Server::start(|c| c.auth.api_keys = keys(&["k1-secret", "k2-secret"])).await;
    let mut c = server.client().await; // health is open: this waited for SERVING
    let info = pb::GetPolicyInfoRequest {};
    let mut answers = vec![c.get_policy_info(info).await.unwrap_err()];
    for header in [
        "Bearer wrong",
        "Bearer k1-secre",
        "Bearer k1-secretx",
        "Basic k1-secret",
        "k1-secret",
    ] {
        answers.push(
            c.get_policy_info(with_header(pb::GetPolicyInfoRequest {}, header))
                .await
                .unwrap_err(),
        );
    }
    answers.push(c.plan(with_key(step("e", 0.0), "nope")).await.unwrap_err());
    let (tx, rx) = mpsc::channel(1);
    tx.send(first("s")).await.unwrap();
    match c.plan_stream(ReceiverStream::new(rx)).await {
        Err(e) => answers.push(e),
        Ok(r) => answers.push(r.into_inner().message().await.unwrap_err()),
    }
    for err in &answers {
        assert_eq!(err.code(), Code::Unauthenticated, "{err:?}");
        assert_eq!(err.message(), UNAUTHENTICATED, "one fixed message");
        assert!(!err.message().contains("secret"), "{err:?}");
    }
    // Either key works, whatever the case of the scheme.
    c.get_policy_info(with_key(pb::GetPolicyInfoRequest {}, "k2-secret"))
        .await
        .unwrap();
    c.get_policy_info(with_header(pb::GetPolicyInfoRequest {}, "bearer k1-secret"))
        .await
        .unwrap();
    start_episode_with(&mut c, "k1-secret", "e").await;
    // Health is open (the readiness wait above used none); reflection is closed.
    let reflection = reflect(&server.addr, None).await.unwrap_err();
    assert_eq!(reflection.code(), Code::Unauthenticated);
    assert!(reflect(&server.addr, Some("k1-secret")).await.is_ok());
    let m = server.metrics().await;
    let expected = format!(
        "skilldiffuser_errors_total{{code=\"Unauthenticated\"}} {}",
        answers.len() + 1
    );
    assert!(m.contains(&expected), "{m}");
    server.stop().await;
}

async fn start_episode_with(c: &mut PolicyClient<Channel>, key: &str, id: &str) {
    c.start_episode(with_key(start(id, 1), key)).await.unwrap();
}

/// Lists the services by reflection (v1alpha, as grpcio's client speaks).
async fn reflect(addr: &str, key: Option<&str>) -> Result<(), Status> {
    use tonic_reflection::pb::v1alpha::{
        ServerReflectionRequest, server_reflection_client::ServerReflectionClient,
        server_reflection_request::MessageRequest,
    };
    let ch = Channel::from_shared(addr.to_owned())
        .unwrap()
        .connect()
        .await
        .unwrap();
    let req = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let stream = tokio_stream::iter([req]);
    let req = match key {
        Some(k) => with_key(stream, k),
        None => Request::new(stream),
    };
    let mut replies = ServerReflectionClient::new(ch)
        .server_reflection_info(req)
        .await?
        .into_inner();
    replies.message().await?;
    Ok(())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_needs_a_key_with_auth_health_and_reflection_none_with_open_reflection() {
    let server = Server::start(|c| {
        c.auth.api_keys = keys(&["k1"]);
        c.auth.auth_health = true;
        c.auth.open_reflection = true;
    })
    .await;
    let ch = Channel::from_shared(server.addr.clone())
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = HealthClient::new(ch);
    let check = || HealthCheckRequest {
        service: String::new(),
    };
    let err = health.check(check()).await.unwrap_err();
    assert_eq!(
        (err.code(), err.message()),
        (Code::Unauthenticated, UNAUTHENTICATED)
    );
    health.check(with_key(check(), "k1")).await.unwrap();
    reflect(&server.addr, None).await.unwrap();
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_keys_episode_is_not_found_for_another_key_and_found_on_any_connection_of_its_own() {
    let server = Server::start(|c| c.auth.api_keys = keys(&["alice", "bob"])).await;
    let mut a = server.client().await;
    let mut b = connect(&server).await;
    let mut b_on_a = a.clone(); // bob's calls on alice's very connection
    start_episode_with(&mut a, "alice", "e").await;
    let r = a.plan(with_key(step("e", 0.0), "alice")).await.unwrap();
    assert_eq!(r.into_inner().step, 0);
    let unknown = unknown_for(&mut b, Some("bob"), "e").await;
    for c in [&mut b, &mut b_on_a] {
        let err = c.plan(with_key(step("e", 0.0), "bob")).await.unwrap_err();
        assert_same(err, &unknown, "Plan on another key's episode");
        let end = pb::EndEpisodeRequest {
            episode_id: "e".into(),
        };
        let err = c.end_episode(with_key(end, "bob")).await.unwrap_err();
        assert_same(err, &unknown, "EndEpisode of another key's episode");
    }
    // Bob starting "e" starts an episode of his own: alice's is not restarted.
    b.start_episode(with_key(start("e", 7), "bob"))
        .await
        .unwrap();
    let r = b.plan(with_key(step("e", 0.0), "bob")).await.unwrap();
    assert_eq!((r.get_ref().step, r.get_ref().seed), (0, 7));
    // Alice's key on another connection is still alice.
    let mut a2 = connect(&server).await;
    let r = a2.plan(with_key(step("e", 0.0), "alice")).await.unwrap();
    assert_eq!(
        (r.get_ref().step, r.get_ref().seed),
        (1, 1),
        "alice's goes on"
    );
    // A stream's episode is its key's too.
    let (tx, rx) = mpsc::channel(4);
    let mut replies = a
        .plan_stream(with_key(ReceiverStream::new(rx), "alice"))
        .await
        .unwrap()
        .into_inner();
    tx.send(first("s")).await.unwrap();
    assert_eq!(replies.message().await.unwrap().unwrap().step, 0);
    let unknown = unknown_for(&mut b, Some("bob"), "s").await;
    let err = b.plan(with_key(step("s", 0.0), "bob")).await.unwrap_err();
    assert_same(err, &unknown, "Plan on another key's stream episode");
    tx.send(step("", 0.0)).await.unwrap();
    assert_eq!(replies.message().await.unwrap().unwrap().step, 1);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn without_keys_an_episode_is_its_connections_and_none_shares_it() {
    let server = Server::start(|_| {}).await;
    let mut a = server.client().await;
    let mut b = connect(&server).await;
    start_episode(&mut a, "e", common::LEFT, 1).await;
    a.plan(step("e", 0.0)).await.unwrap();
    let unknown = unknown_for(&mut b, None, "e").await;
    let err = b.plan(step("e", 0.0)).await.unwrap_err();
    assert_same(err, &unknown, "Plan from another connection");
    let end = pb::EndEpisodeRequest {
        episode_id: "e".into(),
    };
    let err = b.end_episode(end.clone()).await.unwrap_err();
    assert_same(err, &unknown, "EndEpisode from another connection");
    start_episode(&mut b, "e", common::LEFT, 3).await; // b's own "e"
    assert_eq!(a.plan(step("e", 0.0)).await.unwrap().into_inner().step, 1);
    // A stream's episode is its connection's.
    let (tx, rx) = mpsc::channel(4);
    let mut replies = a
        .plan_stream(ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    tx.send(first("s")).await.unwrap();
    replies.message().await.unwrap().unwrap();
    let err = b.plan(step("s", 0.0)).await.unwrap_err();
    assert_eq!(err.code(), Code::NotFound, "{err:?}");
    let err = b
        .end_episode(pb::EndEpisodeRequest {
            episode_id: "s".into(),
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::NotFound, "{err:?}");
    drop(tx);
    server.stop().await;

    // `--episode-owner none`: any connection may step and end any episode.
    let server = Server::start(|c| c.auth.episode_owner = EpisodeOwner::None).await;
    let mut a = server.client().await;
    let mut b = connect(&server).await;
    start_episode(&mut a, "e", common::LEFT, 1).await;
    a.plan(step("e", 0.0)).await.unwrap();
    assert_eq!(b.plan(step("e", 0.0)).await.unwrap().into_inner().step, 1);
    assert_eq!(b.end_episode(end).await.unwrap().into_inner().steps, 2);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn server_generated_ids_carry_128_random_bits_and_differ() {
    let server = Server::start(|_| {}).await;
    let mut c = server.client().await;
    let mut ids = std::collections::HashSet::new();
    for _ in 0..20 {
        let id = start_episode(&mut c, "", common::LEFT, 1).await;
        let hex = id.strip_prefix("ep-").expect("ep- prefix");
        assert!(
            hex.len() >= 32 && hex.bytes().all(|b| b.is_ascii_hexdigit()),
            "{id}"
        );
        c.plan(step(&id, 0.0)).await.unwrap();
        c.end_episode(pb::EndEpisodeRequest {
            episode_id: id.clone(),
        })
        .await
        .unwrap();
        assert!(ids.insert(id), "a repeated id");
    }
    // A stream's server-generated id is of the same kind.
    let (tx, rx) = mpsc::channel(1);
    tx.send(first("")).await.unwrap();
    let mut replies = c
        .plan_stream(ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    let id = replies.message().await.unwrap().unwrap().episode_id;
    assert_eq!(id.len(), "ep-".len() + 32, "{id}");
    drop(tx);
    tokio::time::sleep(Duration::from_millis(10)).await;
    server.stop().await;
}
