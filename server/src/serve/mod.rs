//! The policy server: `skilldiffuser serve`.
//!
//! `serve(listener, metrics_listener, cfg, shutdown)` runs until `shutdown` resolves; `main`
//! passes ctrl-c/SIGTERM, tests pass a oneshot and a listener on `127.0.0.1:0`. Health starts
//! NOT_SERVING and turns SERVING once the model thread has loaded the checkpoint and a warm-up
//! plan has succeeded. On shutdown the server stops accepting, finishes in-flight steps, and
//! returns.

pub mod auth;
pub mod backend;
pub mod batcher;
pub mod call;
pub mod convert;
pub mod episodes;
pub mod error;
pub mod grpc;
pub mod metrics;
pub mod owner;
pub mod pb;
pub mod tls;

use crate::policy::packed::WeightPrecision;
use backend::{Backend, BackendConfig};
use std::future::Future;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;
use tokio::net::TcpListener;

/// Limits on what clients may ask, enforced by the handlers and reported in
/// `PolicyInfo.limits`.
#[derive(Debug, Clone, clap::Args)]
pub struct Limits {
    /// Most live episodes; StartEpisode beyond it gets RESOURCE_EXHAUSTED.
    #[arg(long, env = "SKILLDIFFUSER_MAX_EPISODES", default_value_t = 1024)]
    pub max_episodes: usize,
    /// Seconds an idle episode lives before it is evicted.
    #[arg(long = "episode-ttl-secs", env = "SKILLDIFFUSER_EPISODE_TTL_SECS",
          default_value = "600", value_parser = parse_secs, value_name = "SECS")]
    pub episode_ttl: Duration,
    /// Most episodes computed together in one planner call.
    #[arg(long, env = "SKILLDIFFUSER_MAX_BATCH_SIZE", default_value_t = 64)]
    pub max_batch_size: usize,
    /// Most requests in flight; beyond it, RESOURCE_EXHAUSTED.
    #[arg(long, env = "SKILLDIFFUSER_MAX_IN_FLIGHT", default_value_t = 1024)]
    pub max_in_flight: usize,
    /// Longest instruction, in bytes.
    #[arg(
        long,
        env = "SKILLDIFFUSER_MAX_INSTRUCTION_BYTES",
        default_value_t = 1024
    )]
    pub max_instruction_bytes: usize,
    /// Largest gRPC message, in bytes.
    #[arg(long, env = "SKILLDIFFUSER_MAX_MESSAGE_BYTES", default_value_t = 8 << 20)]
    pub max_message_bytes: usize,
}

/// Everything `serve` needs; its fields are `skilldiffuser serve`'s flags (one owner for their
/// names, defaults and environment variables).
#[derive(Debug, Clone, clap::Args)]
pub struct ServeConfig {
    /// Checkpoint directory (config.json + model.safetensors).
    #[arg(
        long,
        env = "SKILLDIFFUSER_CHECKPOINT",
        default_value = "models/mt10-state"
    )]
    pub checkpoint: PathBuf,
    /// Language encoder directory (where scripts/setup-encoder.sh installs it unless told).
    #[arg(long, env = "SKILLDIFFUSER_LANGUAGE_ENCODER",
          default_value_os_t = crate::policy::language::default_dir())]
    pub language_encoder: PathBuf,
    /// Request limits.
    #[command(flatten)]
    pub limits: Limits,
    /// Extra wait, in milliseconds, for concurrent steps to join a batch. 0: a batch is
    /// whatever queued while the model computed the previous one (no added latency when idle).
    #[arg(long = "max-batch-wait-ms", env = "SKILLDIFFUSER_MAX_BATCH_WAIT_MS",
          default_value = "0", value_parser = parse_millis, value_name = "MS")]
    pub max_batch_wait: Duration,
    /// Warm-up plans before health reports SERVING.
    #[arg(long, env = "SKILLDIFFUSER_WARMUP_RUNS", default_value_t = 1)]
    pub warmup_runs: usize,
    /// Precision of the planning U-Net's weights (bf16 halves the bytes streamed per denoising
    /// step; see docs/speed.md for its cost in plan error and success).
    #[arg(long, env = "SKILLDIFFUSER_WEIGHTS", value_enum, default_value_t = WeightPrecision::F32)]
    pub weights: WeightPrecision,
    /// Default sampler instead of the checkpoint's: `ddpm` or `ddim:K` (requests may still
    /// choose their own).
    #[arg(long, env = "SKILLDIFFUSER_SAMPLER")]
    pub sampler: Option<crate::policy::Sampler>,
    /// Most bytes the instruction-embedding cache keeps (least recently used out first).
    #[arg(long, env = "SKILLDIFFUSER_INSTRUCTION_CACHE_BYTES",
          default_value_t = crate::policy::language::DEFAULT_CACHE_BYTES)]
    pub instruction_cache_bytes: usize,
    /// API keys, and who owns an episode.
    #[command(flatten)]
    pub auth: auth::AuthConfig,
    /// TLS (and mTLS) on the gRPC port.
    #[command(flatten)]
    pub tls: tls::TlsConfig,
    /// Seconds in-flight requests and open streams get after SIGTERM/ctrl-c.
    #[arg(long = "shutdown-grace-secs", env = "SKILLDIFFUSER_SHUTDOWN_GRACE_SECS",
          default_value = "10", value_parser = parse_secs, value_name = "SECS")]
    pub shutdown_grace: Duration,
}

impl ServeConfig {
    /// `skilldiffuser serve`'s defaults (its environment variables included) for `checkpoint`;
    /// an error names a `SKILLDIFFUSER_*` variable that does not parse.
    pub fn new(checkpoint: PathBuf, language_encoder: PathBuf) -> anyhow::Result<Self> {
        #[derive(clap::Parser)]
        struct Flags {
            #[command(flatten)]
            cfg: ServeConfig,
        }
        let mut cfg = <Flags as clap::Parser>::try_parse_from(["serve"])
            .map_err(|e| anyhow::anyhow!("serve settings from the environment: {e}"))?
            .cfg;
        (cfg.checkpoint, cfg.language_encoder) = (checkpoint, language_encoder);
        Ok(cfg)
    }
}

fn parse_secs(s: &str) -> Result<Duration, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && v >= 0.0 => Ok(Duration::from_secs_f64(v)),
        _ => Err(format!("`{s}` is not a number of seconds ≥ 0")),
    }
}

fn parse_millis(s: &str) -> Result<Duration, String> {
    parse_secs(s).map(|d| d / 1000)
}

/// Serves until `shutdown` resolves. Fails if the model cannot be loaded.
pub async fn serve(
    listener: TcpListener,
    metrics_listener: Option<TcpListener>,
    cfg: ServeConfig,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    let metrics = metrics::Metrics::new();
    // Access settings are checked before the model loads: a bad keys file or certificate is
    // a configuration error, reported at once.
    let access = access(&cfg, metrics.errors.clone())?;
    let (reporter, health) = tonic_health::server::health_reporter();
    report(&reporter, tonic_health::ServingStatus::NotServing).await;

    let (service, ready) = policy_service(&cfg, metrics.clone());
    let limits = &cfg.limits;
    let episodes = service.episodes.clone();
    let sweeper = spawn_sweeper(episodes.clone(), limits.episode_ttl);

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

    let load = spawn_health(ready, reporter, stop_tx.clone());

    tracing::info!(addr = %listener.local_addr()?, "listening");
    let server = router(health, service, limits, access)?
        .serve_with_incoming_shutdown(incoming(listener), stop());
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

/// The model thread, the batcher in front of it and the episode store, behind the handlers;
/// with the model's readiness.
fn policy_service(
    cfg: &ServeConfig,
    metrics: Arc<metrics::Metrics>,
) -> (grpc::PolicyService, backend::Readiness) {
    let (backend, ready) = Backend::spawn(BackendConfig {
        checkpoint: cfg.checkpoint.clone(),
        language_encoder: cfg.language_encoder.clone(),
        warmup_runs: cfg.warmup_runs,
        weights: cfg.weights,
        sampler: cfg.sampler,
        instruction_cache_bytes: cfg.instruction_cache_bytes,
    });
    let limits = &cfg.limits;
    let batcher =
        batcher::Batcher::spawn(backend.clone(), limits.max_batch_size, cfg.max_batch_wait);
    let evicted = metrics.evicted_episodes.clone();
    let episodes = episodes::EpisodeStore::new(limits.max_episodes, limits.episode_ttl, move |n| {
        evicted.inc_by(n as u64)
    });
    let service = grpc::PolicyService {
        backend,
        batcher,
        ready: ready.clone(),
        episodes,
        permits: Arc::new(tokio::sync::Semaphore::new(limits.max_in_flight)),
        limits: limits.clone(),
        metrics,
    };
    (service, ready)
}

/// Evicts idle episodes in the background (a step on an expired episode also evicts it).
fn spawn_sweeper(
    episodes: Arc<episodes::EpisodeStore>,
    ttl: Duration,
) -> tokio::task::JoinHandle<()> {
    let period = (ttl / 4).clamp(Duration::from_millis(10), Duration::from_secs(30));
    tokio::spawn(async move {
        let mut tick = tokio::time::interval(period);
        loop {
            tick.tick().await;
            episodes.sweep();
        }
    })
}

/// Health follows the model thread: SERVING once it has loaded and warmed up; a failed load
/// stops the server.
fn spawn_health(
    mut ready: backend::Readiness,
    reporter: tonic_health::server::HealthReporter,
    stop_tx: tokio::sync::watch::Sender<bool>,
) -> tokio::task::JoinHandle<anyhow::Result<()>> {
    tokio::spawn(async move {
        let r = ready
            .wait_for(Option::is_some)
            .await
            .map(|r| r.clone())
            .ok()
            .flatten();
        match r {
            Some(Ok(info)) => {
                tracing::info!(model = %info.model_id, sha256 = %info.sha256, "model loaded and warmed up; serving");
                report(&reporter, tonic_health::ServingStatus::Serving).await;
                Ok(())
            }
            Some(Err(e)) => {
                let _ = stop_tx.send(true);
                Err(anyhow::anyhow!("could not load the model: {e}"))
            }
            None => Err(anyhow::anyhow!("the model thread exited")),
        }
    })
}

/// Sets the health of the policy service and of the server as a whole ("").
async fn report(
    reporter: &tonic_health::server::HealthReporter,
    status: tonic_health::ServingStatus,
) {
    reporter
        .set_service_status(
            <pb::policy_server::PolicyServer<grpc::PolicyService> as tonic::server::NamedService>::NAME,
            status,
        )
        .await;
    reporter.set_service_status("", status).await;
}

/// The router's services, each behind the call layer and, inside it, the auth layer.
type Router = tonic::transport::server::Router<
    tower_layer::Stack<auth::AuthLayer, tower_layer::Stack<call::CallLayer, tower_layer::Identity>>,
>;

/// Who may connect and call: the layers around every call (both count the failures they
/// answer in `errors`) and the server's TLS settings.
struct Access {
    call: call::CallLayer,
    auth: auth::AuthLayer,
    tls: Option<tonic::transport::ServerTlsConfig>,
}

fn access(cfg: &ServeConfig, errors: prometheus::IntCounterVec) -> anyhow::Result<Access> {
    let auth = auth::AuthLayer::new(&cfg.auth, errors.clone())?;
    let tls = cfg.tls.server_config()?;
    tracing::info!(
        tls = tls.is_some(),
        mtls = cfg.tls.tls_client_ca.is_some(),
        api_keys = auth.enabled(),
        episode_owner = ?auth.episode_owner(),
        "access"
    );
    Ok(Access {
        call: call::CallLayer { errors },
        auth,
        tls,
    })
}

/// Health, reflection and the policy service on one router, behind the access layers.
fn router<H: tonic_health::pb::health_server::Health>(
    health: tonic_health::pb::health_server::HealthServer<H>,
    service: grpc::PolicyService,
    limits: &Limits,
    access: Access,
) -> anyhow::Result<Router> {
    // Reflection in both versions: grpcurl speaks v1, Python's grpcio-reflection client v1alpha.
    let reflection = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    // The transport refuses messages over 4× the limit before decoding them (OUT_OF_RANGE);
    // between 1× and 4× the handler answers INVALID_ARGUMENT naming the limit.
    let policy = pb::policy_server::PolicyServer::new(service)
        .max_decoding_message_size(limits.max_message_bytes.saturating_mul(4))
        .max_encoding_message_size(limits.max_message_bytes.saturating_mul(4));
    let mut server = tonic::transport::Server::builder();
    if let Some(tls) = access.tls {
        server = server.tls_config(tls).map_err(|e| {
            anyhow::anyhow!("TLS settings (--tls-cert, --tls-key, --tls-client-ca): {e}")
        })?;
    }
    // The call layer outside the auth layer: a rejected call's status passes through it as
    // it is, and a deadline covers the whole call.
    Ok(server
        .layer(access.call)
        .layer(access.auth)
        .add_service(health)
        .add_service(reflection().build_v1()?)
        .add_service(reflection().build_v1alpha()?)
        .add_service(policy))
}

/// The listener's connections, with TCP_NODELAY: without it, Nagle + delayed ACKs add ~40 ms
/// to every unary round trip.
fn incoming(
    listener: TcpListener,
) -> impl tokio_stream::Stream<Item = std::io::Result<tokio::net::TcpStream>> {
    tokio_stream::StreamExt::map(
        tokio_stream::wrappers::TcpListenerStream::new(listener),
        |s| {
            s.and_then(|s| {
                s.set_nodelay(true)?;
                Ok(s)
            })
        },
    )
}
