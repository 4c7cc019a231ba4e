//! Prometheus metrics, served as text on their own port at `/metrics`.

use prometheus::{
    Encoder, HistogramOpts, HistogramVec, IntCounter, IntCounterVec, IntGauge, Opts, Registry,
    TextEncoder,
};
use std::future::Future;
use std::sync::Arc;

/// Every metric the server exports.
pub struct Metrics {
    registry: Registry,
    /// Latency per RPC, seconds.
    pub rpc_seconds: HistogramVec,
    /// Latency per planner stage, seconds.
    pub stage_seconds: HistogramVec,
    /// Episodes per planner batch.
    pub batch_size: HistogramVec,
    /// Live episodes.
    pub active_episodes: IntGauge,
    /// Episodes evicted for being idle.
    pub evicted_episodes: IntCounter,
    /// Failed requests by status code.
    pub errors: IntCounterVec,
    /// Bytes the instruction-embedding cache holds.
    pub instruction_cache_bytes: IntGauge,
    /// Instructions it holds.
    pub instruction_cache_entries: IntGauge,
}

impl Metrics {
    /// Registers every metric.
    pub fn new() -> Arc<Self> {
        let registry = Registry::new();
        let latency = vec![
            1e-4, 3e-4, 1e-3, 3e-3, 1e-2, 3e-2, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0,
        ];
        let rpc_seconds = HistogramVec::new(
            HistogramOpts::new("skilldiffuser_rpc_duration_seconds", "Latency of each RPC")
                .buckets(latency.clone()),
            &["rpc"],
        )
        .expect("valid metric");
        let stage_seconds = HistogramVec::new(
            HistogramOpts::new(
                "skilldiffuser_stage_duration_seconds",
                "Time of each planner stage per batch",
            )
            .buckets(latency),
            &["stage"],
        )
        .expect("valid metric");
        let batch_size = HistogramVec::new(
            HistogramOpts::new("skilldiffuser_batch_size", "Episodes per planner batch")
                .buckets(vec![1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0]),
            &["kind"],
        )
        .expect("valid metric");
        let active_episodes =
            IntGauge::new("skilldiffuser_active_episodes", "Live episodes").expect("valid metric");
        let evicted_episodes = IntCounter::new(
            "skilldiffuser_evicted_episodes_total",
            "Episodes evicted after their idle TTL",
        )
        .expect("valid metric");
        let errors = IntCounterVec::new(
            Opts::new(
                "skilldiffuser_errors_total",
                "Failed requests by gRPC status code",
            ),
            &["code"],
        )
        .expect("valid metric");
        let instruction_cache_bytes = IntGauge::new(
            "skilldiffuser_instruction_cache_bytes",
            "Bytes held by the instruction-embedding cache (bounded by --instruction-cache-bytes)",
        )
        .expect("valid metric");
        let instruction_cache_entries = IntGauge::new(
            "skilldiffuser_instruction_cache_entries",
            "Instructions held by the instruction-embedding cache",
        )
        .expect("valid metric");
        for c in [
            Box::new(rpc_seconds.clone()) as Box<dyn prometheus::core::Collector>,
            Box::new(stage_seconds.clone()),
            Box::new(batch_size.clone()),
            Box::new(active_episodes.clone()),
            Box::new(evicted_episodes.clone()),
            Box::new(errors.clone()),
            Box::new(instruction_cache_bytes.clone()),
            Box::new(instruction_cache_entries.clone()),
        ] {
            registry.register(c).expect("unique metric names");
        }
        Arc::new(Self {
            registry,
            rpc_seconds,
            stage_seconds,
            batch_size,
            active_episodes,
            evicted_episodes,
            errors,
            instruction_cache_bytes,
            instruction_cache_entries,
        })
    }

    /// Publishes what the instruction cache holds (after each encode).
    pub fn record_instruction_cache(&self, c: crate::policy::language::CacheStats) {
        self.instruction_cache_bytes.set(c.bytes as i64);
        self.instruction_cache_entries.set(c.entries as i64);
    }

    /// Records one finished planner step: its batch size and the time of each stage it ran.
    pub fn record_step(&self, done: &super::backend::PlanDone) {
        let kind = if done.output.replanned {
            "replan"
        } else {
            "step"
        };
        self.batch_size
            .with_label_values(&[kind])
            .observe(done.batch_size as f64);
        let mut stages = vec![
            ("queue", done.queue_ns),
            ("encode", done.stages.encode_ns),
            ("inverse", done.stages.inverse_ns),
        ];
        if done.output.replanned {
            stages.push(("skill", done.stages.skill_ns));
            stages.push(("denoise", done.stages.denoise_ns));
        }
        for (stage, ns) in stages {
            self.stage_seconds
                .with_label_values(&[stage])
                .observe(ns as f64 * 1e-9);
        }
    }

    /// The text exposition format.
    pub fn render(&self) -> String {
        let mut buf = Vec::new();
        TextEncoder::new()
            .encode(&self.registry.gather(), &mut buf)
            .expect("encoding metrics");
        String::from_utf8(buf).expect("metrics are UTF-8")
    }
}

/// Serves `GET /metrics` on `listener` until `shutdown` resolves.
pub async fn serve(
    listener: tokio::net::TcpListener,
    metrics: Arc<Metrics>,
    shutdown: impl Future<Output = ()> + Send + 'static,
) {
    let app = axum::Router::new().route(
        "/metrics",
        axum::routing::get(move || async move { metrics.render() }),
    );
    if let Err(e) = axum::serve(listener, app)
        .with_graceful_shutdown(shutdown)
        .await
    {
        tracing::error!(error = %e, "metrics server failed");
    }
}
