//! `skilldiffuser bench-serve`: serving latency and throughput on loopback.
//!
//! Starts the real server in-process on `127.0.0.1:0` with a checkpoint and drives it with the
//! real gRPC client: per-step (no replan) and replan round trips, unary and streaming; then
//! replans per second with 1, 4, 16 and 64 concurrent episodes (the batcher's effect).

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
    /// Replans per episode in each throughput run.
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

async fn throughput(
    c: &PolicyClient<Channel>,
    dim: usize,
    n: usize,
    replans: usize,
    instr: &str,
) -> anyhow::Result<f64> {
    let t = Instant::now();
    let mut tasks = Vec::new();
    for i in 0..n {
        let mut c = c.clone();
        let instr = instr.to_owned();
        tasks.push(tokio::spawn(async move {
            let id = format!("bench-tp-{n}-{i}");
            start(&mut c, &id, &instr).await?;
            for _ in 0..replans {
                c.plan(request(&id, dim, true)).await?;
            }
            anyhow::Ok(())
        }));
    }
    for task in tasks {
        task.await??;
    }
    Ok((n * replans) as f64 / t.elapsed().as_secs_f64())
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
        let mut cfg = ServeConfig::new(args.checkpoint.clone(), enc);
        cfg.max_batch_size = 64;
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
        let addr = format!("http://{}", listener.local_addr()?);
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let server = tokio::spawn(serve(listener, None, cfg, async move {
            let _ = stopped.await;
        }));
        let ch = Channel::from_shared(addr)?.connect().await?;
        let mut c = PolicyClient::new(ch);
        let info = loop {
            match c.get_policy_info(pb::GetPolicyInfoRequest {}).await {
                Ok(i) => break i.into_inner(),
                Err(s) if s.code() == tonic::Code::Unavailable => {
                    tokio::time::sleep(Duration::from_millis(50)).await
                }
                Err(s) => anyhow::bail!("{s}"),
            }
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
        println!("\n| concurrent episodes | replans/s | × one episode |\n|---|---|---|");
        let mut base = None;
        for &n in &args.concurrency {
            let rate = throughput(&c, dim, n, args.replans, &instr).await?;
            let b = *base.get_or_insert(rate);
            println!("| {n} | {rate:.1} | {:.2} |", rate / b);
        }
        let _ = stop.send(());
        server.await??;
        Ok(())
    })
}
