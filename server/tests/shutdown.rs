//! `skilldiffuser serve` as users start it: the real binary, stopped with SIGTERM mid-plan.

mod common;

use skilldiffuser::serve::pb::{self, policy_client::PolicyClient};
use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::Duration;

/// A model whose DDPM-200 replan takes about half a second (U-Net dim 64; weights barely trained:
/// only the time matters here).
fn slow_checkpoint(dir: &std::path::Path) -> std::path::PathBuf {
    let config = r#"{"model": {"unet": {"dim": 64}, "skill_predictor": {"dim": 32, "mlp_dim": 64, "skill_dim": 32}},
                     "training": {"steps": 2, "batch_size": 4, "checkpoint_every": 0}}"#;
    common::train_left_right(dir, "slow", config, 2, 10)
}

/// `skilldiffuser serve` on an ephemeral port, its log on a pipe.
fn spawn_server(checkpoint: &std::path::Path) -> std::process::Child {
    Command::new(env!("CARGO_BIN_EXE_skilldiffuser"))
        .args([
            "serve",
            "--addr",
            "127.0.0.1:0",
            "--metrics-addr",
            "off",
            "--checkpoint",
        ])
        .arg(checkpoint)
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_finishes_the_in_flight_plan_then_exits_cleanly() {
    let tmp = tempfile::tempdir().unwrap();
    let ck = slow_checkpoint(tmp.path());
    let mut child = spawn_server(&ck);
    let (tx, rx) = std::sync::mpsc::channel::<String>();
    let stderr = child.stderr.take().unwrap();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            eprintln!("server: {line}");
            let _ = tx.send(line);
        }
    });
    let addr = loop {
        let line = rx
            .recv_timeout(Duration::from_secs(60))
            .expect("the server logs its address");
        if let Some(rest) = line.split("listening addr=").nth(1) {
            break rest.trim().to_owned();
        }
    };
    let mut c = loop {
        if let Ok(c) = PolicyClient::connect(format!("http://{addr}")).await
            && c.clone()
                .get_policy_info(pb::GetPolicyInfoRequest {})
                .await
                .is_ok()
        {
            break c;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    let probe = |addr: &str| {
        Command::new(env!("CARGO_BIN_EXE_skilldiffuser"))
            .args(["health", "--addr", addr])
            .output()
            .unwrap()
    };
    assert!(
        probe(&addr).status.success(),
        "`skilldiffuser health` says SERVING"
    );
    let id = c
        .start_episode(pb::StartEpisodeRequest {
            episode_id: "drain".into(),
            instruction: common::LEFT.into(),
            seed: Some(1),
        })
        .await
        .unwrap()
        .into_inner()
        .episode_id;
    let obs = Some(pb::Observation {
        kind: Some(pb::observation::Kind::State(pb::StateVector {
            values: vec![0.0, 0.0],
        })),
    });
    let req = pb::PlanRequest {
        episode_id: id,
        observation: obs,
        force_replan: true,
        ..Default::default()
    };
    let t0 = std::time::Instant::now();
    let in_flight = tokio::spawn({
        let mut c = c.clone();
        async move { c.plan(req).await }
    });
    tokio::time::sleep(Duration::from_millis(100)).await;
    assert!(
        !in_flight.is_finished(),
        "the plan is still being computed when SIGTERM arrives"
    );
    let kill = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(kill.success());
    let reply = in_flight
        .await
        .unwrap()
        .expect("the in-flight plan completes despite the shutdown");
    eprintln!("plan took {:?}", t0.elapsed());
    assert!(reply.into_inner().skill.unwrap().replanned);
    let status = child.wait().unwrap();
    assert!(status.success(), "exit status {status:?}");
    assert!(
        PolicyClient::connect(format!("http://{addr}"))
            .await
            .is_err(),
        "no longer accepting"
    );
}

#[test]
fn sigterm_stops_a_server_whose_stderr_reader_has_gone() {
    // A supervisor that reads the server's log and dies: every later log line fails with EPIPE.
    // That once panicked the task that turns SIGTERM into a shutdown (tracing reported the failed
    // write with `eprintln!`), and the server ran on until SIGKILL.
    let tmp = tempfile::tempdir().unwrap();
    let ck = slow_checkpoint(tmp.path());
    let mut child = spawn_server(&ck);
    let mut stderr = BufReader::new(child.stderr.take().unwrap());
    let mut line = String::new();
    while !line.contains("serving") {
        line.clear();
        assert!(
            stderr.read_line(&mut line).unwrap() > 0,
            "the server exited early"
        );
    }
    drop(stderr);
    let kill = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(kill.success());
    let deadline = std::time::Instant::now() + Duration::from_secs(20);
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if std::time::Instant::now() > deadline {
            let _ = child.kill();
            panic!("still running 20 s after SIGTERM");
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    assert!(status.success(), "exit status {status:?}");
}
