//! Every checkpoint under `models/` still loads and plans exactly as it did when its fixture was
//! written: a change to the model's names, shapes, config fields or arithmetic that would alter a
//! shipped checkpoint's plans fails here.
//!
//! The fixture (`tests/fixtures/shipped-plans.json`) holds, per model, the sha256 of its weights
//! and three steps of skills, plans and actions for a fixed observation, instruction and seed, as
//! the server plans them (the U-Net frozen onto its packed kernels). The training path (the
//! unfrozen U-Net, which training's own evaluations plan with) must agree with them closely: its
//! matmuls block and round differently, so bit-identity is not asked of it.
//! Rewrite it after retraining a shipped model with `SKILLDIFFUSER_BLESS=1 cargo test --release
//! --test shipped_models`.

mod common;

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use skilldiffuser::policy::checkpoint;
use skilldiffuser::policy::model::SkillDiffuser;
use skilldiffuser::policy::planner::{EpisodeState, Observation, StepInput, plan_step};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

const INSTRUCTION: &str = "open the drawer";
const SEED: u64 = 7;
const STEPS: usize = 3;

#[derive(Serialize, Deserialize, PartialEq, Debug)]
struct RecordedStep {
    skill: u32,
    replanned: bool,
    plan: Vec<f32>,
    action: Vec<f32>,
}

#[derive(Serialize, Deserialize)]
struct RecordedModel {
    weights_sha256: String,
    steps: Vec<RecordedStep>,
}

#[derive(Serialize, Deserialize)]
struct Fixture {
    /// The kernels dispatch on the vector unit (`avx512`, `avx2` with FMA, or `baseline`), so
    /// bit-identity holds only between machines that agree.
    vector_unit: String,
    models: BTreeMap<String, RecordedModel>,
}

fn fixture_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/shipped-plans.json")
}

fn shipped_dirs() -> Vec<PathBuf> {
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models");
    let mut dirs: Vec<_> = std::fs::read_dir(&models)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.join("config.json").exists())
        .collect();
    dirs.sort();
    assert!(
        !dirs.is_empty(),
        "no checkpoints under {}",
        models.display()
    );
    dirs
}

/// A fixed, non-trivial observation of the model's shape (a ramp, so every input matters).
fn observation(model: &SkillDiffuser, step: usize) -> Observation {
    match model.cfg.observation.shape()[..] {
        [dim] => Observation::State(
            (0..dim)
                .map(|i| ((i * 7 + step * 3) % 11) as f32 / 11.0 - 0.5)
                .collect(),
        ),
        [height, width, _] => Observation::Image {
            height,
            width,
            rgb: (0..height * width * 3)
                .map(|i| ((i * 31 + step * 17) % 251) as u8)
                .collect(),
        },
        ref other => panic!("observation shape {other:?}"),
    }
}

/// Three steps of `dir`'s checkpoint, its U-Net frozen as `serve` freezes it or left as training
/// runs it.
fn run(dir: &Path, as_served: bool) -> RecordedModel {
    let mut model = checkpoint::load(dir)
        .unwrap_or_else(|e| panic!("{}: {e:#}", dir.display()))
        .model;
    if as_served {
        model.freeze_unet(Default::default()).unwrap();
    }
    let emb = common::encoder().encode(INSTRUCTION).unwrap();
    let mut episode = EpisodeState::new(SEED);
    let mut steps = Vec::new();
    for step in 0..STEPS {
        let inp = StepInput {
            episode,
            observation: observation(&model, step),
            instruction: emb.clone(),
            // Step 1 replans again so both the first plan and a replan from history are covered.
            force_replan: step == 1,
        };
        let out = plan_step(&model, model.cfg.diffusion.sampler, vec![inp])
            .unwrap_or_else(|e| panic!("{}: {e:#}", dir.display()))
            .0
            .remove(0);
        assert!(
            out.action.iter().all(|a| a.is_finite()),
            "{}",
            dir.display()
        );
        episode = out.episode;
        steps.push(RecordedStep {
            skill: out.skill,
            replanned: out.replanned,
            plan: out.plan,
            action: out.action,
        });
    }
    let weights = std::fs::read(checkpoint::weights_path(dir)).unwrap();
    RecordedModel {
        weights_sha256: format!("{:x}", Sha256::digest(&weights)),
        steps,
    }
}

/// The library's kernel dispatch (`inference_ops::Simd::detect`), seen from outside.
fn vector_unit() -> String {
    use std::arch::is_x86_feature_detected as has;
    if has!("avx512f") {
        "avx512"
    } else if has!("avx2") && has!("fma") {
        "avx2"
    } else {
        "baseline"
    }
    .into()
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// The same skills and replans, and plans and actions bit for bit (`exact`) or to a relative
/// 1e-3 (what different kernels' rounding may move).
fn assert_agree(name: &str, got: &RecordedModel, want: &RecordedModel, exact: bool) {
    for (k, (g, w)) in got.steps.iter().zip(&want.steps).enumerate() {
        assert_eq!(
            (g.skill, g.replanned),
            (w.skill, w.replanned),
            "{name} step {k}"
        );
        if exact {
            assert_eq!(bits(&g.plan), bits(&w.plan), "{name} step {k}: plan");
            assert_eq!(bits(&g.action), bits(&w.action), "{name} step {k}: action");
            continue;
        }
        for (a, b) in g
            .plan
            .iter()
            .chain(&g.action)
            .zip(w.plan.iter().chain(&w.action))
        {
            assert!(
                (a - b).abs() <= 1e-3 * (1.0 + b.abs()),
                "{name} step {k}: {a} vs {b}"
            );
        }
    }
}

#[test]
fn every_shipped_checkpoint_plans_as_recorded() {
    let vector_unit = vector_unit();
    let measured: BTreeMap<String, RecordedModel> = shipped_dirs()
        .iter()
        .map(|d| {
            (
                d.file_name().unwrap().to_string_lossy().into_owned(),
                run(d, true),
            )
        })
        .collect();
    if std::env::var_os("SKILLDIFFUSER_BLESS").is_some() {
        let fixture = Fixture {
            vector_unit: vector_unit.clone(),
            models: measured,
        };
        std::fs::write(
            fixture_path(),
            serde_json::to_string_pretty(&fixture).unwrap(),
        )
        .unwrap();
        return;
    }
    let fixture: Fixture = serde_json::from_slice(&std::fs::read(fixture_path()).unwrap())
        .expect("fixture parses (rewrite it with SKILLDIFFUSER_BLESS=1)");
    let names: Vec<_> = measured.keys().collect();
    assert_eq!(
        names,
        fixture.models.keys().collect::<Vec<_>>(),
        "models/ and the fixture list different checkpoints"
    );
    for (name, got) in &measured {
        let want = &fixture.models[name];
        assert_eq!(
            got.weights_sha256, want.weights_sha256,
            "{name}: weights changed since the fixture was written (bless it if retrained)"
        );
        // Bit for bit on the fixture's vector unit; other kernels round differently.
        assert_agree(name, got, want, vector_unit == fixture.vector_unit);
    }
}

#[test]
fn the_training_path_plans_close_to_the_served_one() {
    for dir in shipped_dirs() {
        let name = dir.file_name().unwrap().to_string_lossy().into_owned();
        assert_agree(&name, &run(&dir, false), &run(&dir, true), false);
    }
}
