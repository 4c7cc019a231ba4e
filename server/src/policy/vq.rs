//! The vector-quantised skill codebook (van den Oord et al. 2017, EMA variant).
//!
//! `z̃ (B, skill_dim) → project_in → (B, code_dim) → nearest code → project_out → (B, skill_dim)`.
//! The codebook is not a parameter: it is updated by exponential moving averages of the inputs
//! assigned to each code (decay 0.99, Laplace smoothing), initialised by k-means on the first
//! training batch. Gradients pass straight through the quantiser; the loss is commitment only.
//! The buffers (`codebook`, `cluster_size`, `embed_avg`, `initted`) live in the parameter store
//! so they are saved with the weights, but no optimiser ever sees them.

use super::rng::Rng;
use candle_core::{D, Device, Module, Result, Tensor, Var};
use candle_nn::{Linear, VarBuilder};
use serde::{Deserialize, Serialize};

/// Codebook settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VqConfig {
    /// Number of codes (skills).
    pub num_codes: usize,
    /// Dimension of the codes, after `project_in`.
    pub code_dim: usize,
    /// EMA decay of the cluster sizes and sums.
    pub decay: f64,
    /// Laplace smoothing epsilon.
    pub eps: f64,
    /// Weight of the commitment loss.
    pub commitment_weight: f64,
    /// k-means iterations for the initialisation on the first batch.
    pub kmeans_iters: usize,
    /// Codes whose EMA cluster size falls below this are re-seeded from the batch (0 = off, as in
    /// the paper).
    pub dead_code_threshold: f64,
}

impl Default for VqConfig {
    fn default() -> Self {
        Self {
            num_codes: 20,
            code_dim: 16,
            decay: 0.99,
            eps: 1e-5,
            commitment_weight: 0.1,
            kmeans_iters: 10,
            dead_code_threshold: 0.0,
        }
    }
}

/// What one quantisation returns.
#[derive(Debug)]
pub struct VqOutput {
    /// The quantised skill after `project_out`, `(B, skill_dim)`; straight-through in training.
    pub quantized: Tensor,
    /// The chosen code per row.
    pub indices: Vec<u32>,
    /// `commitment_weight · MSE(x, sg(q))` (a scalar).
    pub commitment_loss: Tensor,
    /// The detached inputs in code space `(B, code_dim)`, for the EMA update.
    pub codes_in: Tensor,
}

/// The quantiser with its projections and EMA buffers.
#[derive(Debug, Clone)]
pub struct VectorQuantizer {
    project_in: Linear,
    project_out: Linear,
    codebook: Var,
    cluster_size: Var,
    embed_avg: Var,
    initted: Var,
    cfg: VqConfig,
}

fn buffer(vb: &VarBuilder, shape: impl Into<candle_core::Shape>, name: &str) -> Result<Var> {
    let t = vb.get_with_hints(shape, name, candle_nn::Init::Const(0.0))?;
    // The ParamStore hands back the stored Var's tensor; wrap it so it can be updated in place.
    Var::from_tensor(&t)
}

impl VectorQuantizer {
    /// The modules trained by gradient (the projections in and out of code space); the codebook
    /// itself follows its EMA.
    pub const TRAINED: [&'static str; 2] = ["project_in", "project_out"];

    /// Builds the quantiser for skill vectors of size `skill_dim`.
    pub fn new(skill_dim: usize, cfg: &VqConfig, vb: VarBuilder) -> Result<Self> {
        let (n, d) = (cfg.num_codes, cfg.code_dim);
        Ok(Self {
            project_in: candle_nn::linear(skill_dim, d, vb.pp(Self::TRAINED[0]))?,
            project_out: candle_nn::linear(d, skill_dim, vb.pp(Self::TRAINED[1]))?,
            codebook: buffer(&vb, (n, d), "codebook")?,
            cluster_size: buffer(&vb, n, "cluster_size")?,
            embed_avg: buffer(&vb, (n, d), "embed_avg")?,
            initted: buffer(&vb, 1, "initted")?,
            cfg: cfg.clone(),
        })
    }

    /// True once the k-means initialisation has run.
    pub fn is_initialized(&self) -> Result<bool> {
        Ok(self.initted.as_tensor().to_vec1::<f32>()?[0] > 0.5)
    }

    /// Nearest code (squared Euclidean) for each row of `x (B, code_dim)`.
    fn nearest(&self, x: &Tensor) -> Result<Vec<u32>> {
        let e = self.codebook.as_tensor();
        // ‖x−e‖² = ‖x‖² − 2x·e + ‖e‖²; ‖x‖² does not change the argmin.
        let d = (e
            .sqr()?
            .sum(D::Minus1)?
            .unsqueeze(0)?
            .broadcast_sub(&(x.matmul(&e.t()?)? * 2.0)?))?;
        d.argmin(D::Minus1)?.to_vec1::<u32>()
    }

    /// `z (B, skill_dim)` in the codebook's space `(B, code_dim)`, where codes are chosen.
    pub fn project(&self, z: &Tensor) -> Result<Tensor> {
        self.project_in.forward(z)
    }

    /// The nearest code of each row of `x (B, code_dim)` (a projected skill).
    pub fn codes_of(&self, x: &Tensor) -> Result<Vec<u32>> {
        self.nearest(x)
    }

    /// Quantises `z (B, skill_dim)`. In training the result is straight-through and the
    /// codebook is k-means initialised on the first call.
    pub fn forward(&self, z: &Tensor, train: bool, rng: &mut Rng) -> Result<VqOutput> {
        let x = self.project_in.forward(z)?; // (B, d)
        let codes_in = x.detach();
        if train && !self.is_initialized()? {
            self.kmeans_init(&codes_in, rng)?;
        }
        let indices = self.nearest(&codes_in)?;
        let idx = Tensor::new(indices.as_slice(), z.device())?;
        let q = self.codebook.as_tensor().index_select(&idx, 0)?.detach(); // (B, d)
        let commitment_loss = ((&x - &q)?.sqr()?.mean_all()? * self.cfg.commitment_weight)?;
        let q = if train {
            (&x + (&q - &x)?.detach())?
        } else {
            q
        };
        let quantized = self.project_out.forward(&q)?;
        Ok(VqOutput {
            quantized,
            indices,
            commitment_loss,
            codes_in,
        })
    }

    /// k-means (Lloyd, `kmeans_iters` rounds) on one batch; seeds the EMA buffers with the result.
    fn kmeans_init(&self, x: &Tensor, rng: &mut Rng) -> Result<()> {
        let (b, d) = x.dims2()?;
        let n = self.cfg.num_codes;
        let rows = x.to_vec2::<f32>()?;
        let mut centers: Vec<Vec<f32>> = (0..n).map(|_| rows[rng.below(b)].clone()).collect();
        let mut counts = vec![0f32; n];
        for _ in 0..self.cfg.kmeans_iters.max(1) {
            let mut sums = vec![vec![0f32; d]; n];
            counts = vec![0f32; n];
            for r in &rows {
                let k = nearest_row(r, &centers);
                counts[k] += 1.0;
                sums[k].iter_mut().zip(r).for_each(|(s, v)| *s += v);
            }
            for k in 0..n {
                if counts[k] > 0.0 {
                    centers[k] = sums[k].iter().map(|s| s / counts[k]).collect();
                }
            }
        }
        let flat: Vec<f32> = centers.concat();
        let cb = Tensor::from_vec(flat, (n, d), &Device::Cpu)?;
        self.codebook.set(&cb)?;
        self.embed_avg.set(&cb)?;
        self.cluster_size
            .set(&Tensor::ones(n, candle_core::DType::F32, &Device::Cpu)?)?;
        self.initted
            .set(&Tensor::ones(1, candle_core::DType::F32, &Device::Cpu)?)?;
        Ok(())
    }

    /// One EMA update of the codebook from the batch's detached inputs and their codes.
    pub fn ema_update(&self, codes_in: &Tensor, indices: &[u32], rng: &mut Rng) -> Result<()> {
        let rows = codes_in.to_vec2::<f32>()?;
        let mut cs = self.cluster_size.as_tensor().to_vec1::<f32>()?;
        let mut ea = self.embed_avg.as_tensor().to_vec2::<f32>()?;
        let embed = ema_step(
            &mut cs,
            &mut ea,
            &rows,
            indices,
            self.cfg.decay as f32,
            self.cfg.eps as f32,
        );
        let mut embed = embed;
        if self.cfg.dead_code_threshold > 0.0 {
            for k in 0..cs.len() {
                if (cs[k] as f64) < self.cfg.dead_code_threshold {
                    let r = rows[rng.below(rows.len())].clone();
                    embed[k] = r.clone();
                    ea[k] = r;
                    cs[k] = 1.0;
                }
            }
        }
        let (n, d) = (cs.len(), ea[0].len());
        self.cluster_size
            .set(&Tensor::from_vec(cs, n, &Device::Cpu)?)?;
        self.embed_avg
            .set(&Tensor::from_vec(ea.concat(), (n, d), &Device::Cpu)?)?;
        self.codebook
            .set(&Tensor::from_vec(embed.concat(), (n, d), &Device::Cpu)?)?;
        Ok(())
    }
}

fn nearest_row(r: &[f32], centers: &[Vec<f32>]) -> usize {
    let dist = |c: &Vec<f32>| c.iter().zip(r).map(|(a, b)| (a - b) * (a - b)).sum::<f32>();
    (0..centers.len())
        .min_by(|&a, &b| dist(&centers[a]).total_cmp(&dist(&centers[b])))
        .unwrap_or(0)
}

/// The EMA codebook update, on plain vectors:
/// `cs ← λ·cs + (1−λ)·counts`, `ea ← λ·ea + (1−λ)·Σx`,
/// `ĉs = (cs + ε) / (n + K·ε) · n` with `n = Σcs`, and `codebook = ea / ĉs`.
pub fn ema_step(
    cluster_size: &mut [f32],
    embed_avg: &mut [Vec<f32>],
    rows: &[Vec<f32>],
    indices: &[u32],
    decay: f32,
    eps: f32,
) -> Vec<Vec<f32>> {
    let k = cluster_size.len();
    let d = embed_avg[0].len();
    let mut counts = vec![0f32; k];
    let mut sums = vec![vec![0f32; d]; k];
    for (r, &i) in rows.iter().zip(indices) {
        counts[i as usize] += 1.0;
        sums[i as usize]
            .iter_mut()
            .zip(r)
            .for_each(|(s, v)| *s += v);
    }
    for i in 0..k {
        cluster_size[i] = decay * cluster_size[i] + (1.0 - decay) * counts[i];
        for j in 0..d {
            embed_avg[i][j] = decay * embed_avg[i][j] + (1.0 - decay) * sums[i][j];
        }
    }
    let n: f32 = cluster_size.iter().sum();
    (0..k)
        .map(|i| {
            let smoothed = (cluster_size[i] + eps) / (n + k as f32 * eps) * n;
            embed_avg[i].iter().map(|v| v / smoothed).collect()
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ema_step_matches_hand_computation() {
        // Two codes in 2-d; three inputs, two assigned to code 0 and one to code 1.
        let mut cs = vec![1.0f32, 1.0];
        let mut ea = vec![vec![1.0f32, 0.0], vec![0.0, 1.0]];
        let rows = vec![vec![2.0f32, 0.0], vec![4.0, 2.0], vec![0.0, 3.0]];
        let embed = ema_step(&mut cs, &mut ea, &rows, &[0, 0, 1], 0.5, 0.0);
        // cs = 0.5·1 + 0.5·2 = 1.5 and 0.5·1 + 0.5·1 = 1.0
        assert_eq!(cs, vec![1.5, 1.0]);
        // ea₀ = 0.5·(1,0) + 0.5·(6,2) = (3.5, 1); ea₁ = 0.5·(0,1) + 0.5·(0,3) = (0, 2)
        assert_eq!(ea, vec![vec![3.5, 1.0], vec![0.0, 2.0]]);
        // With ε = 0 the smoothing is the identity: codebook = ea / cs.
        assert_eq!(embed, vec![vec![3.5 / 1.5, 1.0 / 1.5], vec![0.0, 2.0]]);
        // With ε > 0: ĉs = (cs+ε)/(n+Kε)·n.
        let (mut cs, mut ea) = (vec![1.0f32, 0.0], vec![vec![1.0f32], vec![0.0]]);
        let e = ema_step(&mut cs, &mut ea, &[], &[], 1.0, 0.5);
        assert!((e[0][0] - 1.0 / ((1.5 / 2.0) * 1.0)).abs() < 1e-6);
    }

    #[test]
    fn straight_through_gradient_reaches_the_input() -> Result<()> {
        let store = crate::policy::params::ParamStore::new(3);
        let cfg = VqConfig {
            num_codes: 4,
            code_dim: 2,
            ..Default::default()
        };
        let vq = VectorQuantizer::new(3, &cfg, store.var_builder())?;
        let z = Var::new(
            &[
                [0.3f32, -1.0, 2.0],
                [1.0, 0.5, -0.2],
                [0.0, 0.1, 0.0],
                [2.0, 2.0, 2.0],
            ],
            &Device::Cpu,
        )?;
        let mut rng = Rng::new(0);
        let out = vq.forward(z.as_tensor(), true, &mut rng)?;
        assert!(vq.is_initialized()?);
        // Gradient of a loss on the quantised output reaches z through project_in (straight-through),
        // and the commitment loss has a gradient too.
        let grads = out.quantized.sum_all()?.backward()?;
        let g = grads
            .get(z.as_tensor())
            .expect("gradient reaches z")
            .abs()?
            .sum_all()?
            .to_scalar::<f32>()?;
        assert!(g > 0.0);
        let grads = out.commitment_loss.backward()?;
        assert!(grads.get(z.as_tensor()).is_some());
        // In eval mode there is no path from z through the codes.
        let out = vq.forward(z.as_tensor(), false, &mut rng)?;
        assert!(
            out.quantized
                .sum_all()?
                .backward()?
                .get(z.as_tensor())
                .is_none()
        );
        Ok(())
    }
}
