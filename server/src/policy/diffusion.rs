//! The diffusion process over latent plans: the training loss and the DDPM / DDIM samplers.
//!
//! Plans are `x (B, H, D)` of normalised latents; index 0 is the current latent, inpainted after
//! every denoising step at sampling time *and* in the noised input at training time (the public
//! code inpaints only when sampling; its training input at h=0 is pure noise). The loss skips
//! h = 0, as the public code does. Classifier-free guidance runs the conditional and
//! unconditional passes as one batch of 2B.

use super::layers::keep_mask;
use super::rng::Rng;
use super::schedule::{Schedule, ScheduleConfig};
use super::unet1d::{Conditioning, TemporalUnet};
use candle_core::{DType, Device, Result, Tensor};
use serde::{Deserialize, Serialize};

/// How plans are sampled.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Sampler {
    /// Ancestral DDPM: over all T steps (`steps: None`, the paper), or respaced onto `steps`
    /// evenly spaced steps (the posterior between visited steps, as in improved DDPM).
    Ddpm {
        /// Number of denoising steps; `None` = every step of the schedule.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        steps: Option<usize>,
    },
    /// Deterministic DDIM (η = 0) over `steps` evenly spaced steps.
    Ddim {
        /// Number of denoising steps.
        steps: usize,
    },
}

impl std::str::FromStr for Sampler {
    type Err = String;

    /// `ddpm` (every step), `ddpm:K` (respaced) or `ddim:K`.
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        let count = |k: &str| match k.parse::<usize>() {
            Ok(steps) if steps > 0 => Ok(steps),
            _ => Err(format!(
                "the step count must be a positive integer, got {k:?}"
            )),
        };
        match s.split_once(':') {
            None if s == "ddpm" => Ok(Self::Ddpm { steps: None }),
            Some(("ddpm", k)) => Ok(Self::Ddpm {
                steps: Some(count(k)?),
            }),
            Some(("ddim", k)) => Ok(Self::Ddim { steps: count(k)? }),
            _ => Err(format!(
                "sampler must be `ddpm`, `ddpm:K` or `ddim:K`, got {s:?}"
            )),
        }
    }
}

impl Sampler {
    /// Denoising steps this sampler runs on a schedule of `t` steps.
    pub fn steps(&self, t: usize) -> usize {
        match self {
            Self::Ddpm { steps } => steps.unwrap_or(t).clamp(1, t),
            Self::Ddim { steps } => (*steps).clamp(1, t),
        }
    }
}

/// What the ε-model's output means.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Prediction {
    /// The noise ε (the paper, Decision Diffuser).
    Epsilon,
    /// The clean plan x₀ (Diffuser's choice for planning).
    Sample,
}

/// Diffusion settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DiffusionConfig {
    /// The noise schedule.
    pub schedule: ScheduleConfig,
    /// Probability of training with the null condition (classifier-free guidance).
    pub condition_dropout: f64,
    /// Guidance weight w: ε = ε_u + w·(ε_c − ε_u).
    pub guidance_weight: f64,
    /// Clamp x̂₀ to [−1, 1] (the normalised data range).
    pub clip_denoised: bool,
    /// Scale of the initial and per-step sampling noise (0.5 in Decision Diffuser and the paper).
    pub noise_temperature: f64,
    /// The sampler used unless a request overrides it.
    pub sampler: Sampler,
    /// Whether the network predicts the noise or the clean plan.
    pub prediction: Prediction,
}

impl Default for DiffusionConfig {
    fn default() -> Self {
        Self {
            schedule: ScheduleConfig::default(),
            condition_dropout: 0.25,
            guidance_weight: 1.2,
            clip_denoised: true,
            noise_temperature: 0.5,
            sampler: Sampler::Ddpm { steps: None },
            prediction: Prediction::Epsilon,
        }
    }
}

/// Writes `current (B, D)` into index 0 of `x (B, H, D)`.
pub fn inpaint(x: &Tensor, current: &Tensor) -> Result<Tensor> {
    let h = x.dim(1)?;
    Tensor::cat(&[&current.unsqueeze(1)?, &x.narrow(1, 1, h - 1)?], 1)
}

/// Per-sample coefficient `(B, 1, 1)`.
fn coef(values: impl Iterator<Item = f64>) -> Result<Tensor> {
    let v: Vec<f32> = values.map(|x| x as f32).collect();
    let n = v.len();
    Tensor::from_vec(v, (n, 1, 1), &Device::Cpu)
}

/// The ε-prediction loss on clean plans `x0 (B, H, D)` with skill conditions `cond (B, S)`
/// from current latents `obs (B, D)`.
pub fn training_loss(
    unet: &TemporalUnet,
    schedule: &Schedule,
    cfg: &DiffusionConfig,
    x0: &Tensor,
    cond: &Tensor,
    obs: &Tensor,
    rng: &mut Rng,
) -> Result<Tensor> {
    let (b, h, d) = x0.dims3()?;
    let steps: Vec<usize> = (0..b).map(|_| rng.below(schedule.len())).collect();
    let noise = Tensor::from_vec(rng.normal_vec(b * h * d), (b, h, d), &Device::Cpu)?;
    let a = coef(steps.iter().map(|&i| schedule.alphas_cumprod[i].sqrt()))?;
    let s = coef(
        steps
            .iter()
            .map(|&i| (1.0 - schedule.alphas_cumprod[i]).sqrt()),
    )?;
    let xt = (x0.broadcast_mul(&a)? + noise.broadcast_mul(&s)?)?;
    let xt = inpaint(&xt, &x0.narrow(1, 0, 1)?.squeeze(1)?)?;
    let t = Tensor::new(
        steps
            .iter()
            .map(|&i| i as u32)
            .collect::<Vec<_>>()
            .as_slice(),
        &Device::Cpu,
    )?;
    let mask = keep_mask(b, cfg.condition_dropout, rng, &Device::Cpu)?;
    let out = unet.forward(&xt, &t, cond, &mask, obs)?;
    let target = match cfg.prediction {
        Prediction::Epsilon => &noise,
        Prediction::Sample => x0,
    };
    (out.narrow(1, 1, h - 1)? - target.narrow(1, 1, h - 1)?)?
        .sqr()?
        .mean_all()
}

/// The condition of `sample`'s `B` plans, embedded once for all its steps: over `2B` rows under
/// classifier-free guidance (conditional, then null — the null condition drops the skill only:
/// both see the observation).
fn embed_condition(
    unet: &TemporalUnet,
    cfg: &DiffusionConfig,
    cond: &Tensor,
    obs: &Tensor,
) -> Result<Conditioning> {
    let b = cond.dim(0)?;
    let ones = Tensor::ones((b, 1), DType::F32, &Device::Cpu)?;
    if cfg.guidance_weight == 1.0 {
        return unet.conditioning(cond, &ones, obs);
    }
    let mask = Tensor::cat(&[&ones, &ones.zeros_like()?], 0)?;
    unet.conditioning(
        &Tensor::cat(&[cond, cond], 0)?,
        &mask,
        &Tensor::cat(&[obs, obs], 0)?,
    )
}

/// The network's output (ε̂ or x̂₀) with classifier-free guidance, both passes in one forward
/// of batch 2B (the combination is linear, so it applies to either parametrisation).
fn guided_eps(
    unet: &TemporalUnet,
    cfg: &DiffusionConfig,
    x: &Tensor,
    i: usize,
    c: &Conditioning,
) -> Result<Tensor> {
    let b = x.dim(0)?;
    let w = cfg.guidance_weight;
    if w == 1.0 {
        return unet.forward_conditioned(x, &Tensor::full(i as u32, b, &Device::Cpu)?, c);
    }
    let t = Tensor::full(i as u32, 2 * b, &Device::Cpu)?;
    let eps = unet.forward_conditioned(&Tensor::cat(&[x, x], 0)?, &t, c)?;
    let (ec, eu) = (eps.narrow(0, 0, b)?, eps.narrow(0, b, b)?);
    // ε_u + w·(ε_c − ε_u) = w·ε_c + (1 − w)·ε_u
    (ec * w)? + (eu * (1.0 - w))?
}

/// x̂₀ at step i, from the guided network output.
fn denoised(
    unet: &TemporalUnet,
    cfg: &DiffusionConfig,
    schedule: &Schedule,
    x: &Tensor,
    i: usize,
    c: &Conditioning,
) -> Result<Tensor> {
    let out = guided_eps(unet, cfg, x, i, c)?;
    let ab = schedule.alphas_cumprod[i];
    match cfg.prediction {
        Prediction::Epsilon => (x * (1.0 / ab).sqrt())? - (out * (1.0 / ab - 1.0).sqrt())?,
        Prediction::Sample => Ok(out),
    }
}

/// Noise `(B, H, D)` with one independent stream per sample, scaled by `scale`.
fn noise(rngs: &mut [&mut Rng], h: usize, d: usize, scale: f64) -> Result<Tensor> {
    let b = rngs.len();
    let mut v = Vec::with_capacity(b * h * d);
    for r in rngs.iter_mut() {
        v.extend(r.normal_vec(h * d).into_iter().map(|x| x * scale as f32));
    }
    Tensor::from_vec(v, (b, h, d), &Device::Cpu)
}

/// The parts of a model that sampling needs.
#[derive(Clone, Copy)]
pub struct Denoiser<'a> {
    /// The ε-model.
    pub unet: &'a TemporalUnet,
    /// Its noise schedule.
    pub schedule: &'a Schedule,
    /// Guidance, clamping and temperature.
    pub cfg: &'a DiffusionConfig,
}

/// Samples plans `(B, H, D)` that start at `current (B, D)`, conditioned on `cond (B, S)` and
/// the current latents `obs (B, D)` (`current` is the plan's index 0: zero for displacements).
/// Sample b draws all its noise from `rngs[b]`, so a batch equals its samples run alone.
pub fn sample(
    den: Denoiser<'_>,
    sampler: Sampler,
    cond: &Tensor,
    obs: &Tensor,
    current: &Tensor,
    horizon: usize,
    rngs: &mut [&mut Rng],
) -> Result<Tensor> {
    let Denoiser {
        unet,
        schedule,
        cfg,
    } = den;
    let d = current.dim(1)?;
    let temp = cfg.noise_temperature;
    let c = embed_condition(unet, cfg, cond, obs)?;
    let mut x = inpaint(&noise(rngs, horizon, d, temp)?, current)?;
    let clip = |x0: Tensor| {
        if cfg.clip_denoised {
            x0.clamp(-1f32, 1f32)
        } else {
            Ok(x0)
        }
    };
    match sampler {
        Sampler::Ddpm { .. } => {
            let idx = schedule.ddim_indices(sampler.steps(schedule.len()));
            for (j, &i) in idx.iter().enumerate() {
                let x0 = clip(denoised(unet, cfg, schedule, &x, i, &c)?)?;
                let prev = idx.get(j + 1).copied();
                let (c1, c2, log_var) = schedule.posterior(i, prev);
                let mean = ((x0 * c1)? + (&x * c2)?)?;
                x = if prev.is_some() {
                    (mean + noise(rngs, horizon, d, temp * (0.5 * log_var).exp())?)?
                } else {
                    mean
                };
                x = inpaint(&x, current)?;
            }
        }
        Sampler::Ddim { steps } => {
            let idx = schedule.ddim_indices(steps);
            for (j, &i) in idx.iter().enumerate() {
                let ab = schedule.alphas_cumprod[i];
                let x0 = clip(denoised(unet, cfg, schedule, &x, i, &c)?)?;
                let ab_prev = idx.get(j + 1).map_or(1.0, |&p| schedule.alphas_cumprod[p]);
                x = if ab_prev < 1.0 {
                    // ε re-derived from the clamped x̂₀ keeps the update on the data manifold.
                    let eps = ((&x - (&x0 * ab.sqrt())?)? * (1.0 / (1.0 - ab).sqrt()))?;
                    ((x0 * ab_prev.sqrt())? + (eps * (1.0 - ab_prev).sqrt())?)?
                } else {
                    x0
                };
                x = inpaint(&x, current)?;
            }
        }
    }
    Ok(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn samplers_parse_from_the_command_line() {
        assert_eq!("ddpm".parse(), Ok(Sampler::Ddpm { steps: None }));
        assert_eq!("ddpm:20".parse(), Ok(Sampler::Ddpm { steps: Some(20) }));
        assert_eq!("ddim:10".parse(), Ok(Sampler::Ddim { steps: 10 }));
        for bad in ["ddim", "ddim:0", "ddim:x", "ddpm:", "euler:5"] {
            assert!(bad.parse::<Sampler>().is_err(), "{bad}");
        }
        assert_eq!(Sampler::Ddpm { steps: None }.steps(200), 200);
        assert_eq!(Sampler::Ddpm { steps: Some(500) }.steps(200), 200);
    }
    use crate::policy::params::ParamStore;
    use crate::policy::unet1d::UNetConfig;

    fn tiny() -> Result<(TemporalUnet, Schedule, DiffusionConfig)> {
        let store = ParamStore::new(0);
        let ucfg = UNetConfig {
            dim: 16,
            dim_mults: vec![1, 2],
            ..Default::default()
        };
        let unet = TemporalUnet::new(3, 4, &ucfg, store.var_builder())?;
        let cfg = DiffusionConfig {
            schedule: ScheduleConfig {
                timesteps: 20,
                ..Default::default()
            },
            ..Default::default()
        };
        Ok((unet, Schedule::new(&cfg.schedule), cfg))
    }

    #[test]
    fn samplers_are_deterministic_for_a_seed_and_inpaint() -> Result<()> {
        let (unet, sched, cfg) = tiny()?;
        let x0_cfg = DiffusionConfig {
            prediction: Prediction::Sample,
            ..cfg.clone()
        };
        for cfg in [cfg, x0_cfg] {
            deterministic_and_inpainted(&unet, &sched, &cfg)?;
        }
        Ok(())
    }

    fn deterministic_and_inpainted(
        unet: &TemporalUnet,
        sched: &Schedule,
        cfg: &DiffusionConfig,
    ) -> Result<()> {
        let cond = Tensor::ones((2, 4), DType::F32, &Device::Cpu)?;
        let cur = Tensor::new(&[[0.1f32, 0.2, 0.3], [-0.5, 0.0, 0.5]], &Device::Cpu)?;
        for sampler in [
            Sampler::Ddpm { steps: None },
            Sampler::Ddpm { steps: Some(4) },
            Sampler::Ddim { steps: 5 },
        ] {
            let run = |seed: u64| -> Result<Vec<Vec<Vec<f32>>>> {
                let (mut a, mut b) = (Rng::new(seed), Rng::new(seed + 1));
                sample(
                    Denoiser {
                        unet,
                        schedule: sched,
                        cfg,
                    },
                    sampler,
                    &cond,
                    &cur,
                    &cur,
                    4,
                    &mut [&mut a, &mut b],
                )?
                .to_vec3()
            };
            let (x, y, z) = (run(1)?, run(1)?, run(5)?);
            assert_eq!(x, y, "{sampler:?} same seed");
            assert_ne!(x, z, "{sampler:?} other seed");
            assert_eq!(
                x[1][0],
                vec![-0.5, 0.0, 0.5],
                "index 0 is the current latent"
            );
        }
        Ok(())
    }

    #[test]
    fn guidance_combines_conditional_and_unconditional() -> Result<()> {
        let (unet, _, cfg) = tiny()?;
        let mut rng = Rng::new(2);
        let x = Tensor::from_vec(rng.normal_vec(2 * 4 * 3), (2, 4, 3), &Device::Cpu)?;
        let cond = Tensor::from_vec(rng.normal_vec(8), (2, 4), &Device::Cpu)?;
        let t = Tensor::new(&[7u32, 7], &Device::Cpu)?;
        let ones = Tensor::ones((2, 1), DType::F32, &Device::Cpu)?;
        let obs = Tensor::from_vec(rng.normal_vec(6), (2, 3), &Device::Cpu)?;
        let ec = unet.forward(&x, &t, &cond, &ones, &obs)?;
        let eu = unet.forward(&x, &t, &cond, &ones.zeros_like()?, &obs)?;
        let want = (&eu + ((&ec - &eu)? * 1.2)?)?;
        let c = embed_condition(&unet, &cfg, &cond, &obs)?;
        let got = guided_eps(&unet, &cfg, &x, 7, &c)?;
        let err = (got - want)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(err < 1e-5, "{err}");
        // The null condition ignores the skill entirely.
        let other = Tensor::zeros((2, 4), DType::F32, &Device::Cpu)?;
        let eu2 = unet.forward(&x, &t, &other, &ones.zeros_like()?, &obs)?;
        assert_eq!(eu.to_vec3::<f32>()?, eu2.to_vec3::<f32>()?);
        // ... but not the observation.
        let eu3 = unet.forward(&x, &t, &cond, &ones.zeros_like()?, &(&obs + 0.5)?)?;
        assert_ne!(eu.to_vec3::<f32>()?, eu3.to_vec3::<f32>()?);
        Ok(())
    }
}
