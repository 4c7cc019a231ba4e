//! Training the LOReL CNN on the demonstrations before the planner, then freezing it.
//!
//! Why not end to end with the planner: the diffusion loss is lowest when all latents are equal,
//! so an encoder trained through it can collapse the space it plans in (the public code trains
//! its CNN only through the skill path for that reason, and then barely at all). Instead the CNN
//! learns what control needs from targets that exist only at training time: the simulator state
//! of each frame (`<key>.states`, stored by our image collectors) and the action between two
//! consecutive frames (an inverse-dynamics head). The heads are thrown away; the CNN is frozen
//! and the planner trains on its latents like on states.

use super::adamw::{AdamW, AdamWParams};
use super::dataset::{Dataset, Observations};
use crate::policy::encoders::{ImageConfig, LorelCnn};
use crate::policy::layers::Mlp2;
use crate::policy::model::names;
use crate::policy::normalizer::Limits;
use crate::policy::params::ParamStore;
use crate::policy::rng::Rng;
use anyhow::bail;
use candle_core::{Device, Module, Tensor};
use std::time::Instant;

/// Frame pairs per step (so 2× as many images).
const PAIRS: usize = 16;

struct Episode {
    frames: Vec<u8>,
    /// Normalised states, `≥ T` rows (may be empty).
    states: Vec<f32>,
    /// Normalised actions, `T` rows.
    actions: Vec<f32>,
    length: usize,
}

/// Trains the CNN under `obs_encoder.*` in `store` for `steps` steps (seeded by `seed`).
pub fn pretrain_cnn(
    ds: &Dataset,
    chosen: &[usize],
    img: &ImageConfig,
    steps: u64,
    store: &ParamStore,
    seed: u64,
    quiet: bool,
) -> anyhow::Result<()> {
    let dev = Device::Cpu;
    let a = ds.manifest.action.shape[0];
    // 1. the frames, with states and actions normalised to [−1, 1] per dimension
    let (episodes, s_dim) = normalised_episodes(ds, chosen, a)?;
    let use_states = s_dim > 0 && episodes.iter().all(|e| e.states.len() >= e.length * s_dim);
    // 2. the CNN (kept in `store`) and two throwaway heads
    let cnn = LorelCnn::new(
        img.height,
        img.width,
        img.latent_dim,
        store.var_builder().pp(names::OBS_ENCODER),
    )?;
    let heads = ParamStore::new(seed ^ 0xE4C0);
    let d = img.latent_dim;
    let state_head = candle_nn::linear(d, s_dim.max(1), heads.var_builder().pp("state"))?;
    let inverse_head = Mlp2::new(2 * d, 256, a, heads.var_builder().pp("inverse"))?;
    let mut vars = store.vars_with_prefix(&[&names::all_of(names::OBS_ENCODER)]);
    vars.extend(heads.vars_with_prefix(&[""]));
    let mut opt = AdamW::new(
        vars,
        AdamWParams {
            lr: 3e-4,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 1e-4,
        },
    )?;
    // 3. the loop
    let frame = img.height * img.width * 3;
    let mut rng = Rng::new(seed);
    let t0 = Instant::now();
    let mut ls = 0.0;
    for step in 1..=steps {
        let (pix, st, act) = pair_batch(
            &episodes,
            &mut rng,
            frame,
            if use_states { s_dim } else { 0 },
            a,
        );
        let x = Tensor::from_vec(pix, (2 * PAIRS, img.height, img.width, 3), &dev)?;
        let z = cnn.forward_u8(&x)?;
        let pairs = Tensor::cat(&[z.narrow(0, 0, PAIRS)?, z.narrow(0, PAIRS, PAIRS)?], 1)?;
        let act = Tensor::from_vec(act, (PAIRS, a), &dev)?;
        let inv = (inverse_head.forward(&pairs)? - act)?.sqr()?.mean_all()?;
        let loss = if use_states {
            let st = Tensor::from_vec(st, (2 * PAIRS, s_dim), &dev)?;
            let sl = (state_head.forward(&z)? - st)?.sqr()?.mean_all()?;
            ls = sl.to_scalar::<f32>()? as f64;
            (sl + &inv)?
        } else {
            inv.clone()
        };
        let la = inv.to_scalar::<f32>()? as f64;
        if !ls.is_finite() || !la.is_finite() {
            bail!("encoder pretraining diverged: state loss {ls}, action loss {la}");
        }
        opt.step(&loss.backward()?, 1.0)?;
        if !quiet && (step % 100 == 0 || step == steps) {
            let s = t0.elapsed().as_secs_f64();
            eprintln!(
                "encoder step {step}/{steps}: state {ls:.4} action {la:.4} ({:.2} s/step, {:.0} s left)",
                s / step as f64,
                s / step as f64 * (steps - step) as f64
            );
        }
    }
    Ok(())
}

/// The chosen episodes' frames, with states and actions normalised to [−1, 1] per dimension
/// (episodes shorter than 2 frames dropped), and the state width (0: no states stored).
fn normalised_episodes(
    ds: &Dataset,
    chosen: &[usize],
    a: usize,
) -> anyhow::Result<(Vec<Episode>, usize)> {
    let mut raw = Vec::with_capacity(chosen.len());
    for &i in chosen {
        let Observations::Image(frames) = ds.observations(i)? else {
            bail!("episode {i} holds states, the config images");
        };
        raw.push((
            frames,
            ds.states(i)?,
            ds.actions(i)?,
            ds.manifest.episodes[i].length,
        ));
    }
    let s_dim = raw
        .iter()
        .find_map(|(_, s, _, _)| s.as_ref().map(|(_, d)| *d))
        .unwrap_or(0);
    let state_limits = Limits::fit(
        raw.iter()
            .filter_map(|(_, s, _, _)| s.as_ref())
            .flat_map(|(v, d)| v.chunks(*d)),
        s_dim.max(1),
    );
    let action_limits = Limits::fit(raw.iter().flat_map(|(_, _, x, _)| x.chunks(a)), a);
    let episodes: Vec<Episode> = raw
        .into_iter()
        .filter(|(_, _, _, t)| *t >= 2)
        .map(|(frames, s, x, length)| Episode {
            frames,
            states: s
                .map(|(v, _)| state_limits.normalize(&v))
                .unwrap_or_default(),
            actions: action_limits.normalize(&x),
            length,
        })
        .collect();
    if episodes.is_empty() {
        bail!("encoder pretraining needs episodes with at least 2 frames");
    }
    Ok((episodes, s_dim))
}

/// PAIRS random consecutive frame pairs: their pixels (first frames, then second frames), their
/// states in the same order (`s_dim` 0: none) and the actions between them.
fn pair_batch(
    episodes: &[Episode],
    rng: &mut Rng,
    frame: usize,
    s_dim: usize,
    a: usize,
) -> (Vec<u8>, Vec<f32>, Vec<f32>) {
    let (mut pix, mut st, mut act) = (
        Vec::with_capacity(2 * PAIRS * frame),
        Vec::new(),
        Vec::new(),
    );
    let mut picks = Vec::with_capacity(PAIRS);
    for _ in 0..PAIRS {
        let e = &episodes[rng.below(episodes.len())];
        picks.push((e, rng.below(e.length - 1)));
    }
    for k in 0..2 {
        for (e, t) in &picks {
            pix.extend_from_slice(&e.frames[(t + k) * frame..(t + k + 1) * frame]);
            if s_dim > 0 {
                st.extend_from_slice(&e.states[(t + k) * s_dim..(t + k + 1) * s_dim]);
            }
        }
    }
    for (e, t) in &picks {
        act.extend_from_slice(&e.actions[t * a..(t + 1) * a]);
    }
    (pix, st, act)
}
