//! The cosine noise schedule (Nichol & Dhariwal 2021) and the DDPM / DDIM coefficients.
//!
//! ᾱ(t) = f(t)/f(0), f(t) = cos²(((t/T) + s)/(1 + s) · π/2), t = 0..T, and
//! βₜ = 1 − ᾱ(t)/ᾱ(t−1) clipped to 0.999. Written here because candle's cosine schedule uses
//! integer division, and Diffuser's samples f at t·(T+1)/T (an off-by-one); ours is the closed
//! form, tested against it. Index i = 0..T−1 of every table is diffusion step t = i + 1.

use serde::{Deserialize, Serialize};

/// Noise schedule settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ScheduleConfig {
    /// Number of diffusion steps T.
    pub timesteps: usize,
    /// Cosine offset s.
    pub cosine_s: f64,
}

impl Default for ScheduleConfig {
    fn default() -> Self {
        Self {
            timesteps: 200,
            cosine_s: 0.008,
        }
    }
}

/// Precomputed per-step coefficients, all `Vec<f64>` of length T.
#[derive(Debug, Clone)]
pub struct Schedule {
    /// βᵢ
    pub betas: Vec<f64>,
    /// ᾱᵢ = Πⱼ≤ᵢ (1 − βⱼ)
    pub alphas_cumprod: Vec<f64>,
    /// ᾱᵢ₋₁ (1 for i = 0)
    pub alphas_cumprod_prev: Vec<f64>,
    /// Coefficient of x̂₀ in the posterior mean.
    pub posterior_mean_coef1: Vec<f64>,
    /// Coefficient of xₜ in the posterior mean.
    pub posterior_mean_coef2: Vec<f64>,
    /// log of the posterior variance, clipped at 1e-20.
    pub posterior_log_variance: Vec<f64>,
}

/// The closed form ᾱ(t) of the cosine schedule, for t in [0, T].
pub fn cosine_alpha_bar(t: f64, cfg: &ScheduleConfig) -> f64 {
    let f = |t: f64| {
        let x = (t / cfg.timesteps as f64 + cfg.cosine_s) / (1.0 + cfg.cosine_s)
            * std::f64::consts::FRAC_PI_2;
        x.cos().powi(2)
    };
    f(t) / f(0.0)
}

impl Schedule {
    /// Precomputes every coefficient once.
    pub fn new(cfg: &ScheduleConfig) -> Self {
        let n = cfg.timesteps;
        let betas: Vec<f64> = (1..=n)
            .map(|t| {
                let b =
                    1.0 - cosine_alpha_bar(t as f64, cfg) / cosine_alpha_bar(t as f64 - 1.0, cfg);
                b.clamp(0.0, 0.999)
            })
            .collect();
        let mut alphas_cumprod = Vec::with_capacity(n);
        let mut acc = 1.0;
        for b in &betas {
            acc *= 1.0 - b;
            alphas_cumprod.push(acc);
        }
        let alphas_cumprod_prev: Vec<f64> = std::iter::once(1.0)
            .chain(alphas_cumprod[..n - 1].iter().copied())
            .collect();
        let mut c1 = Vec::with_capacity(n);
        let mut c2 = Vec::with_capacity(n);
        let mut logvar = Vec::with_capacity(n);
        for i in 0..n {
            let (b, ab, abp) = (betas[i], alphas_cumprod[i], alphas_cumprod_prev[i]);
            c1.push(b * abp.sqrt() / (1.0 - ab));
            c2.push((1.0 - abp) * (1.0 - b).sqrt() / (1.0 - ab));
            logvar.push((b * (1.0 - abp) / (1.0 - ab)).max(1e-20).ln());
        }
        Self {
            betas,
            alphas_cumprod,
            alphas_cumprod_prev,
            posterior_mean_coef1: c1,
            posterior_mean_coef2: c2,
            posterior_log_variance: logvar,
        }
    }

    /// Number of steps T.
    pub fn len(&self) -> usize {
        self.betas.len()
    }

    /// Always false: a schedule has at least one step.
    pub fn is_empty(&self) -> bool {
        self.betas.is_empty()
    }

    /// `q(x_prev | x_i, x̂₀)` from step `i` to step `prev` (`None`: to the data, ᾱ = 1):
    /// `(coef of x̂₀, coef of x_i, log variance)`. With `prev = i − 1` these are the
    /// precomputed posterior coefficients; with a larger gap, the respaced step's
    /// (β' = 1 − ᾱᵢ/ᾱ_prev).
    pub fn posterior(&self, i: usize, prev: Option<usize>) -> (f64, f64, f64) {
        if prev == i.checked_sub(1) {
            return (
                self.posterior_mean_coef1[i],
                self.posterior_mean_coef2[i],
                self.posterior_log_variance[i],
            );
        }
        let ab = self.alphas_cumprod[i];
        let abp = prev.map_or(1.0, |p| self.alphas_cumprod[p]);
        let b = 1.0 - ab / abp;
        (
            b * abp.sqrt() / (1.0 - ab),
            (1.0 - abp) * (1.0 - b).sqrt() / (1.0 - ab),
            (b * (1.0 - abp) / (1.0 - ab)).max(1e-20).ln(),
        )
    }

    /// The `k` step indices DDIM visits, from noisiest to cleanest (evenly spaced, ending at 0).
    pub fn ddim_indices(&self, k: usize) -> Vec<usize> {
        let n = self.len();
        let k = k.clamp(1, n);
        let mut idx: Vec<usize> = (0..k).map(|j| j * n / k).collect();
        idx.reverse();
        idx
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cumulative_product_matches_closed_form() {
        let cfg = ScheduleConfig::default();
        let s = Schedule::new(&cfg);
        assert_eq!(s.len(), 200);
        // Every step except the last (where β would be 1 and is clipped to 0.999) reproduces ᾱ(t).
        for i in 0..199 {
            let closed = cosine_alpha_bar((i + 1) as f64, &cfg);
            assert!((s.alphas_cumprod[i] - closed).abs() < 1e-12, "step {i}");
        }
        assert!((s.betas[199] - 0.999).abs() < 1e-12);
        assert!(s.betas.windows(2).all(|w| w[0] <= w[1]), "betas increase");
        // Hand values: ᾱ(1) = cos²((1/200 + s)/(1+s)·π/2) / cos²(s/(1+s)·π/2).
        let f = |t: f64| {
            ((t / 200.0 + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2)
                .cos()
                .powi(2)
        };
        assert!((s.alphas_cumprod[0] - f(1.0) / f(0.0)).abs() < 1e-15);
        assert!((s.alphas_cumprod[99] - f(100.0) / f(0.0)).abs() < 1e-12);
    }

    #[test]
    fn posterior_coefficients_at_first_step_reduce_to_x0() {
        let s = Schedule::new(&ScheduleConfig::default());
        // At i = 0 the posterior mean is x̂₀ exactly (ᾱ₋₁ = 1).
        assert!((s.posterior_mean_coef1[0] - 1.0).abs() < 1e-12);
        assert!(s.posterior_mean_coef2[0].abs() < 1e-12);
        assert_eq!(s.ddim_indices(4), vec![150, 100, 50, 0]);
        assert_eq!(s.ddim_indices(1000).len(), 200);
    }

    #[test]
    fn a_respaced_posterior_is_the_posterior_of_the_merged_steps() {
        let s = Schedule::new(&ScheduleConfig::default());
        // Adjacent steps: the precomputed coefficients; the formula agrees with them.
        for i in 1..200 {
            let ab = s.alphas_cumprod[i];
            let abp = s.alphas_cumprod[i - 1];
            let b = 1.0 - ab / abp;
            assert!((b - s.betas[i]).abs() < 1e-9, "β at {i}");
            assert_eq!(s.posterior(i, Some(i - 1)).0, s.posterior_mean_coef1[i]);
        }
        // A gap: the mean of x̂₀ = x_t = 1 has the variance-preserving form, and the variance
        // lies between the one-step posterior's and the gap's forward variance.
        let (c1, c2, lv) = s.posterior(150, Some(100));
        let (ab, abp) = (s.alphas_cumprod[150], s.alphas_cumprod[100]);
        assert!((c1 - (1.0 - ab / abp) * abp.sqrt() / (1.0 - ab)).abs() < 1e-12);
        assert!(c2 > 0.0 && lv.exp() > s.posterior_log_variance[150].exp());
        assert!(lv.exp() < 1.0 - ab / abp);
    }
}
