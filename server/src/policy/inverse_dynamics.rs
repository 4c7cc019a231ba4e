//! Inverse dynamics Ψ: the action that takes latent s_t to s_{t+1}.
//!
//! `[s_t, past, (s_{t+1} − s_t)/m] (B, (2 + k)·latent_dim) → MLP(ReLU) → a_t (B, action_dim)`,
//! normalised units; displacements are scaled like the planner's plans (`normalizer.delta`).
//! `past` holds the last k observed steps `(s_{t−j+1} − s_{t−j})/m`, j = 1..k (`history`; 0 in
//! the paper). Why: where the commanded position runs ahead of the body (LOReL-style's mocap
//! target, which the hand follows over ~6 steps), the action that made a transition depends on
//! motion the current latent does not show; without it Ψ regresses towards the mean action.
//! The paper writes Ψ([s̃_t, s̃_{t+1}], i_t) with i_t the current observation; our encoders make
//! the latent the observation's own feature, so the planner closes the loop by feeding the
//! *observed* current latent as s_t and the *planned* next latent as s_{t+1}.

use candle_core::{Module, Result, Tensor};
use candle_nn::{Linear, VarBuilder};
use serde::{Deserialize, Serialize};

/// Inverse-dynamics settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct InverseDynamicsConfig {
    /// Hidden width.
    pub hidden_dim: usize,
    /// Hidden layers.
    pub layers: usize,
    /// Past observed displacements Ψ also reads (0: only s_t and the planned next latent).
    pub history: usize,
    /// An inference setting: the normalised action (Ψ's; flat BC's for that baseline) is
    /// multiplied by this, per dimension (about the middle of the action range), before it is
    /// un-normalised and clipped; empty = 1. Why:
    /// where a transition does not determine its action (LOReL-style images: the hand lags the
    /// invisible mocap target), a regressor trained with MSE predicts a shrunk action — the right
    /// direction at a fraction of the size (docs/images.md measures it).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub gain: Vec<f32>,
}

impl Default for InverseDynamicsConfig {
    fn default() -> Self {
        Self {
            hidden_dim: 256,
            layers: 2,
            history: 0,
            gain: Vec::new(),
        }
    }
}

impl InverseDynamicsConfig {
    /// Applies [`Self::gain`] to one normalised action in place.
    pub fn apply_gain(&self, action: &mut [f32]) {
        for (a, g) in action.iter_mut().zip(&self.gain) {
            *a *= g;
        }
    }
}

/// The MLP.
#[derive(Debug, Clone)]
pub struct InverseDynamics {
    layers: Vec<Linear>,
}

impl InverseDynamics {
    /// Ψ for `latent_dim` latents and `action_dim` actions.
    pub fn new(
        latent_dim: usize,
        action_dim: usize,
        cfg: &InverseDynamicsConfig,
        vb: VarBuilder,
    ) -> Result<Self> {
        let mut dims = vec![(2 + cfg.history) * latent_dim];
        dims.extend(std::iter::repeat_n(cfg.hidden_dim, cfg.layers));
        dims.push(action_dim);
        let layers = dims
            .windows(2)
            .enumerate()
            .map(|(i, w)| candle_nn::linear(w[0], w[1], vb.pp(format!("layers.{i}"))))
            .collect::<Result<_>>()?;
        Ok(Self { layers })
    }

    /// `s (B, D)`, the past displacements `(B, k·D)` (`None` when k = 0), normalised
    /// displacement to the next latent `(B, D)` → `a (B, A)`.
    pub fn forward(&self, s: &Tensor, past: Option<&Tensor>, s_next: &Tensor) -> Result<Tensor> {
        let mut h = match past {
            Some(p) => Tensor::cat(&[s, p, s_next], 1)?,
            None => Tensor::cat(&[s, s_next], 1)?,
        };
        for (i, layer) in self.layers.iter().enumerate() {
            h = layer.forward(&h)?;
            if i + 1 < self.layers.len() {
                h = h.relu()?;
            }
        }
        Ok(h)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::params::ParamStore;
    use candle_core::Device;

    #[test]
    fn the_past_is_an_input() -> Result<()> {
        let store = ParamStore::new(3);
        let cfg = InverseDynamicsConfig {
            history: 2,
            ..Default::default()
        };
        let psi = InverseDynamics::new(3, 2, &cfg, store.var_builder())?;
        let s = Tensor::ones((1, 3), candle_core::DType::F32, &Device::Cpu)?;
        let next = (&s * 0.5)?;
        let act = |past: f32| -> Result<Tensor> {
            let past = Tensor::full(past, (1, 6), &Device::Cpu)?;
            psi.forward(&s, Some(&past), &next)
        };
        let (a, b) = (act(0.0)?, act(1.0)?);
        assert_eq!(a.dims(), &[1, 2]);
        let diff = (a - b)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(diff > 1e-4, "the past displacements must change the action");
        Ok(())
    }

    #[test]
    fn the_gain_scales_each_dimension_and_defaults_to_one() {
        let mut a = [0.1f32, -0.2, 0.5];
        InverseDynamicsConfig::default().apply_gain(&mut a);
        assert_eq!(a, [0.1, -0.2, 0.5]);
        let cfg = InverseDynamicsConfig {
            gain: vec![4.0, 4.0, 1.0],
            ..Default::default()
        };
        cfg.apply_gain(&mut a);
        assert_eq!(a, [0.4, -0.8, 0.5]);
    }
}
