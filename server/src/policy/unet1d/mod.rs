//! The temporal U-Net ε-model of Diffuser / Decision Diffuser, conditioned on the skill.
//!
//! `x (B, H, D)`, diffusion step `t (B,)`, skill `z (B, skill_dim)` and a per-sample condition
//! mask `(B, 1)` → `ε̂ (B, H, D)`. The skill goes through Λ (the condition MLP); its output is
//! multiplied by the mask (0 = the null condition of classifier-free guidance) and concatenated
//! with the time embedding; every residual block adds a projection of that embedding.
//! The current observation's latent `s (B, D)` reaches the network as `cfg.observation` says
//! (never masked: guidance drops the skill, not the state; docs/method.md measures the choices).
//! Departure from the paper: upsampling is nearest-neighbour ×2 + Conv1d(k3) instead of
//! ConvTranspose1d(k4, s2), which has no backward in candle. Activations are `(B, L, C)`.

use super::conv1d::{Conv, ConvBlock};
use super::layers::{Mlp2, mish};
use super::train_ops::AddOverRowsOp;
use candle_core::{D, DType, Module, Result, Tensor};
use candle_nn::{Linear, VarBuilder};
use serde::{Deserialize, Serialize};

/// U-Net settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct UNetConfig {
    /// Base channel count (also the size of the time and skill embeddings).
    pub dim: usize,
    /// Channel multiplier per resolution level.
    pub dim_mults: Vec<usize>,
    /// Convolution kernel size (odd).
    pub kernel_size: usize,
    /// GroupNorm groups.
    pub groups: usize,
    /// How the network sees the current observation's latent.
    pub observation: ObservationInput,
    /// Past observed displacements the observation embedding also reads (0: the current latent
    /// only; `embedding` only). The latent carries positions, not velocities; where the body lags
    /// its command, where it goes next depends on how it has been moving.
    pub observation_history: usize,
}

/// How the U-Net sees the current latent. Plans are displacements from it (index 0 is always
/// zero), so without it a plan could depend on the state only through the skill.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ObservationInput {
    /// Not at all (the models shipped before the observation was given to the planner).
    None,
    /// An MLP of the latent, concatenated with the time and skill embeddings that every
    /// residual block reads.
    #[default]
    Embedding,
    /// The latent as extra input channels, repeated at every horizon position.
    Channels,
}

impl Default for UNetConfig {
    fn default() -> Self {
        Self {
            dim: 128,
            dim_mults: vec![1, 4, 8],
            kernel_size: 5,
            groups: 8,
            observation: ObservationInput::default(),
            observation_history: 0,
        }
    }
}

impl UNetConfig {
    /// Checks what the network's shape needs.
    pub fn validate(&self, horizon: usize) -> Result<()> {
        let down = 1usize << self.dim_mults.len().saturating_sub(1);
        if self.dim_mults.is_empty() || !horizon.is_multiple_of(down) {
            candle_core::bail!(
                "unet: horizon {horizon} must be divisible by 2^(levels-1) = {down}"
            );
        }
        if self.observation_history > 0 && self.observation != ObservationInput::Embedding {
            candle_core::bail!("unet: observation_history needs observation \"embedding\"");
        }
        if self.kernel_size.is_multiple_of(2) {
            candle_core::bail!("unet: kernel_size must be odd, got {}", self.kernel_size);
        }
        if self
            .dim_mults
            .iter()
            .any(|m| !(self.dim * m).is_multiple_of(self.groups))
            || !self.dim.is_multiple_of(2)
        {
            candle_core::bail!(
                "unet: every channel count dim·mult must be divisible by groups {}",
                self.groups
            );
        }
        Ok(())
    }
}

/// `out = block2(block1(x) + W·mish(emb)) + residual(x)`.
#[derive(Debug, Clone)]
struct ResidualBlock {
    block1: ConvBlock,
    block2: ConvBlock,
    emb_proj: Linear,
    residual: Option<Conv>,
}

impl ResidualBlock {
    fn new(
        c_in: usize,
        c_out: usize,
        emb_dim: usize,
        cfg: &UNetConfig,
        vb: VarBuilder,
    ) -> Result<Self> {
        let residual = if c_in != c_out {
            Some(Conv::new(c_in, c_out, 1, (0, 0), vb.pp("residual"))?)
        } else {
            None
        };
        Ok(Self {
            block1: ConvBlock::new(c_in, c_out, cfg.kernel_size, cfg.groups, vb.pp("block1"))?,
            block2: ConvBlock::new(c_out, c_out, cfg.kernel_size, cfg.groups, vb.pp("block2"))?,
            emb_proj: candle_nn::linear(emb_dim, c_out, vb.pp("emb_proj"))?,
            residual,
        })
    }

    /// `xs (B, L, C_in)`, `e = W·mish(emb) (B, C_out)` (its [`project`](Self::project)ion, added
    /// at every position) → `(B, L, C_out)`.
    fn forward(&self, xs: &Tensor, e: &Tensor) -> Result<Tensor> {
        let h = self
            .block2
            .forward(&self.block1.forward(xs)?.apply_op2(e, AddOverRowsOp)?)?;
        let r = match &self.residual {
            Some(conv) => conv.forward(xs)?,
            None => xs.clone(),
        };
        h + r
    }

    /// `W·mish(emb)`: `emb_act (B, E)` → `(B, C_out)`.
    fn project(&self, emb_act: &Tensor) -> Result<Tensor> {
        self.emb_proj.forward(emb_act)
    }
}

/// Sinusoidal embedding of the diffusion step: `[sin(t·fᵢ), cos(t·fᵢ)]`, `fᵢ = e^{−i·ln(10⁴)/(half−1)}`.
pub fn sinusoidal_embedding(t: &Tensor, dim: usize) -> Result<Tensor> {
    let half = dim / 2;
    let scale = (10_000f64).ln() / (half as f64 - 1.0).max(1.0);
    let freqs: Vec<f32> = (0..half)
        .map(|i| (-(i as f64) * scale).exp() as f32)
        .collect();
    let freqs = Tensor::new(freqs.as_slice(), t.device())?.unsqueeze(0)?; // (1, half)
    let args = t
        .to_dtype(DType::F32)?
        .unsqueeze(1)?
        .broadcast_mul(&freqs)?; // (B, half)
    Tensor::cat(&[args.sin()?, args.cos()?], D::Minus1)
}

/// One resolution level of the down path.
#[derive(Debug, Clone)]
struct DownLevel {
    res1: ResidualBlock,
    res2: ResidualBlock,
    down: Option<Conv>,
}

/// One resolution level of the up path.
#[derive(Debug, Clone)]
struct UpLevel {
    res1: ResidualBlock,
    res2: ResidualBlock,
    up: Option<Conv>,
}

/// The ε-model.
#[derive(Debug, Clone)]
pub struct TemporalUnet {
    time_mlp: Mlp2,
    cond_mlp: Mlp2,
    /// The current latent's embedding (`ObservationInput::Embedding` only).
    obs_mlp: Option<Mlp2>,
    observation: ObservationInput,
    downs: Vec<DownLevel>,
    mid1: ResidualBlock,
    mid2: ResidualBlock,
    ups: Vec<UpLevel>,
    final_block: ConvBlock,
    final_conv: Conv,
    dim: usize,
    /// Set on a frozen copy: `mish(time_mlp(sinusoidal(t)))` for every step `t`, `(T, dim)`.
    time_table: Option<Tensor>,
    /// Set on a frozen copy: every residual block's embedding projection, in forward order, as
    /// one `(E, Σ C_out)` product over packed weights — all read the same embedding.
    emb_projection: Option<Conv>,
}

/// What every denoising step of one plan reads besides the noisy plan and the step: `mish` of
/// the skill's embedding (zero where masked) ⊕ of the observation's, and the observation itself
/// (for `channels`). It does not change between steps, so sampling embeds it once.
#[derive(Debug, Clone)]
pub struct Conditioning {
    /// `(B, dim or 2·dim)`.
    emb: Tensor,
    /// `(B, D)` or `(B, (1 + k)·D)`.
    obs: Tensor,
}

impl TemporalUnet {
    /// A U-Net over `transition_dim`-channel sequences, conditioned on `cond_dim` skills.
    pub fn new(
        transition_dim: usize,
        cond_dim: usize,
        cfg: &UNetConfig,
        vb: VarBuilder,
    ) -> Result<Self> {
        let dim = cfg.dim;
        let (obs_mlp, emb_dim, in_dim) = match cfg.observation {
            ObservationInput::None => (None, 2 * dim, transition_dim),
            ObservationInput::Embedding => (
                Some(Mlp2::new(
                    (1 + cfg.observation_history) * transition_dim,
                    dim * 4,
                    dim,
                    vb.pp("obs_mlp"),
                )?),
                3 * dim,
                transition_dim,
            ),
            ObservationInput::Channels => (None, 2 * dim, 2 * transition_dim),
        };
        let mut chans = vec![in_dim];
        chans.extend(cfg.dim_mults.iter().map(|m| dim * m));
        let pairs: Vec<(usize, usize)> = chans.windows(2).map(|w| (w[0], w[1])).collect();
        let n = pairs.len();
        let mut downs = Vec::with_capacity(n);
        for (i, &(c_in, c_out)) in pairs.iter().enumerate() {
            let vb = vb.pp(format!("downs.{i}"));
            downs.push(DownLevel {
                res1: ResidualBlock::new(c_in, c_out, emb_dim, cfg, vb.pp("res1"))?,
                res2: ResidualBlock::new(c_out, c_out, emb_dim, cfg, vb.pp("res2"))?,
                // k3, stride 2, padding 1: computed at stride 1, then every other output kept.
                down: if i + 1 < n {
                    Some(Conv::new(c_out, c_out, 3, (1, 1), vb.pp("down"))?)
                } else {
                    None
                },
            });
        }
        let mid = chans[n];
        let mut ups = Vec::with_capacity(n - 1);
        for (i, &(c_in, c_out)) in pairs[1..].iter().rev().enumerate() {
            let vb = vb.pp(format!("ups.{i}"));
            ups.push(UpLevel {
                res1: ResidualBlock::new(c_out * 2, c_in, emb_dim, cfg, vb.pp("res1"))?,
                res2: ResidualBlock::new(c_in, c_in, emb_dim, cfg, vb.pp("res2"))?,
                up: Some(Conv::new(c_in, c_in, 3, (1, 1), vb.pp("up"))?),
            });
        }
        Ok(Self {
            time_mlp: Mlp2::new(dim, dim * 4, dim, vb.pp("time_mlp"))?,
            cond_mlp: Mlp2::new(cond_dim, dim * 4, dim, vb.pp("cond_mlp"))?,
            downs,
            mid1: ResidualBlock::new(mid, mid, emb_dim, cfg, vb.pp("mid1"))?,
            mid2: ResidualBlock::new(mid, mid, emb_dim, cfg, vb.pp("mid2"))?,
            ups,
            final_block: ConvBlock::new(
                chans[1],
                chans[1],
                cfg.kernel_size,
                cfg.groups,
                vb.pp("final_block"),
            )?,
            final_conv: Conv::new(chans[1], transition_dim, 1, (0, 0), vb.pp("final_conv"))?,
            obs_mlp,
            observation: cfg.observation,
            dim,
            time_table: None,
            emb_projection: None,
        })
    }

    /// `x (B, H, D)`, `t (B,)` u32 step indices, `cond (B, cond_dim)`, `cond_mask (B, 1)`,
    /// the current latent `obs (B, D)` — followed by its `observation_history` past displacements,
    /// `(B, (1 + k)·D)`, for `embedding` — → `(B, H, D)`.
    pub fn forward(
        &self,
        x: &Tensor,
        t: &Tensor,
        cond: &Tensor,
        cond_mask: &Tensor,
        obs: &Tensor,
    ) -> Result<Tensor> {
        self.forward_conditioned(x, t, &self.conditioning(cond, cond_mask, obs)?)
    }

    /// The step-independent part of [`forward`](Self::forward)'s inputs, embedded.
    pub fn conditioning(
        &self,
        cond: &Tensor,
        cond_mask: &Tensor,
        obs: &Tensor,
    ) -> Result<Conditioning> {
        let mut parts = vec![self.cond_mlp.forward(cond)?.broadcast_mul(cond_mask)?];
        if let Some(mlp) = &self.obs_mlp {
            parts.push(mlp.forward(obs)?);
        }
        Ok(Conditioning {
            emb: mish(&Tensor::cat(&parts, D::Minus1)?)?,
            obs: obs.clone(),
        })
    }

    /// `mish` of the time embedding, `t (B,)` → `(B, dim)`: looked up where frozen.
    fn time_embedding(&self, t: &Tensor) -> Result<Tensor> {
        match &self.time_table {
            Some(table) => table.index_select(t, 0),
            None => mish(&self.time_mlp.forward(&sinusoidal_embedding(t, self.dim)?)?),
        }
    }

    /// The residual blocks in the order a forward visits them.
    fn blocks(&self) -> Vec<&ResidualBlock> {
        let down = self.downs.iter().flat_map(|l| [&l.res1, &l.res2]);
        let up = self.ups.iter().flat_map(|l| [&l.res1, &l.res2]);
        down.chain([&self.mid1, &self.mid2]).chain(up).collect()
    }

    /// Where frozen, every block's projection of `emb (B, E)` from one product, in
    /// [`blocks`](Self::blocks) order (each output column is computed as its block's own
    /// product would compute it); `None` where each block projects for itself.
    fn joint_projections(&self, emb: &Tensor) -> Result<Option<Vec<Tensor>>> {
        let Some(joint) = &self.emb_projection else {
            return Ok(None);
        };
        let all = joint.forward(&emb.unsqueeze(1)?)?.squeeze(1)?; // (B, Σ C_out)
        let mut start = 0;
        self.blocks()
            .iter()
            .map(|b| {
                let c = b.emb_proj.weight().dim(0)?;
                start += c;
                all.narrow(1, start - c, c)?.contiguous()
            })
            .collect::<Result<_>>()
            .map(Some)
    }

    /// [`forward`](Self::forward) with the condition embedded by [`conditioning`](Self::conditioning).
    pub fn forward_conditioned(&self, x: &Tensor, t: &Tensor, c: &Conditioning) -> Result<Tensor> {
        // 1. embeddings: every residual block reads mish(time ⊕ masked Λ(z) ⊕ the latent's), and
        // mish is element-wise, so its parts are computed apart.
        let emb = Tensor::cat(&[&self.time_embedding(t)?, &c.emb], D::Minus1)?; // (B, 2·dim or 3·dim)
        // 2. down path, keeping skips
        let mut h = match self.observation {
            ObservationInput::Channels => {
                let (b, l, d) = x.dims3()?;
                let repeated = c.obs.unsqueeze(1)?.broadcast_as((b, l, d))?;
                Tensor::cat(&[x, &repeated], 2)? // (B, H, 2D)
            }
            ObservationInput::None | ObservationInput::Embedding => x.clone(), // (B, H, D)
        }; // channels last throughout
        let mut joint = self.joint_projections(&emb)?.map(Vec::into_iter);
        let mut e = |block: &ResidualBlock| match &mut joint {
            Some(all) => Ok(all.next().expect("one projection per block: this is a bug")),
            None => block.project(&emb),
        };
        let mut skips = Vec::with_capacity(self.downs.len());
        for level in &self.downs {
            h = level
                .res2
                .forward(&level.res1.forward(&h, &e(&level.res1)?)?, &e(&level.res2)?)?;
            skips.push(h.clone());
            if let Some(down) = &level.down {
                h = down.forward_stride2(&h)?;
            }
        }
        // 3. middle
        h = self
            .mid2
            .forward(&self.mid1.forward(&h, &e(&self.mid1)?)?, &e(&self.mid2)?)?;
        // 4. up path (the finest skip is unused, as in Diffuser)
        for level in &self.ups {
            let skip = skips.pop().expect("one skip per level: this is a bug");
            h = Tensor::cat(&[&h, &skip], 2)?;
            h = level
                .res2
                .forward(&level.res1.forward(&h, &e(&level.res1)?)?, &e(&level.res2)?)?;
            if let Some(up) = &level.up {
                // nearest-neighbour ×2 along L, then a k3 conv
                let (b, l, c) = h.dims3()?;
                h = up.forward(&h.unsqueeze(2)?.broadcast_as((b, l, 2, c))?.reshape((
                    b,
                    2 * l,
                    c,
                ))?)?;
            }
        }
        // 5. output
        self.final_conv.forward(&self.final_block.forward(&h)?)
    }
}

mod frozen;

#[cfg(test)]
mod tests;
