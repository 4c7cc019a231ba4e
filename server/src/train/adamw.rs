//! AdamW with state that can be saved and restored (candle's keeps its moments private),
//! plus global-norm gradient clipping.

use anyhow::Context;
use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};
use std::collections::HashMap;
use std::path::Path;

/// AdamW hyper-parameters.
#[derive(Debug, Clone, Copy)]
pub struct AdamWParams {
    /// Learning rate.
    pub lr: f64,
    /// β₁.
    pub beta1: f64,
    /// β₂.
    pub beta2: f64,
    /// ε.
    pub eps: f64,
    /// Decoupled weight decay.
    pub weight_decay: f64,
}

/// The optimiser over a named set of variables.
pub struct AdamW {
    vars: Vec<(String, Var)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    /// Steps taken.
    pub t: u64,
    /// Hyper-parameters (the learning rate may be changed between steps).
    pub params: AdamWParams,
}

impl AdamW {
    /// An optimiser over `vars` with zero moments.
    pub fn new(vars: Vec<(String, Var)>, params: AdamWParams) -> candle_core::Result<Self> {
        let m = vars
            .iter()
            .map(|(_, v)| v.zeros_like())
            .collect::<candle_core::Result<Vec<_>>>()?;
        let v = m.clone();
        Ok(Self {
            vars,
            m,
            v,
            t: 0,
            params,
        })
    }

    /// The variables this optimiser updates.
    pub fn vars(&self) -> impl Iterator<Item = &Var> {
        self.vars.iter().map(|(_, v)| v)
    }

    /// Global L2 norm of the gradients of this optimiser's variables.
    pub fn grad_norm(&self, grads: &GradStore) -> candle_core::Result<f64> {
        let mut total = 0f64;
        for (_, var) in &self.vars {
            if let Some(g) = grads.get(var) {
                total += g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
            }
        }
        Ok(total.sqrt())
    }

    /// One step; gradients are scaled down to norm `clip` first when `clip > 0`. Returns the
    /// gradient norm before clipping.
    pub fn step(&mut self, grads: &GradStore, clip: f64) -> candle_core::Result<f64> {
        let norm = self.grad_norm(grads)?;
        let scale = if clip > 0.0 && norm > clip {
            clip / norm
        } else {
            1.0
        };
        self.t += 1;
        let p = self.params;
        let (bc1, bc2) = (
            1.0 - p.beta1.powi(self.t as i32),
            1.0 - p.beta2.powi(self.t as i32),
        );
        for (i, (_, var)) in self.vars.iter().enumerate() {
            let Some(g) = grads.get(var) else { continue };
            // Detached: a gradient still records the ops that made it (from the forward
            // activations), and the moments would otherwise chain every step's graph together.
            let g = (g.detach() * scale)?;
            self.m[i] = ((&self.m[i] * p.beta1)? + (&g * (1.0 - p.beta1))?)?;
            self.v[i] = ((&self.v[i] * p.beta2)? + (g.sqr()? * (1.0 - p.beta2))?)?;
            let update = ((&self.m[i] / bc1)? / ((&self.v[i] / bc2)?.sqrt()? + p.eps)?)?;
            let w = ((var.as_tensor() * (1.0 - p.lr * p.weight_decay))? - (update * p.lr)?)?;
            var.set(&w)?;
        }
        Ok(norm)
    }

    /// Saves the moments (`m.<name>`, `v.<name>`) to a safetensors file.
    pub fn save(&self, path: &Path) -> anyhow::Result<()> {
        let mut ts: Vec<(String, &Tensor)> = Vec::new();
        for (i, (name, _)) in self.vars.iter().enumerate() {
            ts.push((format!("m.{name}"), &self.m[i]));
            ts.push((format!("v.{name}"), &self.v[i]));
        }
        safetensors::tensor::serialize_to_file(ts, None, path)
            .with_context(|| format!("writing {}", path.display()))?;
        Ok(())
    }

    /// Restores the moments saved by [`AdamW::save`]; `t` is restored by the caller.
    pub fn load(&mut self, path: &Path) -> anyhow::Result<()> {
        let map: HashMap<String, Tensor> =
            candle_core::safetensors::load(path, &candle_core::Device::Cpu)
                .with_context(|| format!("reading optimiser state {}", path.display()))?;
        for (i, (name, _)) in self.vars.iter().enumerate() {
            self.m[i] = map
                .get(&format!("m.{name}"))
                .with_context(|| format!("optimiser state lacks m.{name}"))?
                .clone();
            self.v[i] = map
                .get(&format!("v.{name}"))
                .with_context(|| format!("optimiser state lacks v.{name}"))?
                .clone();
        }
        Ok(())
    }
}
