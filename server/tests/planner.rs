//! The method end to end in Rust: train on a synthetic task, then plan with the checkpoint.

mod common;

use skilldiffuser::policy::checkpoint::{self, LoadedModel};
use skilldiffuser::policy::packed::WeightPrecision;
use skilldiffuser::policy::planner::{EpisodeState, Observation, StepInput, StepOutput, plan_step};
use skilldiffuser::policy::{Sampler, SkillDiffuser};
use std::path::PathBuf;

fn trained() -> &'static (tempfile::TempDir, PathBuf) {
    common::trained()
}

fn first_steps(
    model: &SkillDiffuser,
    sampler: Sampler,
    instruction: &str,
    seeds: &[u64],
) -> Vec<StepOutput> {
    let emb = common::encoder().encode(instruction).unwrap();
    let inputs = seeds
        .iter()
        .map(|&s| StepInput {
            episode: EpisodeState::new(s),
            observation: Observation::State(vec![0.0, 0.0]),
            instruction: emb.clone(),
            force_replan: false,
        })
        .collect();
    plan_step(model, sampler, inputs).unwrap().0
}

/// Mean |a_x − target| over the first action of several episodes.
fn action_error(out: &[StepOutput], target: f32) -> f32 {
    out.iter()
        .map(|o| (o.action[0] - target).abs())
        .sum::<f32>()
        / out.len() as f32
}

#[test]
fn skills_separate_the_instructions_and_conditioning_drives_the_actions() {
    let LoadedModel { mut model, .. } = checkpoint::load(&trained().1).unwrap();
    let sampler = model.cfg.diffusion.sampler;
    let seeds: Vec<u64> = (0..16).collect();
    let left = first_steps(&model, sampler, common::LEFT, &seeds);
    let right = first_steps(&model, sampler, common::RIGHT, &seeds);
    // 1. the planner picks different skill codes for the two instructions
    assert!(
        left.iter().all(|o| o.replanned && o.skill == left[0].skill),
        "one skill per instruction"
    );
    assert!(right.iter().all(|o| o.skill == right[0].skill));
    assert_ne!(
        left[0].skill, right[0].skill,
        "the instructions get different skills"
    );
    // 2. from the same state, the actions follow the instruction (a_x = −1 vs +1)
    let err = (action_error(&left, -1.0) + action_error(&right, 1.0)) / 2.0;
    eprintln!("mean first-action error with skill conditioning: {err:.3}");
    assert!(err < 0.35, "action error {err} ≥ 0.35");
    // 3. negative control: cut the skill conditioning (unconditional ε only) and the same model
    // can no longer tell left from right, so the bound fails.
    model.cfg.diffusion.guidance_weight = 0.0;
    let err_cut = (action_error(&first_steps(&model, sampler, common::LEFT, &seeds), -1.0)
        + action_error(&first_steps(&model, sampler, common::RIGHT, &seeds), 1.0))
        / 2.0;
    eprintln!("mean first-action error without skill conditioning: {err_cut:.3}");
    assert!(
        err_cut > 0.35,
        "without conditioning the error should exceed the bound, got {err_cut}"
    );
}

#[test]
fn the_frozen_planner_plans_what_the_trained_network_plans() {
    // What the server runs (packed weights, fused ops) against the network training built.
    let model = checkpoint::load(&trained().1).unwrap().model;
    let seeds: Vec<u64> = (0..8).collect();
    for sampler in [Sampler::Ddpm { steps: None }, Sampler::Ddim { steps: 5 }] {
        let want = first_steps(&model, sampler, common::LEFT, &seeds);
        for (precision, tol) in [(WeightPrecision::F32, 1e-3), (WeightPrecision::Bf16, 0.1)] {
            let mut frozen = checkpoint::load(&trained().1).unwrap().model;
            frozen.freeze_unet(precision).unwrap();
            let got = first_steps(&frozen, sampler, common::LEFT, &seeds);
            for (g, w) in got.iter().zip(&want) {
                assert_eq!(g.skill, w.skill);
                let err = g.action.iter().zip(&w.action).map(|(a, b)| (a - b).abs());
                let err = err.fold(0f32, f32::max);
                assert!(
                    err < tol,
                    "{sampler:?} {precision:?}: action differs by {err}"
                );
            }
        }
    }
}

#[test]
fn a_batch_equals_its_episodes_run_one_by_one() {
    let model = checkpoint::load(&trained().1).unwrap().model;
    let emb_l = common::encoder().encode(common::LEFT).unwrap();
    let emb_r = common::encoder().encode(common::RIGHT).unwrap();
    for sampler in [Sampler::Ddpm { steps: None }, Sampler::Ddim { steps: 5 }] {
        let mk = |i: u64| StepInput {
            episode: EpisodeState::new(100 + i),
            observation: Observation::State(vec![0.01 * i as f32, -0.02]),
            instruction: if i.is_multiple_of(2) {
                emb_l.clone()
            } else {
                emb_r.clone()
            },
            force_replan: false,
        };
        let batch = plan_step(&model, sampler, (0..6).map(mk).collect())
            .unwrap()
            .0;
        for (i, b) in batch.iter().enumerate() {
            let single = plan_step(&model, sampler, vec![mk(i as u64)])
                .unwrap()
                .0
                .remove(0);
            assert_eq!(b.skill, single.skill);
            let close = |x: &[f32], y: &[f32]| x.iter().zip(y).all(|(a, b)| (a - b).abs() < 1e-4);
            assert!(
                close(&b.plan, &single.plan) && close(&b.action, &single.action),
                "episode {i}, {sampler:?}"
            );
            assert_eq!(b.episode.step, 1);
        }
    }
}

#[test]
fn episodes_replan_every_replan_every_steps_and_reuse_the_plan_between() {
    let model = checkpoint::load(&trained().1).unwrap().model;
    let emb = common::encoder().encode(common::RIGHT).unwrap();
    let mut ep = EpisodeState::new(9);
    let mut flags = Vec::new();
    let mut x = 0.0f32;
    for _ in 0..7 {
        let inp = StepInput {
            episode: ep,
            observation: Observation::State(vec![x, 0.0]),
            instruction: emb.clone(),
            force_replan: false,
        };
        let out = plan_step(&model, model.cfg.diffusion.sampler, vec![inp])
            .unwrap()
            .0
            .remove(0);
        flags.push(out.replanned);
        x += 0.1 * out.action[0];
        ep = out.episode;
    }
    assert_eq!(flags, [true, false, false, true, false, false, true]);
    assert!(x > 0.3, "the point moved right: x = {x}");
}

#[test]
fn save_then_load_gives_identical_plans() {
    let dir = &trained().1;
    let a = checkpoint::load(dir).unwrap();
    // Copy the checkpoint, load the copy: same hash, same plans.
    let tmp = tempfile::tempdir().unwrap();
    for f in ["config.json", "model.safetensors"] {
        std::fs::copy(dir.join(f), tmp.path().join(f)).unwrap();
    }
    let b = checkpoint::load(tmp.path()).unwrap();
    assert_eq!(a.sha256, b.sha256);
    let s = Sampler::Ddim { steps: 4 };
    let (pa, pb) = (
        first_steps(&a.model, s, common::LEFT, &[1, 2]),
        first_steps(&b.model, s, common::LEFT, &[1, 2]),
    );
    for (x, y) in pa.iter().zip(&pb) {
        assert_eq!((x.skill, &x.plan, &x.action), (y.skill, &y.plan, &y.action));
    }
}

#[test]
fn corrupt_and_mismatched_checkpoints_fail_with_clear_messages() {
    let dir = &trained().1;
    let tmp = tempfile::tempdir().unwrap();
    std::fs::copy(dir.join("config.json"), tmp.path().join("config.json")).unwrap();
    // Truncated weights.
    let bytes = std::fs::read(dir.join("model.safetensors")).unwrap();
    std::fs::write(
        tmp.path().join("model.safetensors"),
        &bytes[..bytes.len() / 2],
    )
    .unwrap();
    let err = format!("{:#}", checkpoint::load(tmp.path()).err().unwrap());
    assert!(err.contains("truncated"), "{err}");
    // A config whose U-Net is wider than the weights.
    std::fs::write(tmp.path().join("model.safetensors"), &bytes).unwrap();
    let text = std::fs::read_to_string(dir.join("config.json"))
        .unwrap()
        .replacen(
            "\"dim\": 32,\n      \"dim_mults\"",
            "\"dim\": 48,\n      \"dim_mults\"",
            1,
        );
    assert!(text.contains("\"dim\": 48"), "test edits the unet dim");
    std::fs::write(tmp.path().join("config.json"), text).unwrap();
    let err = format!("{:#}", checkpoint::load(tmp.path()).err().unwrap());
    assert!(
        err.contains("does not match its config") && err.contains("ema_unet."),
        "{err}"
    );
    // Not JSON.
    std::fs::write(tmp.path().join("config.json"), "{").unwrap();
    let err = format!("{:#}", checkpoint::load(tmp.path()).err().unwrap());
    assert!(err.contains("not a valid checkpoint config"), "{err}");
}
