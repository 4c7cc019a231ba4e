//! The gRPC server against a real listener on 127.0.0.1:0, with a model trained in the test: health, info, an episode's life, bad input.

mod common;

use common::server::{Server, start_episode, state, step};
use skilldiffuser::serve::pb::policy_client::PolicyClient;
use skilldiffuser::serve::pb::{self, observation::Kind};
use tonic::Code;
use tonic::transport::Channel;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_turns_serving_after_warmup_and_info_matches_the_checkpoint() {
    let server = Server::start(|c| c.warmup_runs = 150).await;
    let ch = Channel::from_shared(server.addr.clone())
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = HealthClient::new(ch.clone());
    let mut watch = health
        .watch(tonic_health::pb::HealthCheckRequest {
            service: String::new(),
        })
        .await
        .unwrap()
        .into_inner();
    let first = watch.message().await.unwrap().unwrap().status;
    assert_eq!(
        first,
        ServingStatus::NotServing as i32,
        "NOT_SERVING while loading and warming up"
    );
    let err = PolicyClient::new(ch.clone())
        .get_policy_info(pb::GetPolicyInfoRequest {})
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::Unavailable);
    loop {
        if watch.message().await.unwrap().unwrap().status == ServingStatus::Serving as i32 {
            break;
        }
    }
    let info = PolicyClient::new(ch)
        .get_policy_info(pb::GetPolicyInfoRequest {})
        .await
        .unwrap()
        .into_inner();
    let dir = &common::trained().1;
    let bytes = std::fs::read(dir.join("model.safetensors")).unwrap();
    use sha2::Digest;
    let sha = sha2::Sha256::digest(&bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect::<String>();
    assert_eq!(info.checkpoint_sha256, sha);
    assert_eq!(info.model_id, "model");
    let obs = info.observation.unwrap();
    assert_eq!(
        (obs.kind.as_str(), obs.shape, obs.dtype.as_str()),
        ("state", vec![2], "float32")
    );
    assert_eq!(info.action.unwrap().dim, 2);
    assert_eq!(
        (
            info.horizon,
            info.replan_every,
            info.num_skills,
            info.diffusion_steps
        ),
        (4, 3, 8, 20)
    );
    assert_eq!(info.training_instructions.len(), 2);
    assert_eq!(info.limits.unwrap().max_instruction_tokens, 64);
    drop(watch); // an open watch stream would hold graceful shutdown for its grace period
    assert!(
        reflected_services(&server.addr)
            .await
            .contains(&"skilldiffuser.v1.Policy".to_string())
    );
    server.stop().await;
}

/// The services the server lists by reflection (v1).
async fn reflected_services(addr: &str) -> Vec<String> {
    use tonic_reflection::pb::v1::{
        ServerReflectionRequest, server_reflection_client::ServerReflectionClient,
        server_reflection_request::MessageRequest, server_reflection_response::MessageResponse,
    };
    let ch = Channel::from_shared(addr.to_owned())
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut c = ServerReflectionClient::new(ch);
    let req = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut replies = c
        .server_reflection_info(tokio_stream::iter([req]))
        .await
        .unwrap()
        .into_inner();
    match replies.message().await.unwrap().unwrap().message_response {
        Some(MessageResponse::ListServicesResponse(l)) => {
            l.service.into_iter().map(|s| s.name).collect()
        }
        other => panic!("unexpected reflection reply {other:?}"),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_episode_from_start_to_end() {
    let server = Server::start(|_| {}).await;
    let mut c = server.client().await;
    let id = start_episode(&mut c, "life", common::RIGHT, 7).await;
    let mut x = 0.0f32;
    let mut replans = Vec::new();
    for k in 0..7u64 {
        let r = c.plan(step(&id, x)).await.unwrap().into_inner();
        assert_eq!((r.episode_id.as_str(), r.step, r.seed), ("life", k, 7));
        assert_eq!(r.action.len(), 2);
        let lat = r.planned_latents.unwrap();
        assert_eq!((lat.shape, lat.data.len()), (vec![4, 2], 8));
        let t = r.timing.unwrap();
        assert!(t.total_ns >= t.denoise_ns && t.batch_size >= 1);
        replans.push(r.skill.unwrap().replanned);
        x += 0.1 * r.action[0];
    }
    assert_eq!(replans, [true, false, false, true, false, false, true]);
    assert!(x > 0.3, "the point moved right: {x}");
    // Starting anew resets the step count.
    start_episode(&mut c, "life", common::RIGHT, 7).await;
    assert_eq!(
        c.plan(step("life", 0.0)).await.unwrap().into_inner().step,
        0
    );
    assert_eq!(
        c.end_episode(pb::EndEpisodeRequest {
            episode_id: id.clone()
        })
        .await
        .unwrap()
        .into_inner()
        .steps,
        1
    );
    assert_eq!(
        c.plan(step(&id, 0.0)).await.unwrap_err().code(),
        Code::NotFound
    );
    let m = server.metrics().await;
    assert!(
        m.contains("skilldiffuser_rpc_duration_seconds_count{rpc=\"Plan\"} 9"),
        "{m}"
    );
    assert!(
        m.contains("skilldiffuser_errors_total{code=\"NotFound\"} 1"),
        "{m}"
    );
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_input_gets_a_precise_status_and_the_server_keeps_serving() {
    let server = Server::start(|c| {
        c.limits.max_episodes = 3;
        c.limits.max_instruction_bytes = 300;
        c.limits.max_message_bytes = 64 << 10;
    })
    .await;
    let mut c = server.client().await;
    let id = start_episode(&mut c, "ok", common::LEFT, 1).await;
    let bad = |obs: Option<pb::Observation>| pb::PlanRequest {
        episode_id: "ok".into(),
        observation: obs,
        ..Default::default()
    };
    let image = |n: usize| {
        Some(pb::Observation {
            kind: Some(Kind::Image(pb::Image {
                data: vec![0; n],
                width: 8,
                height: 8,
                encoding: 0,
            })),
        })
    };
    let huge = Some(pb::Observation {
        kind: Some(Kind::State(pb::StateVector {
            values: vec![0.0; 40_000],
        })),
    });
    let cases: Vec<(&str, pb::PlanRequest, Code, &str)> = vec![
        (
            "wrong dimension",
            bad(Some(pb::Observation {
                kind: Some(Kind::State(pb::StateVector {
                    values: vec![0.0; 3],
                })),
            })),
            Code::InvalidArgument,
            "observation.state.values",
        ),
        (
            "NaN",
            bad(state(f32::NAN, 0.0)),
            Code::InvalidArgument,
            "NaN",
        ),
        (
            "infinity",
            bad(state(0.0, f32::INFINITY)),
            Code::InvalidArgument,
            "observation.state.values",
        ),
        (
            "no observation",
            bad(None),
            Code::InvalidArgument,
            "observation",
        ),
        (
            "image to a state model",
            bad(image(192)),
            Code::InvalidArgument,
            "takes state observations",
        ),
        (
            "oversized message",
            bad(huge),
            Code::InvalidArgument,
            "at most 65536",
        ),
        (
            "unknown episode",
            pb::PlanRequest {
                episode_id: "nope".into(),
                observation: state(0.0, 0.0),
                ..Default::default()
            },
            Code::NotFound,
            "nope",
        ),
        (
            "bad episode id",
            pb::PlanRequest {
                episode_id: "a b".into(),
                observation: state(0.0, 0.0),
                ..Default::default()
            },
            Code::InvalidArgument,
            "episode_id",
        ),
        (
            "zero DDIM steps",
            pb::PlanRequest {
                sampler: Some(pb::Sampler {
                    kind: Some(pb::sampler::Kind::Ddim(pb::sampler::Ddim { steps: 0 })),
                }),
                ..bad(state(0.0, 0.0))
            },
            Code::InvalidArgument,
            "sampler.ddim.steps",
        ),
        (
            "empty new instruction",
            pb::PlanRequest {
                instruction: "   x".repeat(200),
                ..bad(state(0.0, 0.0))
            },
            Code::InvalidArgument,
            "instruction",
        ),
    ];
    for (what, req, code, needle) in cases {
        let err = c.plan(req).await.unwrap_err();
        assert_eq!(err.code(), code, "{what}: {}", err.message());
        assert!(err.message().contains(needle), "{what}: {}", err.message());
        // The episode is untouched and the server keeps serving.
        let ok = c
            .plan(step(&id, 0.0))
            .await
            .unwrap_or_else(|e| panic!("after {what}: {e}"));
        assert!(ok.into_inner().action.iter().all(|a| a.is_finite()));
    }
    let start = |instr: &str, id: &str| pb::StartEpisodeRequest {
        episode_id: id.into(),
        instruction: instr.into(),
        seed: None,
    };
    for (what, req, needle) in [
        (
            "empty instruction",
            start("  ", "e1"),
            "instruction: is empty",
        ),
        (
            "instruction over the byte limit",
            start(&"x".repeat(301), "e2"),
            "bytes",
        ),
        (
            "instruction over the token limit",
            start(&"go ".repeat(90), "e3"),
            "tokens",
        ),
    ] {
        let err = c.start_episode(req).await.unwrap_err();
        assert_eq!(err.code(), Code::InvalidArgument, "{what}");
        assert!(err.message().contains(needle), "{what}: {}", err.message());
    }
    start_episode(&mut c, "two", common::LEFT, 2).await;
    start_episode(&mut c, "three", common::LEFT, 3).await;
    let err = c
        .start_episode(start(common::LEFT, "four"))
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::ResourceExhausted);
    assert_eq!(
        c.plan(step("ok", 0.0))
            .await
            .unwrap()
            .into_inner()
            .episode_id,
        "ok"
    );
    server.stop().await;
}
