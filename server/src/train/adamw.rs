//! AdamW with state that can be saved and restored (candle's keeps its moments private),
//! plus global-norm gradient clipping. The update is one pass over each variable's values in
//! plain f32 loops, in place: written as tensor ops it was a dozen passes, each allocating, and
//! merging the shards' gradients by tensor ops and copying gradients and weights out and back
//! was most of a two-thread step's serial time (docs/training-speed.md, "The optimiser in place").

use super::adamw_loops::{Constants, Merged, transposed};
use anyhow::Context;
use candle_core::backprop::GradStore;
use candle_core::{CpuStorage, InplaceOp1, Layout, Storage, Tensor, Var};
use rayon::prelude::*;
use std::cell::RefCell;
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
    /// Per variable, the merged gradient of a sharded step (kept: allocated once).
    scratch: Vec<Vec<f32>>,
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
        let scratch = vars.iter().map(|_| Vec::new()).collect();
        Ok(Self {
            vars,
            m,
            v,
            scratch,
            t: 0,
            params,
        })
    }

    /// The variables this optimiser updates.
    pub fn vars(&self) -> impl Iterator<Item = &Var> {
        self.vars.iter().map(|(_, v)| v)
    }

    /// One step; gradients are scaled down to norm `clip` first when `clip > 0`. Returns the
    /// gradient norm before clipping.
    pub fn step(&mut self, grads: &GradStore, clip: f64) -> candle_core::Result<f64> {
        self.step_shards(std::slice::from_ref(grads), &[1.0], clip, None)
    }

    /// One step on the gradient `Σᵢ wᵢ·gᵢ` of the shards' stores (`weights` their share of the
    /// batch), merged element by element as it is used, so no merged gradient is ever allocated.
    /// With a `pool` the variables are updated on its threads; each variable's arithmetic is the
    /// same on any thread, so the result does not depend on the pool. Returns the norm before
    /// clipping.
    pub fn step_shards(
        &mut self,
        stores: &[GradStore],
        weights: &[f64],
        clip: f64,
        pool: Option<&rayon::ThreadPool>,
    ) -> candle_core::Result<f64> {
        let mut grads: Vec<Vec<(Tensor, f32)>> = self
            .vars
            .iter()
            .map(|(_, var)| {
                stores
                    .iter()
                    .zip(weights)
                    .filter_map(|(store, &w)| store.get(var).map(|g| Ok((g.clone(), w as f32))))
                    .collect()
            })
            .collect::<candle_core::Result<_>>()?;
        let mut work: Vec<_> = self
            .vars
            .iter()
            .zip(grads.iter_mut())
            .zip(self.m.iter_mut().zip(self.v.iter_mut()))
            .zip(self.scratch.iter_mut())
            .filter(|(((_, g), _), _)| !g.is_empty())
            .map(|(((var, g), moments), scratch)| (var, g, moments, scratch))
            .collect();
        // Pass 1: the squared norm of each variable's merged gradient, summed in variable order
        // (up to two stores are merged as they are read, more written once into the scratch
        // buffer, which pass 2 reads). A
        // transposed gradient (a Linear's weight) is made contiguous here, on the pool.
        let sums = on_pool(pool, || {
            work.par_iter_mut()
                .map(|(_, g, _, scratch)| {
                    for (t, _) in g.iter_mut() {
                        *t = contiguous_gradient(t)?;
                    }
                    with_slices(g, |s| Ok(Merged::of(s, scratch).squared_norm()))
                })
                .collect::<candle_core::Result<Vec<f64>>>()
        })?;
        let norm = sums.iter().sum::<f64>().sqrt();
        let scale = if clip > 0.0 && norm > clip {
            clip / norm
        } else {
            1.0
        };
        self.t += 1;
        let k = constants(&self.params, self.t, scale);
        on_pool(pool, || {
            work.into_par_iter()
                .try_for_each(|((_, var), g, (m, v), scratch)| {
                    with_slices(g, |s| {
                        var.as_tensor().inplace_op1(&Update {
                            grad: Merged::written(s, scratch),
                            moments: RefCell::new((m, v)),
                            k,
                        })
                    })
                })
        })?;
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

fn constants(p: &AdamWParams, t: u64, scale: f64) -> Constants {
    let f = |x: f64| x as f32;
    Constants {
        scale: f(scale),
        b1: f(p.beta1),
        b2: f(p.beta2),
        c1: f(1.0 - p.beta1),
        c2: f(1.0 - p.beta2),
        inv_bc1: f(1.0 / (1.0 - p.beta1.powi(t as i32))),
        inv_bc2: f(1.0 / (1.0 - p.beta2.powi(t as i32))),
        eps: f(p.eps),
        lr: f(p.lr),
        decay: f(1.0 - p.lr * p.weight_decay),
    }
}

/// `t`, contiguous: a transposed matrix (a Linear weight's gradient) by a tiled transpose.
fn contiguous_gradient(t: &Tensor) -> candle_core::Result<Tensor> {
    match *t.dims() {
        _ if t.is_contiguous() => Ok(t.clone()),
        [r, c] if t.stride() == [1, r] => {
            let source = t.t()?; // (c, r), contiguous
            let out = with_slices(&[(source, 1.0)], |s| Ok(transposed(s[0].0, r, c)))?;
            Tensor::from_vec(out, (r, c), t.device())
        }
        _ => t.contiguous(),
    }
}

/// Runs `f` on the stores' gradients of one variable as f32 slices with their weights.
fn with_slices<R>(
    grads: &[(Tensor, f32)],
    f: impl FnOnce(&[(&[f32], f32)]) -> candle_core::Result<R>,
) -> candle_core::Result<R> {
    let guards: Vec<_> = grads.iter().map(|(t, _)| t.storage_and_layout()).collect();
    let slices = guards
        .iter()
        .zip(grads)
        .map(|((storage, layout), (_, w))| Ok((f32_slice(storage, layout)?, *w)))
        .collect::<candle_core::Result<Vec<_>>>()?;
    f(&slices)
}

fn f32_slice<'a>(storage: &'a Storage, layout: &Layout) -> candle_core::Result<&'a [f32]> {
    match (storage, layout.contiguous_offsets()) {
        (Storage::Cpu(CpuStorage::F32(v)), Some((start, end))) => Ok(&v[start..end]),
        _ => candle_core::bail!("AdamW needs contiguous f32 gradients on the CPU"),
    }
}

/// `f` on `pool`'s threads, or on this thread.
fn on_pool<R: Send>(pool: Option<&rayon::ThreadPool>, f: impl FnOnce() -> R + Send) -> R {
    match pool {
        Some(p) => p.install(f),
        None => f(),
    }
}

/// The update of one variable's values in place, with its moments.
struct Update<'a> {
    grad: Merged<'a>,
    moments: RefCell<(&'a mut Vec<f32>, &'a mut Vec<f32>)>,
    k: Constants,
}

impl InplaceOp1 for Update<'_> {
    fn name(&self) -> &'static str {
        "adamw-update"
    }

    fn cpu_fwd(&self, storage: &mut CpuStorage, layout: &Layout) -> candle_core::Result<()> {
        let (CpuStorage::F32(values), Some((start, end))) = (storage, layout.contiguous_offsets())
        else {
            candle_core::bail!("AdamW needs contiguous f32 variables on the CPU");
        };
        let w = &mut values[start..end];
        let mut moments = self.moments.borrow_mut();
        let (m, v) = &mut *moments;
        if self.grad.len() != w.len() || m.len() != w.len() || v.len() != w.len() {
            candle_core::bail!("AdamW: gradient and variable sizes differ");
        }
        self.grad.update(w, m, v, self.k);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    const PARAMS: AdamWParams = AdamWParams {
        lr: 0.01,
        beta1: 0.9,
        beta2: 0.999,
        eps: 1e-8,
        weight_decay: 0.1,
    };

    /// Two steps on `w` with the loss `Σ g·w` (constant gradient `g`) against AdamW's closed form.
    #[test]
    fn steps_follow_the_closed_form_and_save_and_load_the_moments() -> anyhow::Result<()> {
        let w0 = [0.5f32, -1.0, 2.0];
        let g = [0.3f32, -0.2, 4.0];
        let var = Var::from_slice(&w0, 3, &Device::Cpu)?;
        let params = PARAMS;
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

    /// A Linear weight's gradient arrives transposed; the tiled copy gives candle's values.
    #[test]
    fn transposed_gradients_are_made_contiguous_as_candle_would() -> anyhow::Result<()> {
        let w = Var::from_slice(&[0.5f32, -1.0, 2.0, 0.25, 3.0, -0.5], (2, 3), &Device::Cpu)?;
        let x = Tensor::new(&[[1f32, 2., 3.], [0., -1., 4.]], &Device::Cpu)?;
        let grads = x
            .matmul(&w.as_tensor().t()?)?
            .sqr()?
            .sum_all()?
            .backward()?;
        let g = grads.get(w.as_tensor()).expect("w has a gradient");
        assert!(
            !g.is_contiguous(),
            "the case under test: a transposed gradient"
        );
        let got = contiguous_gradient(g)?;
        assert!(got.is_contiguous());
        assert_eq!(got.to_vec2::<f32>()?, g.contiguous()?.to_vec2::<f32>()?);
        Ok(())
    }

    /// loss = mean over rows of (x·w)²: a step on two shards' stores, weighted by their rows,
    /// on a two-thread pool, is the full batch's step (up to float summation order).
    #[test]
    fn a_step_on_shards_is_the_full_batch_step() -> anyhow::Result<()> {
        let x = Tensor::new(
            &[
                [1f32, 2., 3.],
                [0., 1., -1.],
                [2., 2., 0.],
                [-1., 0., 1.],
                [3., 1., 1.],
            ],
            &Device::Cpu,
        )?;
        let params = PARAMS;
        let w0 = [0.5f32, -1.0, 2.0];
        let (full_w, shard_w) = (
            Var::from_slice(&w0, 3, &Device::Cpu)?,
            Var::from_slice(&w0, 3, &Device::Cpu)?,
        );
        let mut full = AdamW::new(vec![("w".into(), full_w.clone())], params)?;
        let mut sharded = AdamW::new(vec![("w".into(), shard_w.clone())], params)?;
        let loss = |w: &Var, x: &Tensor| x.broadcast_mul(w.as_tensor())?.sum(1)?.sqr()?.mean_all();
        let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build()?;
        for _ in 0..3 {
            let norm = full.step(&loss(&full_w, &x)?.backward()?, 5.0)?;
            let stores = [
                loss(&shard_w, &x.narrow(0, 0, 2)?)?.backward()?,
                loss(&shard_w, &x.narrow(0, 2, 3)?)?.backward()?,
            ];
            let shard_norm = sharded.step_shards(&stores, &[0.4, 0.6], 5.0, Some(&pool))?;
            assert!(
                (norm - shard_norm).abs() < 1e-4 * norm,
                "{norm} vs {shard_norm}"
            );
        }
        let (a, b) = (
            full_w.as_tensor().to_vec1::<f32>()?,
            shard_w.as_tensor().to_vec1::<f32>()?,
        );
        for (p, q) in a.iter().zip(&b) {
            assert!((p - q).abs() < 1e-5, "{a:?} vs {b:?}");
        }
        Ok(())
    }
}
