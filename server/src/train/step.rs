//! One training step: the losses of both optimisers on one batch, and the U-Net's EMA.
//!
//! Two optimisers, as in the paper: one on Ψ with L_inv, one on the skill predictor, the
//! codebook projections and the U-Net with L_VQ + λ·L_diff; the codebook itself follows its EMA.

use super::adamw::{AdamW, AdamWParams};
use super::batches::LatentData;
use super::config::TrainConfig;
use crate::policy::diffusion;
use crate::policy::model::{Condition, Policy, SkillDiffuser, names};
use crate::policy::params::ParamStore;
use crate::policy::rng::Rng;
use anyhow::bail;
use serde::{Deserialize, Serialize};

/// Losses of one step.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize)]
pub struct StepLosses {
    /// ε-prediction loss.
    pub diffusion: f64,
    /// Commitment loss (weighted).
    pub commitment: f64,
    /// Inverse-dynamics loss.
    pub inverse: f64,
    /// Distinct codes chosen in the batch.
    pub codes_used: usize,
}

/// The main and the inverse-dynamics optimisers over the model's parameter groups in `store`.
pub fn optimisers(store: &ParamStore, tcfg: &TrainConfig) -> anyhow::Result<(AdamW, AdamW)> {
    let params = |lr| AdamWParams {
        lr,
        beta1: 0.9,
        beta2: 0.999,
        eps: 1e-8,
        weight_decay: tcfg.weight_decay,
    };
    let vars =
        |p: Vec<String>| store.vars_with_prefix(&p.iter().map(String::as_str).collect::<Vec<_>>());
    Ok((
        AdamW::new(vars(SkillDiffuser::main_prefixes()), params(tcfg.lr))?,
        AdamW::new(
            vars(SkillDiffuser::inverse_prefixes()),
            params(tcfg.inverse_lr),
        )?,
    ))
}

/// One optimiser step of both optimisers on a fresh batch (what `bench-train` times).
pub fn train_step(
    model: &SkillDiffuser,
    data: &LatentData,
    tcfg: &TrainConfig,
    main_opt: &mut AdamW,
    inv_opt: &mut AdamW,
    rng: &mut Rng,
) -> anyhow::Result<StepLosses> {
    let cfg = &model.cfg;
    let batch = data.sample(
        tcfg.batch_size,
        cfg.horizon,
        cfg.skill_predictor.context,
        rng,
    )?;
    let (unet, inverse_dynamics, condition) = match &model.policy {
        Policy::Flat(mlp) => return flat_step(mlp, &batch, tcfg, main_opt),
        Policy::Planner {
            unet,
            inverse_dynamics,
            condition,
        } => (unet, inverse_dynamics, condition),
    };
    // 1. the condition (skills → codes, straight-through, L_VQ; or the language MLP) → λ·L_diff
    let (cond, commitment, vq) = match condition {
        Condition::Skills { predictor, vq } => {
            let z = predictor.forward(&batch.skill, Some(rng))?;
            let q = vq.forward(&z, true, rng)?;
            (
                q.quantized.clone(),
                Some(q.commitment_loss.clone()),
                Some((vq, q)),
            )
        }
        Condition::Language(mlp) => (mlp.forward(&batch.skill)?, None, None),
    };
    let diff = diffusion::training_loss(
        unet,
        &model.schedule,
        &cfg.diffusion,
        &batch.plans,
        &cond,
        &batch.skill.current()?,
        rng,
    )?;
    let mut loss = (&diff * tcfg.diffusion_loss_weight)?;
    let mut l_commit = 0.0;
    if let Some(c) = &commitment {
        loss = (loss + c)?;
        l_commit = c.to_scalar::<f32>()? as f64;
    }
    let l_diff = diff.to_scalar::<f32>()? as f64;
    if !l_diff.is_finite() || !l_commit.is_finite() {
        bail!(
            "training diverged: diffusion loss {l_diff}, commitment loss {l_commit} (lower training.lr?)"
        );
    }
    main_opt.step(&loss.backward()?, tcfg.grad_clip)?;
    let mut codes = Vec::new();
    if let Some((vq, q)) = &vq {
        vq.ema_update(&q.codes_in, &q.indices, rng)?;
        codes = q.indices.clone();
    }
    // 2. inverse dynamics on ground-truth transitions
    let pred = inverse_dynamics.forward(&batch.inv_s, &batch.inv_next)?;
    let inv = (pred - &batch.inv_actions)?.sqr()?.mean_all()?;
    inv_opt.step(&inv.backward()?, 0.0)?;
    codes.sort_unstable();
    codes.dedup();
    Ok(StepLosses {
        diffusion: l_diff,
        commitment: l_commit,
        inverse: inv.to_scalar::<f32>()? as f64,
        codes_used: codes.len(),
    })
}

/// Flat BC: regress the (normalised) action from language + the current latent.
fn flat_step(
    mlp: &crate::policy::language_mlp::LanguageMlp,
    batch: &super::batches::Batch,
    tcfg: &TrainConfig,
    main_opt: &mut AdamW,
) -> anyhow::Result<StepLosses> {
    let pred = mlp.forward(&batch.skill)?;
    let loss = (pred - &batch.window_actions)?.sqr()?.mean_all()?;
    let l = loss.to_scalar::<f32>()? as f64;
    if !l.is_finite() {
        bail!("training diverged: action loss {l} (lower training.lr?)");
    }
    main_opt.step(&loss.backward()?, tcfg.grad_clip)?;
    Ok(StepLosses {
        inverse: l,
        ..Default::default()
    })
}

/// `ema ← decay·ema + (1 − decay)·w` for every U-Net weight (decay 0: a copy).
pub(crate) fn update_ema(store: &ParamStore, decay: f64) -> anyhow::Result<()> {
    for (name, var) in store.vars_with_prefix(&[&names::all_of(names::UNET)]) {
        let ema = store
            .get(&names::ema_of(&name))
            .expect("EMA created with the model: this is a bug");
        let v = ((ema.as_tensor() * decay)? + (var.as_tensor() * (1.0 - decay))?)?;
        ema.set(&v)?;
    }
    Ok(())
}
