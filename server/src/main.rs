//! The `skilldiffuser` command: `serve`, `train`, `bench`.
#![warn(clippy::undocumented_unsafe_blocks)]

use clap::{Parser, Subcommand};
use skilldiffuser::bench::BenchArgs;
use skilldiffuser::policy::language::{LanguageEncoder, default_dir};
use skilldiffuser::serve::ServeConfig;
use skilldiffuser::train::{TrainJob, model_config, train};
use std::path::PathBuf;
use std::process::ExitCode;

/// SkillDiffuser: skill-conditioned diffusion planning, trained and served on CPU.
#[derive(Parser)]
#[command(version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Serve a checkpoint over gRPC (health, reflection, Prometheus metrics).
    Serve(Box<ServeArgs>),
    /// Train a model on a dataset written by `skilldiffuser-collect` (see docs/dataset.md).
    Train(TrainArgs),
    /// Time one replan for the default and the paper's network (random weights).
    Bench(BenchArgs),
    /// Exit 0 if the server at --addr reports SERVING (a container health probe).
    Health(HealthArgs),
    /// Serving latency (step, replan; unary, stream) and batching throughput on loopback.
    BenchServe(skilldiffuser::bench_serve::BenchServeArgs),
    /// Time the trainer's step for model configs on synthetic data.
    BenchTrain(skilldiffuser::bench_train::BenchTrainArgs),
    /// How much the skill predictor's output depends on the instruction, on dataset histories.
    ProbeSkills(skilldiffuser::probe::ProbeArgs),
}

/// `skilldiffuser serve`.
#[derive(clap::Args)]
struct ServeArgs {
    /// What to serve and how (the flags are the config's own: `serve::ServeConfig`).
    #[command(flatten)]
    cfg: ServeConfig,
    /// gRPC address. Binds loopback unless told otherwise.
    #[arg(long, env = "SKILLDIFFUSER_ADDR", default_value = "127.0.0.1:50051")]
    addr: String,
    /// Prometheus `/metrics` address, or `off`.
    #[arg(
        long,
        env = "SKILLDIFFUSER_METRICS_ADDR",
        default_value = "127.0.0.1:9090"
    )]
    metrics_addr: String,
    /// Log format.
    #[arg(
        long,
        env = "SKILLDIFFUSER_LOG_FORMAT",
        value_enum,
        default_value = "human"
    )]
    log_format: LogFormat,
    /// Threads for planning's matrix products (candle's and the packed U-Net kernels'; a
    /// batch's large products split their weight panels between them). Default 1, or
    /// `RAYON_NUM_THREADS`.
    #[arg(long, env = "SKILLDIFFUSER_THREADS")]
    threads: Option<usize>,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum LogFormat {
    Human,
    Json,
}

/// `skilldiffuser health`.
#[derive(clap::Args)]
struct HealthArgs {
    /// Server address.
    #[arg(long, env = "SKILLDIFFUSER_ADDR", default_value = "127.0.0.1:50051")]
    addr: String,
    /// Seconds to wait for an answer.
    #[arg(long, default_value_t = 3.0)]
    timeout_secs: f64,
    /// Speak TLS, trusting the server certificate's CA (PEM).
    #[arg(long, env = "SKILLDIFFUSER_TLS_CA", value_name = "FILE")]
    tls_ca: Option<PathBuf>,
    /// The name the server certificate must carry (default: the host of --addr).
    #[arg(long, env = "SKILLDIFFUSER_TLS_DOMAIN", requires = "tls_ca")]
    tls_domain: Option<String>,
    /// Client certificate (PEM), for a server that requires one (--tls-client-ca).
    #[arg(long, env = "SKILLDIFFUSER_TLS_CLIENT_CERT", value_name = "FILE",
          requires_all = ["tls_ca", "tls_client_key"])]
    tls_client_cert: Option<PathBuf>,
    /// The client certificate's private key (PEM).
    #[arg(
        long,
        env = "SKILLDIFFUSER_TLS_CLIENT_KEY",
        value_name = "FILE",
        requires = "tls_client_cert"
    )]
    tls_client_key: Option<PathBuf>,
    /// API key, for a server started with --auth-health (the first, if the variable holds the
    /// server's comma-separated list).
    #[arg(
        long,
        env = "SKILLDIFFUSER_API_KEY",
        value_delimiter = ',',
        value_name = "KEY",
        hide_env_values = true
    )]
    api_key: Vec<String>,
}

impl HealthArgs {
    /// The endpoint for --addr, with TLS if --tls-ca is given.
    fn endpoint(&self) -> anyhow::Result<tonic::transport::Endpoint> {
        use tonic::transport::{Certificate, ClientTlsConfig, Endpoint, Identity};
        let read = |p: &PathBuf| {
            std::fs::read(p).map_err(|e| anyhow::anyhow!("reading {}: {e}", p.display()))
        };
        let Some(ca) = &self.tls_ca else {
            return Ok(Endpoint::from_shared(format!("http://{}", self.addr))?);
        };
        let mut tls = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(read(ca)?));
        if let Some(name) = &self.tls_domain {
            tls = tls.domain_name(name);
        }
        if let (Some(cert), Some(key)) = (&self.tls_client_cert, &self.tls_client_key) {
            tls = tls.identity(Identity::from_pem(read(cert)?, read(key)?));
        }
        Ok(Endpoint::from_shared(format!("https://{}", self.addr))?.tls_config(tls)?)
    }
}

fn health(a: HealthArgs) -> anyhow::Result<()> {
    use tonic_health::pb::{
        HealthCheckRequest, health_check_response::ServingStatus, health_client::HealthClient,
    };
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    rt.block_on(async {
        let timeout = std::time::Duration::from_secs_f64(a.timeout_secs);
        let ch = a.endpoint()?.connect_timeout(timeout).timeout(timeout);
        let mut c = HealthClient::new(
            ch.connect()
                .await
                .map_err(|e| anyhow::anyhow!("{}: {e:?}", a.addr))?,
        );
        let mut req = tonic::Request::new(HealthCheckRequest {
            service: String::new(),
        });
        if let Some(key) = a.api_key.first() {
            req.metadata_mut()
                .insert("authorization", format!("Bearer {key}").parse()?);
        }
        let s = c.check(req).await?.into_inner().status;
        anyhow::ensure!(
            s == ServingStatus::Serving as i32,
            "{} is {:?}",
            a.addr,
            ServingStatus::try_from(s).unwrap_or(ServingStatus::Unknown)
        );
        println!("SERVING");
        Ok(())
    })
}

/// `skilldiffuser train`.
#[derive(clap::Args)]
struct TrainArgs {
    /// Dataset directory (with manifest.json).
    #[arg(long, env = "SKILLDIFFUSER_DATA")]
    data: PathBuf,
    /// JSON config: {"model": {...}, "training": {...}}; omitted fields take their defaults and
    /// the observation/action specs come from the dataset.
    #[arg(long, env = "SKILLDIFFUSER_CONFIG")]
    config: Option<PathBuf>,
    /// Checkpoint directory to write (config.json, model.safetensors, training/).
    #[arg(long, env = "SKILLDIFFUSER_OUT")]
    out: PathBuf,
    /// Continue the training run whose checkpoint is in --out.
    #[arg(long)]
    resume: bool,
    /// Override training.steps (e.g. to extend a resumed run).
    #[arg(long)]
    steps: Option<u64>,
    /// Override training.threads: data-parallel shards of each batch, one thread each (a
    /// resumed run continues bit-identically only with the thread count it started with).
    #[arg(long)]
    threads: Option<usize>,
    /// Language encoder directory (default: where scripts/setup-encoder.sh installs it).
    #[arg(long, env = "SKILLDIFFUSER_LANGUAGE_ENCODER")]
    language_encoder: Option<PathBuf>,
    /// EfficientNet-Lite0 weights for image models (default: where scripts/setup-encoder.sh
    /// installs them).
    #[arg(long, env = "SKILLDIFFUSER_IMAGE_ENCODER")]
    image_encoder: Option<PathBuf>,
    /// No progress output.
    #[arg(long)]
    quiet: bool,
}

fn init_logs(format: LogFormat) {
    let filter =
        tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        // A log line that cannot be written (stderr a closed pipe) is dropped; reporting it
        // would `eprintln!` to the same stderr and panic the task that logged, e.g. the one that
        // turns SIGTERM into a shutdown, leaving the server running.
        .log_internal_errors(false)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()));
    match format {
        LogFormat::Human => builder.init(),
        LogFormat::Json => builder.json().init(),
    }
}

/// Resolves on ctrl-c or SIGTERM.
async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    tokio::select! { () = ctrl_c => {}, () = term => {} }
    tracing::info!("shutdown signal received: finishing in-flight requests");
}

fn serve(a: ServeArgs) -> anyhow::Result<()> {
    init_logs(a.log_format);
    let cfg = a.cfg;
    if !cfg.checkpoint.join("config.json").exists() {
        anyhow::bail!(
            "no checkpoint at {} — train one with `skilldiffuser train --data DIR --out {}` (see README), \
             or pass --checkpoint DIR",
            cfg.checkpoint.display(),
            cfg.checkpoint.display()
        );
    }
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    rt.block_on(async move {
        let listener = tokio::net::TcpListener::bind(&a.addr)
            .await
            .map_err(|e| anyhow::anyhow!("binding {}: {e}", a.addr))?;
        let metrics = match a.metrics_addr.as_str() {
            "off" => None,
            addr => Some(
                tokio::net::TcpListener::bind(addr)
                    .await
                    .map_err(|e| anyhow::anyhow!("binding {addr}: {e}"))?,
            ),
        };
        if let Some(m) = &metrics {
            tracing::info!(addr = %m.local_addr()?, "metrics at /metrics");
        }
        skilldiffuser::serve::serve(listener, metrics, cfg, shutdown_signal()).await
    })
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Serve(a) => serve(*a),
        Command::Train(a) => {
            skilldiffuser::keep_freed_memory();
            let job = TrainJob {
                data: a.data,
                config: a.config,
                out: a.out.clone(),
                resume: a.resume,
                steps: a.steps,
                threads: a.threads,
                quiet: a.quiet,
                image_encoder: a.image_encoder,
            };
            let max_tokens = model_config(&job)?.language.max_tokens;
            let enc =
                LanguageEncoder::load(&a.language_encoder.unwrap_or_else(default_dir), max_tokens)?;
            let s = train(&job, &enc)?;
            eprintln!(
                "trained {} steps in {:.0} s (diffusion {:.4}, commitment {:.4}, inverse {:.4}); checkpoint: {}",
                s.steps,
                s.seconds,
                s.last.diffusion,
                s.last.commitment,
                s.last.inverse,
                a.out.display()
            );
            Ok(())
        }
        Command::Bench(a) => skilldiffuser::bench::run(&a),
        Command::Health(a) => health(a),
        Command::BenchServe(a) => skilldiffuser::bench_serve::run(&a),
        Command::BenchTrain(a) => {
            skilldiffuser::keep_freed_memory();
            skilldiffuser::bench_train::run(&a)
        }
        Command::ProbeSkills(a) => skilldiffuser::probe::run(&a),
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let threads = match &cli.command {
        Command::Serve(a) => a.threads,
        Command::Bench(a) => a.threads,
        _ => None,
    };
    // One thread is fastest for the trainer's small kernels on 2 cores
    // (shared/reference/rust-stack.md); serving and bench take `--threads`.
    let threads = threads.map(|n| n.max(1).to_string());
    if threads.is_some() || std::env::var_os("RAYON_NUM_THREADS").is_none() {
        // SAFETY: set before any other thread exists (parsing the command line starts none).
        unsafe { std::env::set_var("RAYON_NUM_THREADS", threads.as_deref().unwrap_or("1")) };
    }
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        // candle runs large element-wise ops on a pool of its own (CANDLE_NUM_THREADS − 1 threads,
        // default from RAYON_NUM_THREADS) that spins after each op; beside rayon's workers it was
        // a third busy thread on two cores (`bench --threads 2`, paper B16: 554 → 509 ms, median
        // of five interleaved runs; docs/speed.md). Element-wise ops give the same bits either way.
        // SAFETY: as above, no other thread exists yet.
        unsafe { std::env::set_var("CANDLE_NUM_THREADS", "1") };
    }
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
