//! The policy server: `skilldiffuser serve`.
//!
//! `serve(listener, metrics_listener, cfg, shutdown)` runs until `shutdown` resolves; `main`
//! passes ctrl-c/SIGTERM, tests pass a oneshot and a listener on `127.0.0.1:0`. Health starts
//! NOT_SERVING and turns SERVING once the model thread has loaded the checkpoint and a warm-up
//! plan has succeeded. On shutdown the server stops accepting, finishes in-flight steps, and
//! returns.

pub mod backend;
pub mod batcher;
pub mod convert;
pub mod episodes;
pub mod error;
pub mod grpc;
pub mod metrics;
pub mod pb;

use crate::policy::packed::WeightPrecision;
use backend::{Backend, BackendConfig};
use std::future::Future;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;
use tokio::net::TcpListener;

/// Everything `serve` needs.
#[derive(Debug, Clone)]
pub struct ServeConfig {
    /// Checkpoint directory.
    pub checkpoint: PathBuf,
    /// Language encoder directory.
    pub language_encoder: PathBuf,
    /// Most live episodes.
    pub max_episodes: usize,
    /// Idle time after which an episode is evicted.
    pub episode_ttl: Duration,
    /// Most episodes per planner batch.
    pub max_batch_size: usize,
    /// Longest wait for a batch to fill.
    pub max_batch_wait: Duration,
    /// Most requests in flight.
    pub max_in_flight: usize,
    /// Longest instruction, bytes.
    pub max_instruction_bytes: usize,
    /// Largest request message, bytes.
    pub max_message_bytes: usize,
    /// Warm-up plans before reporting SERVING.
    pub warmup_runs: usize,
    /// Precision of the planning U-Net's packed weights.
    pub weights: WeightPrecision,
    /// Default sampler instead of the checkpoint's.
    pub sampler: Option<crate::policy::Sampler>,
    /// After a shutdown signal, how long in-flight requests and open streams may take.
    pub shutdown_grace: Duration,
}

impl ServeConfig {
    /// Defaults for everything but where the model is.
    pub fn new(checkpoint: PathBuf, language_encoder: PathBuf) -> Self {
        Self {
            checkpoint,
            language_encoder,
            max_episodes: 1024,
            episode_ttl: Duration::from_secs(600),
            max_batch_size: 64,
            max_batch_wait: Duration::ZERO,
            max_in_flight: 1024,
            max_instruction_bytes: 1024,
            max_message_bytes: 8 << 20,
            warmup_runs: 1,
            weights: WeightPrecision::F32,
            sampler: None,
            shutdown_grace: Duration::from_secs(10),
        }
    }
}

/// Serves until `shutdown` resolves. Fails if the model cannot be loaded.
pub async fn serve(
    listener: TcpListener,
    metrics_listener: Option<TcpListener>,
    cfg: ServeConfig,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    let metrics = metrics::Metrics::new();
    let (reporter, health) = tonic_health::server::health_reporter();
    reporter
        .set_not_serving::<pb::policy_server::PolicyServer<grpc::PolicyService>>()
        .await;
    reporter
        .set_service_status("", tonic_health::ServingStatus::NotServing)
        .await;

    let (backend, mut ready) = Backend::spawn(BackendConfig {
        checkpoint: cfg.checkpoint.clone(),
        language_encoder: cfg.language_encoder.clone(),
        warmup_runs: cfg.warmup_runs,
        weights: cfg.weights,
        sampler: cfg.sampler,
    });
    let batcher = batcher::Batcher::spawn(backend.clone(), cfg.max_batch_size, cfg.max_batch_wait);
    let evicted = metrics.evicted_episodes.clone();
    let episodes = episodes::EpisodeStore::new(cfg.max_episodes, cfg.episode_ttl, move |n| {
        evicted.inc_by(n as u64)
    });
    let service = grpc::PolicyService {
        backend,
        batcher,
        ready: ready.clone(),
        episodes: episodes.clone(),
        permits: Arc::new(tokio::sync::Semaphore::new(cfg.max_in_flight)),
        limits: convert::RequestLimits {
            max_instruction_bytes: cfg.max_instruction_bytes,
            max_message_bytes: cfg.max_message_bytes,
        },
        info_limits: pb::Limits {
            max_episodes: cfg.max_episodes as u32,
            episode_idle_ttl_ms: cfg.episode_ttl.as_millis() as u64,
            max_instruction_bytes: cfg.max_instruction_bytes as u32,
            max_instruction_tokens: 0,
            max_batch_size: cfg.max_batch_size as u32,
            max_message_bytes: cfg.max_message_bytes as u64,
            max_in_flight: cfg.max_in_flight as u32,
        },
        metrics: metrics.clone(),
    };

    // Evict idle episodes in the background (a step on an expired episode also evicts it).
    let sweeper = tokio::spawn({
        let episodes = episodes.clone();
        let period =
            (cfg.episode_ttl / 4).clamp(Duration::from_millis(10), Duration::from_secs(30));
        async move {
            let mut tick = tokio::time::interval(period);
            loop {
                tick.tick().await;
                episodes.sweep();
            }
        }
    });

    // Shutdown fans out to the gRPC server, the metrics server, and a failed model load.
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let stop = move || {
        let mut rx = stop_rx.clone();
        async move {
            let _ = rx.wait_for(|s| *s).await;
        }
    };
    tokio::spawn({
        let stop_tx = stop_tx.clone();
        async move {
            shutdown.await;
            let _ = stop_tx.send(true);
        }
    });
    let metrics_task =
        metrics_listener.map(|l| tokio::spawn(metrics::serve(l, metrics.clone(), stop())));

    // Health follows the model thread.
    let load = tokio::spawn({
        let stop_tx = stop_tx.clone();
        async move {
            let r = ready
                .wait_for(Option::is_some)
                .await
                .map(|r| r.clone())
                .ok()
                .flatten();
            match r {
                Some(Ok(info)) => {
                    tracing::info!(model = %info.model_id, sha256 = %info.sha256, "model loaded and warmed up; serving");
                    reporter
                        .set_serving::<pb::policy_server::PolicyServer<grpc::PolicyService>>()
                        .await;
                    reporter
                        .set_service_status("", tonic_health::ServingStatus::Serving)
                        .await;
                    Ok(())
                }
                Some(Err(e)) => {
                    let _ = stop_tx.send(true);
                    Err(anyhow::anyhow!("could not load the model: {e}"))
                }
                None => Err(anyhow::anyhow!("the model thread exited")),
            }
        }
    });

    // Reflection in both versions: grpcurl speaks v1, Python's grpcio-reflection client v1alpha.
    let reflection = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    let (reflection_v1, reflection_v1alpha) =
        (reflection().build_v1()?, reflection().build_v1alpha()?);
    // The transport refuses messages over 4× the limit before decoding them (OUT_OF_RANGE);
    // between 1× and 4× the handler answers INVALID_ARGUMENT naming the limit.
    let policy = pb::policy_server::PolicyServer::new(service)
        .max_decoding_message_size(cfg.max_message_bytes.saturating_mul(4))
        .max_encoding_message_size(cfg.max_message_bytes.saturating_mul(4));
    tracing::info!(addr = %listener.local_addr()?, "listening");
    // Without TCP_NODELAY, Nagle + delayed ACKs add ~40 ms to every unary round trip.
    let incoming = tokio_stream::StreamExt::map(
        tokio_stream::wrappers::TcpListenerStream::new(listener),
        |s| {
            s.and_then(|s| {
                s.set_nodelay(true)?;
                Ok(s)
            })
        },
    );
    let server = tonic::transport::Server::builder()
        .add_service(health)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(policy)
        .serve_with_incoming_shutdown(incoming, stop());
    // Graceful shutdown waits for every open stream; a client that keeps a stream open (a
    // health watch, an idle PlanStream) gets `shutdown_grace`, then is cut off.
    let grace = cfg.shutdown_grace;
    let deadline = async move {
        stop().await;
        tokio::time::sleep(grace).await;
    };
    tokio::select! {
        r = server => r?,
        () = deadline => tracing::warn!(?grace, "shutdown grace period over: closing the remaining streams"),
    }
    sweeper.abort();
    if let Some(t) = metrics_task {
        let _ = t.await;
    }
    if load.is_finished() {
        load.await??;
    } else {
        load.abort();
    }
    tracing::info!("shut down");
    Ok(())
}
