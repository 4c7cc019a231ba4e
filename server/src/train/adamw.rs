//! AdamW with state that can be saved and restored (candle's keeps its moments private),
//! plus global-norm gradient clipping. The update is one pass over each variable's values in
//! plain f32 loops: written as tensor ops it was a dozen passes, each allocating.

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
    /// First and second moments, one flat buffer per variable.
    m: Vec<Vec<f32>>,
    v: Vec<Vec<f32>>,
    /// Steps taken.
    pub t: u64,
    /// Hyper-parameters (the learning rate may be changed between steps).
    pub params: AdamWParams,
}

impl AdamW {
    /// An optimiser over `vars` with zero moments.
    pub fn new(vars: Vec<(String, Var)>, params: AdamWParams) -> candle_core::Result<Self> {
        let m: Vec<Vec<f32>> = vars
            .iter()
            .map(|(_, v)| vec![0f32; v.elem_count()])
            .collect();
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

    /// Each variable's gradient as flat values (None where it has none) and their global norm.
    fn gradients(&self, grads: &GradStore) -> candle_core::Result<(Vec<Option<Vec<f32>>>, f64)> {
        let mut total = 0f64;
        let flat = self
            .vars
            .iter()
            .map(|(_, var)| {
                grads
                    .get(var)
                    .map(|g| {
                        let g = g.flatten_all()?.to_vec1::<f32>()?;
                        total += g.iter().map(|&x| f64::from(x * x)).sum::<f64>();
                        Ok(g)
                    })
                    .transpose()
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok((flat, total.sqrt()))
    }

    /// One step; gradients are scaled down to norm `clip` first when `clip > 0`. Returns the
    /// gradient norm before clipping.
    pub fn step(&mut self, grads: &GradStore, clip: f64) -> candle_core::Result<f64> {
        let (flat, norm) = self.gradients(grads)?;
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
        let f = |x: f64| x as f32;
        let (scale, b1, b2, eps) = (f(scale), f(p.beta1), f(p.beta2), f(p.eps));
        let (c1, c2) = (f(1.0 - p.beta1), f(1.0 - p.beta2));
        let (inv_bc1, inv_bc2, lr, decay) = (
            f(1.0 / bc1),
            f(1.0 / bc2),
            f(p.lr),
            f(1.0 - p.lr * p.weight_decay),
        );
        for (i, ((_, var), g)) in self.vars.iter().zip(flat).enumerate() {
            let Some(g) = g else { continue };
            let mut w = var.as_tensor().flatten_all()?.to_vec1::<f32>()?;
            let (m, v) = (&mut self.m[i], &mut self.v[i]);
            for (((w, &g), m), v) in w.iter_mut().zip(&g).zip(m.iter_mut()).zip(v.iter_mut()) {
                let g = g * scale;
                *m = *m * b1 + g * c1;
                *v = *v * b2 + g * g * c2;
                let update = (*m * inv_bc1) / ((*v * inv_bc2).sqrt() + eps);
                *w = *w * decay - update * lr;
            }
            var.set(&Tensor::from_vec(w, var.shape(), var.device())?)?;
        }
        Ok(norm)
    }

    /// Saves the moments (`m.<name>`, `v.<name>`) to a safetensors file.
    pub fn save(&self, path: &Path) -> anyhow::Result<()> {
        let mut ts: Vec<(String, Tensor)> = Vec::new();
        for (i, (name, var)) in self.vars.iter().enumerate() {
            for (prefix, moment) in [("m", &self.m[i]), ("v", &self.v[i])] {
                let t = Tensor::from_slice(moment, var.shape(), var.device())?;
                ts.push((format!("{prefix}.{name}"), t));
            }
        }
        safetensors::tensor::serialize_to_file(ts.iter().map(|(n, t)| (n, t)), None, path)
            .with_context(|| format!("writing {}", path.display()))?;
        Ok(())
    }

    /// Restores the moments saved by [`AdamW::save`]; `t` is restored by the caller.
    pub fn load(&mut self, path: &Path) -> anyhow::Result<()> {
        let map: HashMap<String, Tensor> =
            candle_core::safetensors::load(path, &candle_core::Device::Cpu)
                .with_context(|| format!("reading optimiser state {}", path.display()))?;
        for (i, (name, var)) in self.vars.iter().enumerate() {
            for (prefix, moment) in [("m", &mut self.m[i]), ("v", &mut self.v[i])] {
                let key = format!("{prefix}.{name}");
                let t = map
                    .get(&key)
                    .with_context(|| format!("optimiser state lacks {key}"))?;
                anyhow::ensure!(
                    t.dims() == var.dims(),
                    "optimiser state {key} has shape {:?}, the variable {:?}",
                    t.dims(),
                    var.dims()
                );
                *moment = t.flatten_all()?.to_vec1::<f32>()?;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// Two steps on `w` with the loss `Σ g·w` (constant gradient `g`) against AdamW's closed form.
    #[test]
    fn steps_follow_the_closed_form_and_save_and_load_the_moments() -> anyhow::Result<()> {
        let w0 = [0.5f32, -1.0, 2.0];
        let g = [0.3f32, -0.2, 4.0];
        let var = Var::from_slice(&w0, 3, &Device::Cpu)?;
        let params = AdamWParams {
            lr: 0.01,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.1,
        };
        let mut opt = AdamW::new(vec![("w".into(), var.clone())], params)?;
        let gt = Tensor::from_slice(&g, 3, &Device::Cpu)?;
        for _ in 0..2 {
            let grads = (var.as_tensor() * &gt)?.sum_all()?.backward()?;
            opt.step(&grads, 0.0)?;
        }
        // With a constant gradient, m̂ = g and v̂ = g² at every step: each step moves w by
        // lr · g / (|g| + ε) after the decay.
        let got = var.as_tensor().to_vec1::<f32>()?;
        for i in 0..3 {
            let mut w = f64::from(w0[i]);
            for _ in 0..2 {
                let g = f64::from(g[i]);
                w = w * (1.0 - params.lr * params.weight_decay) - params.lr * g / (g.abs() + 1e-8);
            }
            assert!(
                (f64::from(got[i]) - w).abs() < 1e-5,
                "w[{i}]: {} vs {w}",
                got[i]
            );
        }
        let dir = std::env::temp_dir().join(format!("adamw-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir)?;
        let path = dir.join("opt.safetensors");
        opt.save(&path)?;
        let mut restored = AdamW::new(vec![("w".into(), var.clone())], params)?;
        restored.load(&path)?;
        assert_eq!((&restored.m, &restored.v), (&opt.m, &opt.v));
        std::fs::remove_dir_all(&dir)?;
        Ok(())
    }
}
