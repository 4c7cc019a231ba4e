//! Training on two threads with the history inputs (`training.threads`,
//! `model.inverse_dynamics.history`, `model.unet.observation_history`): reproducible and
//! resumable bit for bit, and a planner whose batch still equals its episodes run one by one
//! over steps that fill the history.

mod common;

use skilldiffuser::policy::checkpoint;
use skilldiffuser::policy::planner::{EpisodeState, Observation, StepInput, plan_step};
use skilldiffuser::policy::{Sampler, SkillDiffuser};
use skilldiffuser::train::train;
use std::path::{Path, PathBuf};

const HISTORY: &str = r#"{"inverse_dynamics": {"hidden_dim": 64, "history": 2},
    "unet": {"dim": 32, "dim_mults": [1, 2], "groups": 8, "observation_history": 2}}"#;

/// TINY_CONFIG with the history inputs, `steps` steps on `threads` threads.
fn config(dir: &Path, steps: u64, threads: usize) -> PathBuf {
    let mut v: serde_json::Value = serde_json::from_str(common::TINY_CONFIG).unwrap();
    let extra: serde_json::Value = serde_json::from_str(HISTORY).unwrap();
    for (k, x) in extra.as_object().unwrap() {
        v["model"][k] = x.clone();
    }
    v["training"]["steps"] = steps.into();
    v["training"]["ema_start"] = 30.into();
    v["training"]["threads"] = threads.into();
    let p = dir.join(format!("history-{steps}-{threads}.json"));
    std::fs::write(&p, v.to_string()).unwrap();
    p
}

fn run(data: &Path, cfg: Option<PathBuf>, out: &Path, resume: bool, steps: Option<u64>) {
    train(
        &common::job(data, cfg, out, resume, steps),
        &common::encoder(),
    )
    .expect("training");
}

fn weights(dir: &Path) -> Vec<u8> {
    std::fs::read(dir.join("model.safetensors")).unwrap()
}

#[test]
fn two_thread_training_is_reproducible_resumable_and_sharded() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    common::write_left_right(&data, 4, 8);
    let t = tmp.path();
    run(&data, Some(config(t, 60, 2)), &t.join("a"), false, None);
    run(&data, Some(config(t, 60, 2)), &t.join("b"), false, None);
    assert!(
        weights(&t.join("a")) == weights(&t.join("b")),
        "same seed and threads, same run"
    );
    run(&data, Some(config(t, 60, 2)), &t.join("c"), false, Some(40));
    run(&data, None, &t.join("c"), true, Some(60));
    assert!(
        weights(&t.join("a")) == weights(&t.join("c")),
        "40 + resume to 60 = 60"
    );
    run(&data, Some(config(t, 60, 1)), &t.join("d"), false, None);
    assert!(
        weights(&t.join("a")) != weights(&t.join("d")),
        "2 threads must shard the batch"
    );
}

fn model() -> &'static (tempfile::TempDir, SkillDiffuser) {
    static M: std::sync::OnceLock<(tempfile::TempDir, SkillDiffuser)> = std::sync::OnceLock::new();
    M.get_or_init(|| {
        let tmp = tempfile::tempdir().unwrap();
        let data = tmp.path().join("data");
        common::write_left_right(&data, 16, 12);
        run(
            &data,
            Some(config(tmp.path(), 300, 2)),
            &tmp.path().join("m"),
            false,
            None,
        );
        let model = checkpoint::load(&tmp.path().join("m")).unwrap().model;
        (tmp, model)
    })
}

/// Runs episodes starting at `x0` (one per entry) for `steps` steps in one batch, each step
/// observing `(x0 + velocity·t, 0)`; returns every step's (plan, action) per episode.
fn rollouts(starts: &[(f32, f32)], steps: usize, seed: u64) -> Vec<Vec<(Vec<f32>, Vec<f32>)>> {
    let m = &model().1;
    let emb = common::encoder().encode(common::LEFT).unwrap();
    let mut eps: Vec<EpisodeState> = (0..starts.len())
        .map(|i| EpisodeState::new(seed + i as u64))
        .collect();
    let mut out = vec![Vec::new(); starts.len()];
    for t in 0..steps {
        let inputs = starts
            .iter()
            .zip(eps.drain(..))
            .map(|(&(x0, v), episode)| StepInput {
                episode,
                observation: Observation::State(vec![x0 + v * t as f32, 0.0]),
                instruction: emb.clone(),
                force_replan: false,
            })
            .collect();
        for (i, o) in plan_step(m, Sampler::Ddim { steps: 5 }, inputs)
            .unwrap()
            .0
            .into_iter()
            .enumerate()
        {
            out[i].push((o.plan, o.action));
            eps.push(o.episode);
        }
    }
    out
}

#[test]
fn a_batch_with_history_equals_its_episodes_run_one_by_one() {
    let starts = [(0.3, -0.1), (0.1, 0.0), (-0.2, 0.05)];
    let batch = rollouts(&starts, 5, 7);
    for (i, &s) in starts.iter().enumerate() {
        let alone = rollouts(&[s], 5, 7 + i as u64).remove(0);
        for (t, ((pb, ab), (pa, aa))) in batch[i].iter().zip(&alone).enumerate() {
            let close = |x: &[f32], y: &[f32]| x.iter().zip(y).all(|(a, b)| (a - b).abs() < 1e-4);
            assert!(close(pb, pa) && close(ab, aa), "episode {i}, step {t}");
        }
    }
}
