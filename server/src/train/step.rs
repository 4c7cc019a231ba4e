//! One training step: the losses of both optimisers on one batch, and the U-Net's EMA.
//!
//! Two optimisers, as in the paper: one on Ψ with L_inv, one on the skill predictor, the
//! codebook projections and the U-Net with L_VQ + λ·L_diff; the codebook itself follows its EMA.

use super::adamw::{AdamW, AdamWParams};
use super::batches::{Batch, LatentData};
use super::config::TrainConfig;
use super::parallel::shard_ranges;
use crate::policy::diffusion;
use crate::policy::layers::keep_mask;
use crate::policy::model::{Condition, Policy, SkillDiffuser, names};
use crate::policy::params::ParamStore;
use crate::policy::rng::Rng;
use anyhow::bail;
use candle_core::backprop::GradStore;
use candle_core::{CpuStorage, InplaceOp2, Layout, Tensor};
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

/// What one shard's forward and backward give: both optimisers' gradients, the losses and
/// the codebook's inputs for its EMA.
struct ShardOut {
    main: GradStore,
    inverse: GradStore,
    diffusion: f64,
    commitment: f64,
    inverse_loss: f64,
    codes: Option<(Tensor, Vec<u32>)>,
}

/// The losses and gradients of one batch (or shard) under a planner policy.
fn shard_step(
    model: &SkillDiffuser,
    batch: &Batch,
    tcfg: &TrainConfig,
    rng: &mut Rng,
) -> anyhow::Result<ShardOut> {
    let Policy::Planner {
        unet,
        inverse_dynamics,
        condition,
    } = &model.policy
    else {
        bail!("shard_step is for planner policies");
    };
    // 1. the condition (skills → codes, straight-through, L_VQ; or the language MLP) → λ·L_diff
    let (cond, commitment, codes) = match condition {
        Condition::Skills {
            predictor,
            vq,
            language,
        } => {
            let z = predictor.forward(&batch.skill, Some(rng))?;
            let q = vq.forward(&z, true, rng)?;
            let keep = match &model.cfg.low_level_language {
                Some(l) => Some(keep_mask(z.dim(0)?, l.dropout, rng, z.device())?),
                None => None,
            };
            let cond = Condition::skill_condition(
                language.as_ref(),
                q.quantized,
                &batch.skill,
                keep.as_ref(),
            )?;
            (cond, Some(q.commitment_loss), Some((q.codes_in, q.indices)))
        }
        Condition::Language(mlp) => (mlp.forward(&batch.skill)?, None, None),
    };
    let current = batch.skill.current()?;
    let obs = match &batch.window_past {
        Some(past) => Tensor::cat(&[&current, past], 1)?,
        None => current,
    };
    let diff = diffusion::training_loss(
        unet,
        &model.schedule,
        &model.cfg.diffusion,
        &batch.plans,
        &cond,
        &obs,
        rng,
    )?;
    let mut loss = (&diff * tcfg.diffusion_loss_weight)?;
    let mut l_commit = 0.0;
    if let Some(c) = &commitment {
        loss = (loss + c)?;
        l_commit = c.to_scalar::<f32>()? as f64;
    }
    let main = loss.backward()?;
    // 2. inverse dynamics on ground-truth transitions
    let pred = inverse_dynamics.forward(&batch.inv_s, batch.inv_past.as_ref(), &batch.inv_next)?;
    let inv = (pred - &batch.inv_actions)?.sqr()?.mean_all()?;
    Ok(ShardOut {
        main,
        inverse: inv.backward()?,
        diffusion: diff.to_scalar::<f32>()? as f64,
        commitment: l_commit,
        inverse_loss: inv.to_scalar::<f32>()? as f64,
        codes,
    })
}

/// The shards of `batch` on `tcfg.threads` threads (one shard on this thread when the codebook
/// still needs its k-means initialisation, which must see the whole batch), with their weights.
fn run_shards(
    model: &SkillDiffuser,
    batch: &Batch,
    tcfg: &TrainConfig,
    rng: &mut Rng,
) -> anyhow::Result<(Vec<ShardOut>, Vec<f64>)> {
    let vq_ready = match &model.policy {
        Policy::Planner {
            condition: Condition::Skills { vq, .. },
            ..
        } => vq.is_initialized()?,
        _ => true,
    };
    if tcfg.threads <= 1 || !vq_ready {
        return Ok((vec![shard_step(model, batch, tcfg, rng)?], vec![1.0]));
    }
    let b = batch.plans.dim(0)?;
    let ranges = shard_ranges(b, tcfg.threads);
    let shards = ranges
        .iter()
        .map(|&(s, n)| batch.rows(s, n))
        .collect::<candle_core::Result<Vec<_>>>()?;
    let mut rngs: Vec<Rng> = shards.iter().map(|_| rng.fork()).collect();
    let mut outs: Vec<Option<anyhow::Result<ShardOut>>> = shards.iter().map(|_| None).collect();
    workers(shards.len())?.scope(|scope| {
        for ((shard, r), out) in shards.iter().zip(rngs.iter_mut()).zip(outs.iter_mut()) {
            scope.spawn(move |_| *out = Some(shard_step(model, shard, tcfg, r)));
        }
    });
    let outs = outs
        .into_iter()
        .map(|o| o.expect("every shard ran"))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let weights = ranges.iter().map(|r| r.1 as f64 / b as f64).collect();
    Ok((outs, weights))
}

/// A pool of `n` threads that lives as long as the process: fresh threads every step would each
/// start with an empty allocator heap, and a step's buffers are faulted in again.
pub(super) fn workers(n: usize) -> anyhow::Result<&'static rayon::ThreadPool> {
    static POOLS: std::sync::Mutex<Vec<(usize, &'static rayon::ThreadPool)>> =
        std::sync::Mutex::new(Vec::new());
    let mut pools = POOLS
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner());
    if let Some((_, pool)) = pools.iter().find(|(k, _)| *k == n) {
        return Ok(pool);
    }
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(n)
        .thread_name(|i| format!("train-shard-{i}"))
        .build()
        .map_err(|e| anyhow::anyhow!("cannot start {n} training threads: {e}"))?;
    let pool: &'static rayon::ThreadPool = Box::leak(Box::new(pool));
    pools.push((n, pool));
    Ok(pool)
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
        (cfg.unet.observation_history, cfg.inverse_dynamics.history),
        rng,
    )?;
    if let Policy::Flat(mlp) = &model.policy {
        return flat_step(mlp, &batch, tcfg, main_opt);
    }
    let (outs, weights) = run_shards(model, &batch, tcfg, rng)?;
    let mean = |f: fn(&ShardOut) -> f64| outs.iter().zip(&weights).map(|(o, w)| f(o) * w).sum();
    let (l_diff, l_commit, l_inv): (f64, f64, f64) = (
        mean(|o| o.diffusion),
        mean(|o| o.commitment),
        mean(|o| o.inverse_loss),
    );
    if !l_diff.is_finite() || !l_commit.is_finite() {
        bail!(
            "training diverged: diffusion loss {l_diff}, commitment loss {l_commit} (lower training.lr?)"
        );
    }
    let mut codes_in = Vec::new();
    let mut codes = Vec::new();
    let (mut main_grads, mut inv_grads) = (Vec::new(), Vec::new());
    for o in outs {
        main_grads.push(o.main);
        inv_grads.push(o.inverse);
        if let Some((x, idx)) = o.codes {
            codes_in.push(x);
            codes.extend(idx);
        }
    }
    let pool = (main_grads.len() > 1)
        .then(|| workers(tcfg.threads))
        .transpose()?;
    main_opt.step_shards(&main_grads, &weights, tcfg.grad_clip, pool)?;
    if let Policy::Planner {
        condition: Condition::Skills { vq, .. },
        ..
    } = &model.policy
    {
        vq.ema_update(&Tensor::cat(&codes_in, 0)?, &codes, rng)?;
    }
    inv_opt.step_shards(&inv_grads, &weights, 0.0, pool)?;
    codes.sort_unstable();
    codes.dedup();
    Ok(StepLosses {
        diffusion: l_diff,
        commitment: l_commit,
        inverse: l_inv,
        codes_used: codes.len(),
    })
}

/// Flat BC: regress the (normalised) action from language + the current latent.
fn flat_step(
    mlp: &crate::policy::language_mlp::LanguageMlp,
    batch: &Batch,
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

/// `ema ← decay·ema + (1 − decay)·w` for every U-Net weight (decay 0: a copy), in place.
pub(crate) fn update_ema(store: &ParamStore, decay: f64) -> anyhow::Result<()> {
    for (name, var) in store.vars_with_prefix(&[&names::all_of(names::UNET)]) {
        let ema = store
            .get(&names::ema_of(&name))
            .expect("EMA created with the model: this is a bug");
        ema.as_tensor()
            .inplace_op2(var.as_tensor(), &EmaUpdate { decay })?;
    }
    Ok(())
}

/// The EMA step on one weight, element for element what `ema·d + w·(1 − d)` as tensor ops
/// computed (each product plus 0, as candle's affine does), without the three fresh buffers.
struct EmaUpdate {
    decay: f64,
}

impl InplaceOp2 for EmaUpdate {
    fn name(&self) -> &'static str {
        "ema-update"
    }

    fn cpu_fwd(
        &self,
        ema: &mut CpuStorage,
        ema_l: &Layout,
        w: &CpuStorage,
        w_l: &Layout,
    ) -> candle_core::Result<()> {
        let (CpuStorage::F32(e), CpuStorage::F32(w), Some((e0, e1)), Some((w0, w1))) =
            (ema, w, ema_l.contiguous_offsets(), w_l.contiguous_offsets())
        else {
            candle_core::bail!("the EMA update needs contiguous f32 weights on the CPU");
        };
        if e1 - e0 != w1 - w0 {
            candle_core::bail!("the EMA and its weight differ in size");
        }
        let (d, c) = (self.decay as f32, (1.0 - self.decay) as f32);
        for (e, &w) in e[e0..e1].iter_mut().zip(&w[w0..w1]) {
            *e = (*e * d + 0.0) + (w * c + 0.0);
        }
        Ok(())
    }
}
