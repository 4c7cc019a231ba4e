//! A real server on 127.0.0.1:0 (in-process, with the tiny trained model) and its clients.

use skilldiffuser::serve::pb::policy_client::PolicyClient;
use skilldiffuser::serve::pb::{self, observation::Kind};
use skilldiffuser::serve::{ServeConfig, serve};
use std::time::Duration;
use tokio::sync::oneshot;
use tonic::transport::Channel;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;

pub struct Server {
    pub addr: String,
    metrics: String,
    stop: Option<oneshot::Sender<()>>,
    task: tokio::task::JoinHandle<anyhow::Result<()>>,
}

impl Server {
    pub async fn start(edit: impl FnOnce(&mut ServeConfig)) -> Self {
        Self::start_with(super::trained().1.clone(), edit).await
    }

    /// A server for the checkpoint in `checkpoint`.
    pub async fn start_with(
        checkpoint: std::path::PathBuf,
        edit: impl FnOnce(&mut ServeConfig),
    ) -> Self {
        let mut cfg =
            ServeConfig::new(checkpoint, skilldiffuser::policy::language::default_dir()).unwrap();
        edit(&mut cfg);
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let ml = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let (addr, metrics) = (
            format!("http://{}", listener.local_addr().unwrap()),
            ml.local_addr().unwrap().to_string(),
        );
        let (stop, rx) = oneshot::channel::<()>();
        let task = tokio::spawn(serve(listener, Some(ml), cfg, async move {
            let _ = rx.await;
        }));
        Self {
            addr,
            metrics,
            stop: Some(stop),
            task,
        }
    }

    pub async fn client(&self) -> PolicyClient<Channel> {
        let ch = Channel::from_shared(self.addr.clone())
            .unwrap()
            .connect()
            .await
            .unwrap();
        let mut health = HealthClient::new(ch.clone());
        for _ in 0..600 {
            let r = health
                .check(tonic_health::pb::HealthCheckRequest {
                    service: String::new(),
                })
                .await
                .unwrap();
            if r.into_inner().status == ServingStatus::Serving as i32 {
                return PolicyClient::new(ch);
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        panic!("server never became ready");
    }

    pub async fn metrics(&self) -> String {
        use tokio::io::{AsyncReadExt, AsyncWriteExt};
        let mut s = tokio::net::TcpStream::connect(&self.metrics).await.unwrap();
        s.write_all(b"GET /metrics HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
            .await
            .unwrap();
        let mut out = String::new();
        s.read_to_string(&mut out).await.unwrap();
        out
    }

    pub async fn stop(mut self) {
        self.stop.take().unwrap().send(()).unwrap();
        self.task.await.unwrap().unwrap();
    }
}

pub fn state(x: f32, y: f32) -> Option<pb::Observation> {
    Some(pb::Observation {
        kind: Some(Kind::State(pb::StateVector { values: vec![x, y] })),
    })
}

pub async fn start_episode(
    c: &mut PolicyClient<Channel>,
    id: &str,
    instruction: &str,
    seed: u64,
) -> String {
    let r = c
        .start_episode(pb::StartEpisodeRequest {
            episode_id: id.into(),
            instruction: instruction.into(),
            seed: Some(seed),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.seed, seed);
    r.episode_id
}

pub fn step(id: &str, x: f32) -> pb::PlanRequest {
    pb::PlanRequest {
        episode_id: id.into(),
        observation: state(x, 0.0),
        ..Default::default()
    }
}
