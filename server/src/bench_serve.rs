//! `skilldiffuser bench-serve`: serving latency and throughput on loopback.
//!
//! Starts the real server in-process on `127.0.0.1:0` with a checkpoint and drives it with the
//! real gRPC client: per-step (no replan) and replan round trips, unary and streaming; then, with
//! 1, 4, 16 and 64 concurrent episodes (each on its own connection, like separate environment
//! processes), the batcher's effect on throughput: Plan calls per second at the model's own replan
//! cadence, and replans per second when every call replans.

use crate::serve::pb::{self, policy_client::PolicyClient};
use crate::serve::{ServeConfig, serve};
use std::path::PathBuf;
use std::time::{Duration, Instant};
use tonic::transport::Channel;

/// `skilldiffuser bench-serve` flags.
#[derive(Debug, Clone, clap::Args)]
pub struct BenchServeArgs {
    /// Checkpoint to serve.
    #[arg(long, default_value = "models/mt10-state")]
    pub checkpoint: PathBuf,
    /// Language encoder directory (default: where scripts/setup-encoder.sh installs it).
    #[arg(long)]
    pub language_encoder: Option<PathBuf>,
    /// Steps per latency run (every `replan_every`-th step replans).
    #[arg(long, default_value_t = 140)]
    pub steps: usize,
    /// Concurrent episode counts for the throughput runs.
    #[arg(long, value_delimiter = ',', default_value = "1,4,16,64")]
    pub concurrency: Vec<usize>,
    /// Replans per episode in each throughput run (at the model's cadence, the episode makes
    /// `replans × replan_every` calls).
    #[arg(long, default_value_t = 10)]
    pub replans: usize,
}

fn pct(mut v: Vec<f64>, p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * p).round() as usize]
}

fn request(id: &str, dim: usize, force: bool) -> pb::PlanRequest {
    let obs = pb::Observation {
        kind: Some(pb::observation::Kind::State(pb::StateVector {
            values: vec![0.0; dim],
        })),
    };
    pb::PlanRequest {
        episode_id: id.into(),
        observation: Some(obs),
        force_replan: force,
        ..Default::default()
    }
}

async fn start(c: &mut PolicyClient<Channel>, id: &str, instruction: &str) -> anyhow::Result<()> {
    let req = pb::StartEpisodeRequest {
        episode_id: id.into(),
        instruction: instruction.into(),
        seed: Some(0),
    };
    c.start_episode(req).await?;
    Ok(())
}

/// Round trips (ms) of steps that did not / did replan.
type Split = (Vec<f64>, Vec<f64>);

async fn unary(
    c: &mut PolicyClient<Channel>,
    dim: usize,
    steps: usize,
    instr: &str,
) -> anyhow::Result<Split> {
    start(c, "bench-unary", instr).await?;
    let (mut step, mut replan) = (Vec::new(), Vec::new());
    for _ in 0..steps {
        let t = Instant::now();
        let r = c
            .plan(request("bench-unary", dim, false))
            .await?
            .into_inner();
        let ms = t.elapsed().as_secs_f64() * 1e3;
        if r.skill.is_some_and(|s| s.replanned) {
            replan.push(ms)
        } else {
            step.push(ms)
        }
    }
    Ok((step, replan))
}

async fn stream(
    c: &mut PolicyClient<Channel>,
    dim: usize,
    steps: usize,
    instr: &str,
) -> anyhow::Result<Split> {
    let (tx, rx) = tokio::sync::mpsc::channel(1);
    let mut first = request("bench-stream", dim, false);
    first.instruction = instr.into();
    tx.send(first).await?;
    let mut replies = c
        .plan_stream(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await?
        .into_inner();
    let (mut step, mut replan) = (Vec::new(), Vec::new());
    let mut t = Instant::now();
    for i in 0..steps {
        let r = replies
            .message()
            .await?
            .ok_or_else(|| anyhow::anyhow!("stream ended early"))?;
        let ms = t.elapsed().as_secs_f64() * 1e3;
        if r.skill.is_some_and(|s| s.replanned) {
            replan.push(ms)
        } else {
            step.push(ms)
        }
        if i + 1 < steps {
            t = Instant::now();
            tx.send(request("", dim, false)).await?;
        }
    }
    Ok((step, replan))
}

/// Plan calls per second over `n` concurrent episodes of `calls` calls each; `force` makes every
/// call replan. Each episode has its own connection.
async fn throughput(
    addr: &str,
    dim: usize,
    n: usize,
    calls: usize,
    force: bool,
    instr: &str,
) -> anyhow::Result<f64> {
    let mut clients = Vec::with_capacity(n);
    for i in 0..n {
        let mut c = PolicyClient::new(Channel::from_shared(addr.to_owned())?.connect().await?);
        let id = format!("bench-tp-{force}-{n}-{i}");
        start(&mut c, &id, instr).await?;
        clients.push((c, id));
    }
    let t = Instant::now();
    let mut tasks = Vec::new();
    for (mut c, id) in clients {
        tasks.push(tokio::spawn(async move {
            for _ in 0..calls {
                c.plan(request(&id, dim, force)).await?;
            }
            anyhow::Ok(())
        }));
    }
    for task in tasks {
        task.await??;
    }
    Ok((n * calls) as f64 / t.elapsed().as_secs_f64())
}

/// Runs the benchmark and prints the tables.
pub fn run(args: &BenchServeArgs) -> anyhow::Result<()> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    rt.block_on(async {
        let enc = args
            .language_encoder
            .clone()
            .unwrap_or_else(crate::policy::language::default_dir);
        let mut cfg = ServeConfig::new(args.checkpoint.clone(), enc)?;
        cfg.limits.max_batch_size = 64;
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
        let addr = format!("http://{}", listener.local_addr()?);
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let server = tokio::spawn(serve(listener, None, cfg, async move {
            let _ = stopped.await;
        }));
        let ch = Channel::from_shared(addr.clone())?.connect().await?;
        let mut c = PolicyClient::new(ch);
        let Some(info) = wait_for_info(&mut c, &server).await? else {
            server.await??;
            anyhow::bail!("the server stopped before serving")
        };
        let dim = info
            .observation
            .as_ref()
            .map_or(0, |o| o.shape.iter().product::<u32>() as usize);
        let instr = info
            .training_instructions
            .first()
            .cloned()
            .unwrap_or_else(|| "reach the goal".into());
        println!(
            "model {} ({}), sampler {:?}",
            info.model_id,
            &info.checkpoint_sha256[..12],
            info.default_sampler
        );
        println!("\n| mode | step (no replan) p50 / p90 ms | replan p50 / p90 ms |\n|---|---|---|");
        for (name, (s, r)) in [
            ("unary", unary(&mut c, dim, args.steps, &instr).await?),
            ("stream", stream(&mut c, dim, args.steps, &instr).await?),
        ] {
            println!(
                "| {name} | {:.2} / {:.2} | {:.1} / {:.1} |",
                pct(s.clone(), 0.5),
                pct(s, 0.9),
                pct(r.clone(), 0.5),
                pct(r, 0.9)
            );
        }
        println!(
            "\n| concurrent episodes | Plan calls/s (replan every {}) | × one | replans/s (every call) | × one |\n|---|---|---|---|---|",
            info.replan_every
        );
        let cadence = args.replans * info.replan_every.max(1) as usize;
        let (mut base_calls, mut base_replans) = (None, None);
        for &n in &args.concurrency {
            let calls = throughput(&addr, dim, n, cadence, false, &instr).await?;
            let replans = throughput(&addr, dim, n, args.replans, true, &instr).await?;
            let (bc, br) = (
                *base_calls.get_or_insert(calls),
                *base_replans.get_or_insert(replans),
            );
            println!(
                "| {n} | {calls:.0} | {:.2} | {replans:.1} | {:.2} |",
                calls / bc,
                replans / br
            );
        }
        let _ = stop.send(());
        server.await??;
        Ok(())
    })
}

/// The served model's info once it has loaded, or `None` if the server stopped instead.
async fn wait_for_info(
    c: &mut PolicyClient<Channel>,
    server: &tokio::task::JoinHandle<anyhow::Result<()>>,
) -> anyhow::Result<Option<pb::PolicyInfo>> {
    loop {
        match c.get_policy_info(pb::GetPolicyInfoRequest {}).await {
            Ok(i) => return Ok(Some(i.into_inner())),
            // Still loading, unless the server has stopped (a load error ends it).
            Err(s) if s.code() == tonic::Code::Unavailable && !server.is_finished() => {
                tokio::time::sleep(Duration::from_millis(50)).await
            }
            Err(_) if server.is_finished() => return Ok(None),
            Err(s) => anyhow::bail!("{s}"),
        }
    }
}
