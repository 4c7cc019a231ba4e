//! Plans that see the observation: on a synthetic "reach the goal" task, where only a goal
//! coordinate in the state says which way to move, the planner's plans must follow the goal
//! under the same seed and the same skill. A U-Net that never sees the current latent
//! (`unet.observation: "none"`, the models shipped before) plans bit-identically for every goal.

mod common;

use candle_core::{Device, Tensor};
use skilldiffuser::policy::SkillDiffuser;
use skilldiffuser::policy::checkpoint;
use skilldiffuser::policy::diffusion::{self, Denoiser};
use skilldiffuser::policy::model::Policy;
use skilldiffuser::policy::planner::{EpisodeState, Observation, StepInput, plan_step};
use skilldiffuser::policy::rng::Rng;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

const REACH: &str = "move the point to the goal";

/// State `(x, g)`: the point starts anywhere on x ∈ [−0.5, 0.5], the goal g is on one side
/// (g ∈ ±[0.6, 0.9]), and the expert steps towards it (0.1 per step, action ±1). Every state x
/// is passed in both directions and there is one instruction, so only g tells which way to go.
fn write_reach(dir: &Path, episodes: usize, len: usize) {
    let mut rng = Rng::new(5);
    let mut eps = Vec::new();
    for e in 0..episodes {
        let side = if e % 2 == 0 { -1.0f32 } else { 1.0 };
        let g = side * (0.6 + 0.3 * rng.uniform() as f32);
        let mut x = (rng.uniform() - 0.5) as f32;
        let (mut obs, mut act) = (Vec::new(), Vec::new());
        for _ in 0..len {
            obs.extend([x, g]);
            let a = ((g - x) / 0.1).clamp(-1.0, 1.0);
            act.extend([a, 0.0]);
            x += 0.1 * a;
        }
        eps.push(common::point_episode(REACH, "reach", obs, act));
    }
    common::write_points(dir, eps);
}

/// The tiny config with the U-Net's observation input set to `observation`.
fn config(observation: &str) -> String {
    let mut cfg: serde_json::Value = serde_json::from_str(common::TINY_CONFIG).unwrap();
    cfg["model"]["unet"]["observation"] = observation.into();
    cfg.to_string()
}

/// The observation-conditioned reach model, trained once per test binary.
fn seen() -> SkillDiffuser {
    static CK: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    let (_, dir) = CK.get_or_init(|| {
        let tmp = tempfile::tempdir().unwrap();
        let dir = train(tmp.path(), "embedding");
        (tmp, dir)
    });
    checkpoint::load(dir).unwrap().model
}

fn train(dir: &Path, observation: &str) -> PathBuf {
    let data = dir.join(format!("reach-{observation}-data"));
    write_reach(&data, 32, 12);
    common::train_on(
        dir,
        &format!("reach-{observation}"),
        &config(observation),
        data,
    )
}

/// Plans (normalised displacements `(B, H, D)`) for states `(x, g)`, all under one fixed skill
/// code and one seed: only the observation differs between rows.
fn plans_under_one_skill(model: &SkillDiffuser, states: &[[f32; 2]]) -> Vec<Vec<Vec<f32>>> {
    let Policy::Planner { unet, .. } = &model.policy else {
        panic!("a planner");
    };
    let vq = model.vq().expect("a SkillDiffuser has a codebook");
    let b = states.len();
    let skill_dim = model.cfg.skill_predictor.skill_dim;
    let z = Tensor::zeros((1, skill_dim), candle_core::DType::F32, &Device::Cpu).unwrap();
    let code = vq.forward(&z, false, &mut Rng::new(0)).unwrap().quantized;
    let cond = code
        .broadcast_as((b, skill_dim))
        .unwrap()
        .contiguous()
        .unwrap();
    let flat: Vec<f32> = states.concat();
    let raw = Tensor::from_vec(flat, (b, 2), &Device::Cpu).unwrap();
    let obs = model.latent_norm.normalize(&raw).unwrap();
    let cur = obs.zeros_like().unwrap();
    let mut rngs: Vec<Rng> = (0..b).map(|_| Rng::new(42)).collect();
    let mut refs: Vec<&mut Rng> = rngs.iter_mut().collect();
    let den = Denoiser {
        unet,
        schedule: &model.schedule,
        cfg: &model.cfg.diffusion,
    };
    diffusion::sample(
        den,
        model.cfg.diffusion.sampler,
        &cond,
        &obs,
        &cur,
        model.cfg.horizon,
        &mut refs,
    )
    .unwrap()
    .to_vec3()
    .unwrap()
}

/// Largest absolute difference between two plans.
fn max_diff(a: &[Vec<f32>], b: &[Vec<f32>]) -> f32 {
    a.iter()
        .flatten()
        .zip(b.iter().flatten())
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

#[test]
fn plans_follow_the_goal_under_the_same_seed_and_skill() {
    let tmp = tempfile::tempdir().unwrap();
    let seen = seen();
    let blind = checkpoint::load(&train(tmp.path(), "none")).unwrap().model;
    // Same point, goals on opposite sides (and one moved a little).
    let states = [[0.0f32, -0.75], [0.0, 0.75], [0.0, 0.65]];
    let p = plans_under_one_skill(&seen, &states);
    let d = max_diff(&p[0], &p[1]);
    eprintln!("observation-conditioned: plans for opposite goals differ by {d:.3}");
    assert!(d > 0.2, "plans for opposite goals differ by only {d}");
    assert!(
        max_diff(&p[1], &p[2]) > 0.0,
        "a moved goal changes the plan"
    );
    // Negative control: the same test against a U-Net that does not see the observation.
    let q = plans_under_one_skill(&blind, &states);
    assert_eq!(
        q[0], q[1],
        "without the observation every goal gets the same plan"
    );
    assert_eq!(q[1], q[2]);
}

#[test]
fn the_planner_walks_to_goals_on_either_side() {
    let model = seen();
    let emb = common::encoder().encode(REACH).unwrap();
    for g in [-0.75f32, 0.75] {
        let (mut ep, mut x) = (EpisodeState::new(3), 0.0f32);
        for _ in 0..6 {
            let inp = StepInput {
                episode: ep,
                observation: Observation::State(vec![x, g]),
                instruction: emb.clone(),
                force_replan: false,
            };
            let out = plan_step(&model, model.cfg.diffusion.sampler, vec![inp])
                .unwrap()
                .0
                .remove(0);
            x += 0.1 * out.action[0];
            ep = out.episode;
        }
        eprintln!("goal {g}: the point reached x = {x:.3}");
        assert!(x * g > 0.25 * g.abs(), "goal {g}: the point ended at {x}");
    }
}
