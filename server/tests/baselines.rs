//! The paper's baselines through the same code paths as the method (`model.planner`): each
//! trains on the left/right task and its actions follow the instruction.

mod common;

use skilldiffuser::policy::checkpoint;
use skilldiffuser::policy::model::{Condition, Policy};
use skilldiffuser::policy::planner::{EpisodeState, Observation, StepInput, plan_step};

/// The tiny config with `model.planner` set.
fn config(planner: &str) -> String {
    common::TINY_CONFIG.replacen(
        r#""model": {"#,
        &format!(r#""model": {{ "planner": "{planner}","#),
        1,
    )
}

/// Mean first action a_x over 8 episodes at x = 0 for `instruction`, with the skills reported.
fn first_actions(dir: &std::path::Path, instruction: &str) -> (f32, Vec<u32>, usize) {
    let mut model = checkpoint::load(dir).unwrap().model;
    model.freeze_unet(Default::default()).unwrap();
    let emb = common::encoder().encode(instruction).unwrap();
    let inputs = (0..8)
        .map(|s| StepInput {
            episode: EpisodeState::new(s),
            observation: Observation::State(vec![0.0, 0.0]),
            instruction: emb.clone(),
            force_replan: false,
        })
        .collect();
    let out = plan_step(&model, model.cfg.diffusion.sampler, inputs)
        .unwrap()
        .0;
    let mean = out.iter().map(|o| o.action[0]).sum::<f32>() / out.len() as f32;
    let rows = out[0].plan.len() / model.cfg.observation.latent_dim();
    (mean, out.iter().map(|o| o.skill).collect(), rows)
}

#[test]
fn lang_diffuser_and_flat_bc_learn_to_follow_the_instruction() {
    let tmp = tempfile::tempdir().unwrap();
    for (planner, plan_rows) in [("lang_diffuser", 4), ("flat_bc", 1)] {
        let dir = common::train_left_right(tmp.path(), planner, &config(planner), 16, 12);
        let loaded = checkpoint::load(&dir).unwrap();
        assert_eq!(loaded.model.num_skills(), 0, "{planner} has no codebook");
        let (left, skills, rows) = first_actions(&dir, common::LEFT);
        let (right, _, _) = first_actions(&dir, common::RIGHT);
        eprintln!("{planner}: mean first a_x left {left:.3}, right {right:.3}");
        assert!(
            left < -0.5 && right > 0.5,
            "{planner}: left {left}, right {right}"
        );
        assert!(skills.iter().all(|&s| s == 0), "{planner} reports skill 0");
        assert_eq!(rows, plan_rows, "{planner}: planned latents per step");
    }
}

/// The departure `model.low_level_language` (docs/compositions.md): SkillDiffuser whose U-Net
/// also reads the language MLP. It trains through the same paths, keeps its codebook, follows the
/// instruction, and its checkpoint holds the language MLP next to the codebook.
#[test]
fn skill_diffuser_with_the_instruction_in_the_low_level_follows_it() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = common::TINY_CONFIG.replacen(
        r#""model": {"#,
        r#""model": { "low_level_language": {"dropout": 0.5},"#,
        1,
    );
    let dir = common::train_left_right(tmp.path(), "low-level-language", &cfg, 16, 12);
    let loaded = checkpoint::load(&dir).unwrap();
    assert_eq!(loaded.model.num_skills(), 8, "the codebook stays");
    let has_language = matches!(
        &loaded.model.policy,
        Policy::Planner {
            condition: Condition::Skills {
                language: Some(_),
                ..
            },
            ..
        }
    );
    assert!(has_language, "the checkpoint builds the language term");
    let (left, _, _) = first_actions(&dir, common::LEFT);
    let (right, _, _) = first_actions(&dir, common::RIGHT);
    eprintln!("low-level language: mean first a_x left {left:.3}, right {right:.3}");
    assert!(left < -0.5 && right > 0.5, "left {left}, right {right}");
}

#[test]
fn the_instruction_in_the_low_level_is_only_for_skill_diffuser() {
    let mut cfg = skilldiffuser::policy::config::ModelConfig {
        low_level_language: Some(Default::default()),
        ..Default::default()
    };
    assert!(cfg.validate().is_ok());
    cfg.planner = skilldiffuser::policy::language_mlp::PlannerKind::LangDiffuser;
    let err = cfg.validate().unwrap_err().to_string();
    assert!(err.contains("model.low_level_language"), "{err}");
}
