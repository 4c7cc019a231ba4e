//! Small layers the method needs that candle 0.11 lacks a backward for, or lacks outright.
//!
//! candle's fused `LayerNorm` and `softmax_last_dim` have no gradient, and its Mish overflows to
//! NaN gradients above ~88 (shared/reference/rust-stack.md §4), so these are written from
//! primitives that all have a backward — except LayerNorm, a fused op with its own backward
//! (`train_ops::LayerNormOp`, held to the primitive formula in its tests).

use super::rng::Rng;
use super::train_ops::LayerNormOp;
use candle_core::{D, Module, Result, Tensor};
use candle_nn::VarBuilder;

/// Layer normalisation over the last dimension, built from differentiable primitives.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl LayerNorm {
    /// `weight` (ones) and `bias` (zeros) of size `dim`.
    pub fn new(dim: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints(dim, "weight", candle_nn::Init::Const(1.0))?;
        let bias = vb.get_with_hints(dim, "bias", candle_nn::Init::Const(0.0))?;
        Ok(Self { weight, bias, eps })
    }
}

impl Module for LayerNorm {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        xs.contiguous()?.apply_op3(
            &self.weight,
            &self.bias,
            LayerNormOp {
                eps: self.eps as f32,
            },
        )
    }
}

/// Mish, `x · tanh(softplus(x))`, with a softplus that cannot overflow:
/// `softplus(x) = max(x, 0) + ln(1 + e^{-|x|})`.
pub fn mish(xs: &Tensor) -> Result<Tensor> {
    let softplus = (xs.relu()? + (xs.abs()?.neg()?.exp()? + 1.0)?.log()?)?;
    xs * softplus.tanh()?
}

/// Mean over the real tokens: `tokens (B, L, H)`, `mask (B, L)` (1 = real) → `(B, H)`.
pub fn masked_mean(tokens: &Tensor, mask: &Tensor) -> Result<Tensor> {
    let m = mask
        .to_dtype(candle_core::DType::F32)?
        .unsqueeze(D::Minus1)?;
    tokens
        .broadcast_mul(&m)?
        .sum(1)?
        .broadcast_div(&m.sum(1)?.clamp(1f32, f32::MAX)?)
}

/// Inverted dropout with a mask drawn from our seeded generator (candle's CPU RNG is unseeded).
pub fn dropout(xs: &Tensor, p: f64, rng: &mut Rng) -> Result<Tensor> {
    if p <= 0.0 {
        return Ok(xs.clone());
    }
    let scale = (1.0 / (1.0 - p)) as f32;
    let mask: Vec<f32> = (0..xs.elem_count())
        .map(|_| if rng.uniform() < p { 0.0 } else { scale })
        .collect();
    xs * Tensor::from_vec(mask, xs.shape(), xs.device())?
}

/// A per-sample 0/1 mask of shape `(n, 1)` that keeps each row with probability `1 - p`.
pub fn keep_mask(n: usize, p: f64, rng: &mut Rng, dev: &candle_core::Device) -> Result<Tensor> {
    let m: Vec<f32> = (0..n)
        .map(|_| if rng.uniform() < p { 0.0 } else { 1.0 })
        .collect();
    Tensor::from_vec(m, (n, 1), dev)
}

/// `Linear → act → Linear`, the shape of every embedding MLP in the method.
#[derive(Debug, Clone)]
pub struct Mlp2 {
    fc1: candle_nn::Linear,
    fc2: candle_nn::Linear,
}

impl Mlp2 {
    /// `d_in → hidden → d_out`, weights under `fc1` and `fc2`.
    pub fn new(d_in: usize, hidden: usize, d_out: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            fc1: candle_nn::linear(d_in, hidden, vb.pp("fc1"))?,
            fc2: candle_nn::linear(hidden, d_out, vb.pp("fc2"))?,
        })
    }
}

impl Module for Mlp2 {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&mish(&self.fc1.forward(xs)?)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn layer_norm_matches_closed_form_and_has_gradients() -> Result<()> {
        let store = crate::policy::params::ParamStore::new(0);
        let ln = LayerNorm::new(4, 1e-5, store.var_builder())?;
        let x = Var::new(&[[1f32, 2., 3., 4.], [0., 0., 0., 8.]], &Device::Cpu)?;
        let y = ln.forward(x.as_tensor())?.to_vec2::<f32>()?;
        let s = (1.25f32 + 1e-5).sqrt();
        assert!((y[0][0] + 1.5 / s).abs() < 1e-5);
        let grads = ln.forward(x.as_tensor())?.sqr()?.sum_all()?.backward()?;
        assert!(grads.get(x.as_tensor()).is_some());
        Ok(())
    }

    #[test]
    fn mish_is_finite_with_finite_gradient_for_large_inputs() -> Result<()> {
        let x = Var::new(&[-100f32, -1., 0., 1., 89., 1000.], &Device::Cpu)?;
        let y = mish(x.as_tensor())?;
        let v = y.to_vec1::<f32>()?;
        assert!((v[3] - 0.865_098).abs() < 1e-5 && (v[5] - 1000.0).abs() < 1e-3);
        let g = y
            .sum_all()?
            .backward()?
            .get(x.as_tensor())
            .unwrap()
            .to_vec1::<f32>()?;
        assert!(g.iter().all(|g| g.is_finite()), "{g:?}");
        assert!((g[4] - 1.0).abs() < 1e-4);
        Ok(())
    }
}
