//! Inverse dynamics Ψ: the action that takes latent s_t to s_{t+1}.
//!
//! `[s_t, (s_{t+1} − s_t)/m] (B, 2·latent_dim) → MLP(ReLU) → a_t (B, action_dim)`, normalised
//! units; the displacement is scaled like the planner's plans (`normalizer.delta`).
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
}

impl Default for InverseDynamicsConfig {
    fn default() -> Self {
        Self {
            hidden_dim: 256,
            layers: 2,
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
        let mut dims = vec![2 * latent_dim];
        dims.extend(std::iter::repeat_n(cfg.hidden_dim, cfg.layers));
        dims.push(action_dim);
        let layers = dims
            .windows(2)
            .enumerate()
            .map(|(i, w)| candle_nn::linear(w[0], w[1], vb.pp(format!("layers.{i}"))))
            .collect::<Result<_>>()?;
        Ok(Self { layers })
    }

    /// `s (B, D)`, normalised displacement to the next latent `(B, D)` → `a (B, A)`.
    pub fn forward(&self, s: &Tensor, s_next: &Tensor) -> Result<Tensor> {
        let mut h = Tensor::cat(&[s, s_next], 1)?;
        for (i, layer) in self.layers.iter().enumerate() {
            h = layer.forward(&h)?;
            if i + 1 < self.layers.len() {
                h = h.relu()?;
            }
        }
        Ok(h)
    }
}
