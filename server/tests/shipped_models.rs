//! Every checkpoint under `models/` still loads and plans: a change to the model's names,
//! shapes or config fields that would break a shipped checkpoint fails here.

mod common;

use skilldiffuser::policy::checkpoint;
use skilldiffuser::policy::planner::{EpisodeState, Observation, StepInput, plan_step};
use std::path::Path;

#[test]
fn every_shipped_checkpoint_loads_and_plans() {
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
    let emb = common::encoder().encode("open the drawer").unwrap();
    for dir in dirs {
        let model = checkpoint::load(&dir)
            .unwrap_or_else(|e| panic!("{}: {e:#}", dir.display()))
            .model;
        let observation = match model.cfg.observation.shape()[..] {
            [dim] => Observation::State(vec![0.0; dim]),
            [height, width, _] => Observation::Image {
                height,
                width,
                rgb: vec![128; height * width * 3],
            },
            ref other => panic!("{}: observation shape {other:?}", dir.display()),
        };
        let inp = StepInput {
            episode: EpisodeState::new(0),
            observation,
            instruction: emb.clone(),
            force_replan: false,
        };
        let out = plan_step(&model, model.cfg.diffusion.sampler, vec![inp])
            .unwrap_or_else(|e| panic!("{}: {e:#}", dir.display()))
            .0
            .remove(0);
        assert!(
            out.action.iter().all(|a| a.is_finite()),
            "{}: {:?}",
            dir.display(),
            out.action
        );
    }
}
