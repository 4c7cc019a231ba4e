//! The high-level skill predictor: a small causal transformer over language and state tokens.
//!
//! Tokens `[lang₁..lang_L, s_{t−C+1}+τ, …, s_t+τ]` → LayerNorm → GPT-2 blocks (pre-LN, causal,
//! padding masked) → `ln_f` → head on the last (current) state token → continuous skill z̃.
//! Unlike the public code, padded language tokens and padded history slots are masked out.

use super::layers::{LayerNorm, dropout, masked_mean};
use super::normalizer::LimitsNormalizer;
use super::rng::Rng;
use candle_core::{D, DType, Module, Result, Tensor};
use candle_nn::{Embedding, Linear, VarBuilder};
use serde::{Deserialize, Serialize};

/// Skill predictor settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SkillPredictorConfig {
    /// Token width.
    pub dim: usize,
    /// Attention heads.
    pub heads: usize,
    /// Transformer blocks.
    pub layers: usize,
    /// MLP width inside a block.
    pub mlp_dim: usize,
    /// Dropout on embeddings, attention and residuals (training only).
    pub dropout: f64,
    /// Observation history length C (the current step included).
    pub context: usize,
    /// Size of the timestep embedding table; later steps use the last row.
    pub max_timestep: usize,
    /// Size of the continuous skill vector z̃ (the codebook projects it to its code size).
    pub skill_dim: usize,
    /// Add a linear read-out of the mean language token to z̃, so the instruction reaches the
    /// skill directly and the history adds to it (docs/method.md measures it; off = the paper).
    pub language_skip: bool,
    /// With `language_skip`: standardise the mean language token per dimension over the training
    /// instructions before the skip's LayerNorm (`normalizer.language`, fitted by the trainer),
    /// so instructions that share most of their words ("open" / "close the drawer") enter the
    /// skip as far apart as they differ, not as close as their shared words make them.
    pub standardise_language: bool,
}

impl Default for SkillPredictorConfig {
    fn default() -> Self {
        Self {
            dim: 128,
            heads: 4,
            layers: 1,
            mlp_dim: 512,
            dropout: 0.1,
            context: 8,
            max_timestep: 200,
            skill_dim: 128,
            language_skip: false,
            standardise_language: false,
        }
    }
}

/// The inputs of one batch of skill predictions.
#[derive(Debug)]
pub struct SkillInputs {
    /// Language tokens `(B, L, lang_dim)`.
    pub lang: Tensor,
    /// 1 for real tokens, 0 for padding, `(B, L)`.
    pub lang_mask: Tensor,
    /// Observation latents `(B, C, latent_dim)`, pre-padded.
    pub states: Tensor,
    /// 1 for real history slots, 0 for padding, `(B, C)`.
    pub state_mask: Tensor,
    /// Episode step of each slot `(B, C)` u32.
    pub timesteps: Tensor,
}

impl SkillInputs {
    /// The newest history slot, the current observation's latent `(B, latent_dim)`.
    pub fn current(&self) -> Result<Tensor> {
        let c = self.states.dim(1)?;
        self.states.narrow(1, c - 1, 1)?.squeeze(1)
    }
}

#[derive(Debug, Clone)]
struct Block {
    ln1: LayerNorm,
    qkv: Linear,
    proj: Linear,
    ln2: LayerNorm,
    fc: Linear,
    fc_out: Linear,
    heads: usize,
    p: f64,
}

impl Block {
    fn new(cfg: &SkillPredictorConfig, vb: VarBuilder) -> Result<Self> {
        let d = cfg.dim;
        Ok(Self {
            ln1: LayerNorm::new(d, 1e-5, vb.pp("ln1"))?,
            qkv: candle_nn::linear(d, 3 * d, vb.pp("qkv"))?,
            proj: candle_nn::linear(d, d, vb.pp("proj"))?,
            ln2: LayerNorm::new(d, 1e-5, vb.pp("ln2"))?,
            fc: candle_nn::linear(d, cfg.mlp_dim, vb.pp("fc"))?,
            fc_out: candle_nn::linear(cfg.mlp_dim, d, vb.pp("fc_out"))?,
            heads: cfg.heads,
            p: cfg.dropout,
        })
    }

    /// The block's outputs at positions `first..S`, `(B, S − first, d)`, for `xs (B, S, d)` and
    /// the additive attention bias `(B, 1, S, S)`. Keys and values come from every position;
    /// queries, the projection and the MLP only from the kept ones — the skill head reads the
    /// last position alone, so the last block computes only that one (a third of the
    /// predictor's arithmetic otherwise).
    fn forward(
        &self,
        xs: &Tensor,
        bias: &Tensor,
        first: usize,
        rng: Option<&mut Rng>,
    ) -> Result<Tensor> {
        let (b, s, d) = xs.dims3()?;
        let (heads, dh, n) = (self.heads, d / self.heads, s - first);
        let mut rng = rng;
        let mut drop = |t: Tensor| -> Result<Tensor> {
            match rng.as_deref_mut() {
                Some(r) => dropout(&t, self.p, r),
                None => Ok(t),
            }
        };
        // 1. attention: the qkv projection's rows are [q; k; v]
        let (w, w_bias) = (self.qkv.weight(), self.qkv.bias());
        let rows = |from: usize, count: usize| -> Result<Linear> {
            let bias = w_bias.map(|t| t.narrow(0, from, count)).transpose()?;
            Ok(Linear::new(w.narrow(0, from, count)?, bias))
        };
        let heads_first = |t: Tensor, len: usize| -> Result<Tensor> {
            t.reshape((b, len, heads, dh))?
                .transpose(1, 2)?
                .contiguous() // (B, h, len, dh)
        };
        let normed = self.ln1.forward(xs)?;
        let kv = rows(d, 2 * d)?.forward(&normed)?.reshape((b, s, 2, d))?;
        let k = heads_first(kv.narrow(2, 0, 1)?.squeeze(2)?, s)?;
        let v = heads_first(kv.narrow(2, 1, 1)?.squeeze(2)?, s)?;
        let kept = normed.narrow(1, first, n)?.contiguous()?; // a strided input would take
        // candle's broadcast matmul
        let q = heads_first(rows(0, d)?.forward(&kept)?, n)?;
        let att =
            (q.matmul(&k.t()?)? / (dh as f64).sqrt())?.broadcast_add(&bias.narrow(2, first, n)?)?; // (B, h, n, S)
        let att = drop(candle_nn::ops::softmax(&att, D::Minus1)?)?;
        let y = att.matmul(&v)?.transpose(1, 2)?.reshape((b, n, d))?;
        let xs = (xs.narrow(1, first, n)? + drop(self.proj.forward(&y)?)?)?;
        // 2. MLP
        let h = self
            .fc_out
            .forward(&self.fc.forward(&self.ln2.forward(&xs)?)?.relu()?)?;
        &xs + drop(h)?
    }
}

/// The skill predictor.
#[derive(Debug, Clone)]
pub struct SkillPredictor {
    embed_lang: Linear,
    embed_state: Linear,
    embed_timestep: Embedding,
    embed_ln: LayerNorm,
    blocks: Vec<Block>,
    ln_f: LayerNorm,
    head: Linear,
    /// `language_skip`: mean language token → LayerNorm → skill. The norm puts the instruction
    /// on the scale of the transformer's (LayerNorm'd) read-out from the first step, so the
    /// codebook's k-means initialisation sees instructions apart, not only states.
    lang_skip: Option<(LayerNorm, Linear)>,
    /// `standardise_language`: the training instructions' spread of the mean language token.
    lang_spread: Option<LimitsNormalizer>,
    cfg: SkillPredictorConfig,
}

impl SkillPredictor {
    /// Builds it for `lang_dim`-wide language tokens and `latent_dim` observation latents.
    pub fn new(
        lang_dim: usize,
        latent_dim: usize,
        cfg: &SkillPredictorConfig,
        vb: VarBuilder,
    ) -> Result<Self> {
        if !cfg.dim.is_multiple_of(cfg.heads) {
            candle_core::bail!(
                "skill_predictor: dim {} not divisible by heads {}",
                cfg.dim,
                cfg.heads
            );
        }
        let blocks = (0..cfg.layers)
            .map(|i| Block::new(cfg, vb.pp(format!("blocks.{i}"))))
            .collect::<Result<_>>()?;
        Ok(Self {
            embed_lang: candle_nn::linear(lang_dim, cfg.dim, vb.pp("embed_lang"))?,
            embed_state: candle_nn::linear(latent_dim, cfg.dim, vb.pp("embed_state"))?,
            embed_timestep: candle_nn::embedding(
                cfg.max_timestep,
                cfg.dim,
                vb.pp("embed_timestep"),
            )?,
            embed_ln: LayerNorm::new(cfg.dim, 1e-5, vb.pp("embed_ln"))?,
            blocks,
            ln_f: LayerNorm::new(cfg.dim, 1e-5, vb.pp("ln_f"))?,
            head: candle_nn::linear(cfg.dim, cfg.skill_dim, vb.pp("head"))?,
            lang_skip: if cfg.language_skip {
                Some((
                    LayerNorm::new(lang_dim, 1e-5, vb.pp("lang_skip_ln"))?,
                    candle_nn::linear(lang_dim, cfg.skill_dim, vb.pp("lang_skip"))?,
                ))
            } else {
                None
            },
            lang_spread: None,
            cfg: cfg.clone(),
        })
    }

    /// Reads the language skip's input through `spread` (the model passes the stored
    /// `normalizer.language` when `standardise_language` is set).
    pub fn with_language_spread(mut self, spread: LimitsNormalizer) -> Self {
        self.lang_spread = Some(spread);
        self
    }

    /// Continuous skills z̃ `(B, skill_dim)`, read at the last state token. Dropout is on when
    /// `rng` is given (training).
    pub fn forward(&self, inp: &SkillInputs, mut rng: Option<&mut Rng>) -> Result<Tensor> {
        let l = inp.lang.dim(1)?;
        let c = inp.states.dim(1)?;
        let s = l + c;
        // 1. tokens
        let ts = inp
            .timesteps
            .clamp(0u32, (self.cfg.max_timestep - 1) as u32)?;
        let lang = self.embed_lang.forward(&inp.lang)?;
        let states = self
            .embed_state
            .forward(&inp.states)?
            .add(&self.embed_timestep.forward(&ts)?)?;
        let mut xs = self.embed_ln.forward(&Tensor::cat(&[lang, states], 1)?)?; // (B, S, d)
        if let Some(r) = rng.as_deref_mut() {
            xs = dropout(&xs, self.cfg.dropout, r)?;
        }
        // 2. causal + padding mask, as an additive bias (B, 1, S, S)
        let keys = Tensor::cat(&[&inp.lang_mask, &inp.state_mask], 1)?.to_dtype(DType::F32)?; // (B, S)
        let causal: Vec<f32> = (0..s * s)
            .map(|i| if i % s <= i / s { 1.0 } else { 0.0 })
            .collect();
        let causal = Tensor::from_vec(causal, (1, s, s), xs.device())?;
        let allowed = keys.unsqueeze(1)?.broadcast_mul(&causal)?; // (B, S, S)
        let bias = ((allowed - 1.0)? * 1e9)?.unsqueeze(1)?;
        // 3. blocks
        for (i, block) in self.blocks.iter().enumerate() {
            let first = if i + 1 == self.blocks.len() { s - 1 } else { 0 };
            xs = block.forward(&xs, &bias, first, rng.as_deref_mut())?;
        }
        // 4. read the current step: the last block kept only it
        let last = self.ln_f.forward(&xs.squeeze(1)?)?;
        let z = self.head.forward(&last)?;
        match &self.lang_skip {
            Some((ln, skip)) => {
                let mut pooled = masked_mean(&inp.lang, &inp.lang_mask)?;
                if let Some(spread) = &self.lang_spread {
                    pooled = spread.normalize(&pooled)?;
                }
                z + skip.forward(&ln.forward(&pooled)?)?
            }
            None => Ok(z),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::normalizer::Limits;
    use crate::policy::params::ParamStore;
    use candle_core::Device;

    fn inputs(l: usize, pad_lang: usize) -> Result<SkillInputs> {
        let dev = Device::Cpu;
        let mut rng = Rng::new(1);
        let lang = Tensor::from_vec(rng.normal_vec(l * 6), (1, l, 6), &dev)?;
        let mask: Vec<u32> = (0..l).map(|i| u32::from(i < l - pad_lang)).collect();
        Ok(SkillInputs {
            lang,
            lang_mask: Tensor::from_vec(mask, (1, l), &dev)?,
            states: Tensor::from_vec(rng.normal_vec(3 * 4), (1, 3, 4), &dev)?,
            state_mask: Tensor::new(&[[0u32, 1, 1]], &dev)?,
            timesteps: Tensor::new(&[[0u32, 0, 1]], &dev)?,
        })
    }

    #[test]
    fn a_block_kept_at_the_last_position_is_its_full_output_there() -> Result<()> {
        let store = ParamStore::new(0);
        let cfg = SkillPredictorConfig {
            dim: 16,
            heads: 4,
            mlp_dim: 32,
            ..Default::default()
        };
        let block = Block::new(&cfg, store.var_builder())?;
        let (b, s) = (3, 7);
        let mut rng = Rng::new(2);
        let xs = Tensor::from_vec(rng.normal_vec(b * s * 16), (b, s, 16), &Device::Cpu)?;
        let causal: Vec<f32> = (0..s * s)
            .map(|i| if i % s <= i / s { 0.0 } else { -1e9 })
            .collect();
        let bias = Tensor::from_vec(causal, (1, 1, s, s), &Device::Cpu)?.repeat((b, 1, 1, 1))?;
        let full = block.forward(&xs, &bias, 0, None)?.narrow(1, s - 1, 1)?;
        let last = block.forward(&xs, &bias, s - 1, None)?;
        let diff = (full - last)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(diff < 1e-5, "{diff}");
        Ok(())
    }

    /// A predictor small enough to test, over a history of 3.
    fn small(language_skip: bool) -> SkillPredictorConfig {
        SkillPredictorConfig {
            dim: 16,
            heads: 4,
            mlp_dim: 32,
            context: 3,
            language_skip,
            ..Default::default()
        }
    }

    #[test]
    fn padding_is_masked_out() -> Result<()> {
        padding_is_masked_out_with(false)?;
        padding_is_masked_out_with(true) // the language skip pools real tokens only
    }

    fn padding_is_masked_out_with(language_skip: bool) -> Result<()> {
        let store = ParamStore::new(0);
        let cfg = small(language_skip);
        let sp = SkillPredictor::new(6, 4, &cfg, store.var_builder())?;
        let a = inputs(5, 0)?;
        // The same tokens with two garbage padding tokens inserted before the states.
        let mut b = inputs(5, 0)?;
        let garbage = Tensor::ones((1, 2, 6), DType::F32, &Device::Cpu)?;
        b.lang = Tensor::cat(&[&b.lang, &garbage], 1)?;
        b.lang_mask = Tensor::cat(
            &[
                &b.lang_mask,
                &Tensor::zeros((1, 2), DType::U32, &Device::Cpu)?,
            ],
            1,
        )?;
        let (za, zb) = (sp.forward(&a, None)?, sp.forward(&b, None)?);
        let diff = (za - zb)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(diff < 1e-5, "{diff}");
        Ok(())
    }

    #[test]
    fn a_standardised_skip_puts_near_instructions_apart() -> Result<()> {
        // Two instructions 1% apart on a large shared token: the skip's LayerNorm alone keeps
        // them 1% apart; standardised over the pair, they are as far apart as two unrelated ones.
        let store = ParamStore::new(0);
        let cfg = SkillPredictorConfig {
            standardise_language: true,
            ..small(true)
        };
        let shared: Vec<f32> = Rng::new(3).normal_vec(6).iter().map(|v| 10.0 * v).collect();
        let nudge: Vec<f32> = Rng::new(4).normal_vec(6).iter().map(|v| 0.1 * v).collect();
        let lang = |sign: f32| -> Vec<f32> {
            shared
                .iter()
                .zip(&nudge)
                .map(|(s, n)| s + sign * n)
                .collect()
        };
        let spread = Limits {
            lo: shared
                .iter()
                .zip(&nudge)
                .map(|(s, n)| s - n.abs())
                .collect(),
            hi: shared
                .iter()
                .zip(&nudge)
                .map(|(s, n)| s + n.abs())
                .collect(),
        };
        spread.store_into(&store, "spread")?;
        let plain = SkillPredictor::new(6, 4, &cfg, store.var_builder().pp("sp"))?;
        let spread = LimitsNormalizer::new(6, store.var_builder().pp("spread"))?;
        let standardised = SkillPredictor::new(6, 4, &cfg, store.var_builder().pp("sp"))?
            .with_language_spread(spread);
        let gap = |sp: &SkillPredictor| -> Result<f32> {
            let mut z = Vec::new();
            for sign in [-1.0, 1.0] {
                let mut inp = inputs(1, 0)?;
                inp.lang = Tensor::from_vec(lang(sign), (1, 1, 6), &Device::Cpu)?;
                z.push(sp.forward(&inp, None)?);
            }
            let d = (&z[0] - &z[1])?
                .sqr()?
                .sum_all()?
                .sqrt()?
                .to_scalar::<f32>()?;
            Ok(d / z[0].sqr()?.sum_all()?.sqrt()?.to_scalar::<f32>()?)
        };
        let (before, after) = (gap(&plain)?, gap(&standardised)?);
        assert!(after > 10.0 * before && after > 0.1, "{before} → {after}");
        Ok(())
    }
}
