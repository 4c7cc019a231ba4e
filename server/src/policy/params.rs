//! The parameter store: every tensor of a model, by name, with seeded initialisation.
//!
//! It plays the role of candle's `VarMap` (one `new(vb, cfg)` either initialises for training or
//! loads for serving) with two differences that the method needs: initialisation draws from our
//! seeded [`Rng`] (candle's CPU generator cannot be seeded), and loading checks every name and
//! shape against the model the config builds, so a mismatched checkpoint fails with a list of
//! what is wrong instead of the first missing tensor.

use super::rng::Rng;
use anyhow::{Context, bail};
use candle_core::{DType, Device, Result, Shape, Tensor, Var};
use candle_nn::{Init, VarBuilder, var_builder::SimpleBackend};
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::{Arc, Mutex};

/// Named variables of a model, shared by every `VarBuilder` made from it.
#[derive(Clone)]
pub struct ParamStore {
    vars: Arc<Mutex<BTreeMap<String, Var>>>,
    rng: Arc<Mutex<Rng>>,
}

impl ParamStore {
    /// An empty store whose missing variables are initialised from `seed`.
    pub fn new(seed: u64) -> Self {
        Self {
            vars: Arc::default(),
            rng: Arc::new(Mutex::new(Rng::new(seed))),
        }
    }

    /// A `VarBuilder` that creates missing variables in this store (f32, CPU).
    pub fn var_builder(&self) -> VarBuilder<'static> {
        VarBuilder::from_backend(Box::new(self.clone()), DType::F32, Device::Cpu)
    }

    /// All variables whose name starts with one of `prefixes`, sorted by name.
    pub fn vars_with_prefix(&self, prefixes: &[&str]) -> Vec<(String, Var)> {
        let vars = self
            .vars
            .lock()
            .expect("param store poisoned: this is a bug");
        vars.iter()
            .filter(|(k, _)| prefixes.iter().any(|p| k.starts_with(p)))
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect()
    }

    /// The variable called `name`, if it exists.
    pub fn get(&self, name: &str) -> Option<Var> {
        self.vars
            .lock()
            .expect("param store poisoned: this is a bug")
            .get(name)
            .cloned()
    }

    /// Inserts (or replaces) a variable holding a copy of `tensor`.
    pub fn insert(&self, name: &str, tensor: &Tensor) -> Result<Var> {
        // `detach` makes it a non-variable, so `from_tensor` copies instead of sharing storage.
        let var = Var::from_tensor(&tensor.detach())?;
        self.vars
            .lock()
            .expect("param store poisoned: this is a bug")
            .insert(name.into(), var.clone());
        Ok(var)
    }

    /// Number of scalar parameters under `prefixes`.
    pub fn count(&self, prefixes: &[&str]) -> usize {
        self.vars_with_prefix(prefixes)
            .iter()
            .map(|(_, v)| v.elem_count())
            .sum()
    }

    /// Writes every variable to one safetensors file (atomically: temp file, then rename).
    pub fn save(&self, path: &Path) -> anyhow::Result<()> {
        let vars = self
            .vars
            .lock()
            .expect("param store poisoned: this is a bug");
        let tensors: Vec<(&String, &Tensor)> =
            vars.iter().map(|(k, v)| (k, v.as_tensor())).collect();
        let tmp = path.with_extension("safetensors.tmp");
        safetensors::tensor::serialize_to_file(tensors, None, &tmp)
            .with_context(|| format!("writing {}", tmp.display()))?;
        std::fs::rename(&tmp, path).with_context(|| format!("renaming into {}", path.display()))?;
        Ok(())
    }

    /// Sets every variable in the store from `path`, after checking that the file holds every
    /// one of them with the same shape. Tensors in the file that the model does not use are
    /// ignored only if their name starts with one of `optional_prefixes`.
    pub fn load(&self, path: &Path, optional_prefixes: &[&str]) -> anyhow::Result<()> {
        let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
        self.load_bytes(&bytes, path, optional_prefixes)
    }

    /// Inserts every tensor of a safetensors file (the bytes of `path`) whose name is not under
    /// one of `skip_prefixes`, so a model built on the store afterwards starts from them (and
    /// modules that derive values at construction, such as folded BatchNorms, see them).
    pub fn preload_bytes(
        &self,
        bytes: &[u8],
        path: &Path,
        skip_prefixes: &[&str],
    ) -> anyhow::Result<()> {
        let file = deserialize(bytes, path)?;
        for (name, view) in file.tensors() {
            if !skip_prefixes.iter().any(|p| name.starts_with(p)) {
                let t = safetensor_to_tensor(&view).with_context(|| format!("tensor `{name}`"))?;
                self.insert(&name, &t)?;
            }
        }
        Ok(())
    }

    /// [`Self::load`] from the bytes of `path`, already read.
    pub fn load_bytes(
        &self,
        bytes: &[u8],
        path: &Path,
        optional_prefixes: &[&str],
    ) -> anyhow::Result<()> {
        let file = deserialize(bytes, path)?;
        let vars = self
            .vars
            .lock()
            .expect("param store poisoned: this is a bug");
        let mut problems = Vec::new();
        for (name, var) in vars.iter() {
            match file.tensor(name) {
                Err(_) => problems.push(format!("missing tensor `{name}` {:?}", var.dims())),
                Ok(view) if view.shape() != var.dims() => problems.push(format!(
                    "tensor `{name}` has shape {:?}, the config needs {:?}",
                    view.shape(),
                    var.dims()
                )),
                Ok(_) => {}
            }
        }
        for name in file.names() {
            if !vars.contains_key(name) && !optional_prefixes.iter().any(|p| name.starts_with(p)) {
                problems.push(format!(
                    "unexpected tensor `{name}` (config and weights disagree)"
                ));
            }
        }
        if !problems.is_empty() {
            problems.sort();
            bail!(
                "{} does not match its config:\n  {}",
                path.display(),
                problems.join("\n  ")
            );
        }
        for (name, var) in vars.iter() {
            let view = file.tensor(name).expect("checked above: this is a bug");
            let t = safetensor_to_tensor(&view).with_context(|| format!("tensor `{name}`"))?;
            var.set(&t).with_context(|| format!("setting `{name}`"))?;
        }
        Ok(())
    }
}

fn deserialize<'a>(bytes: &'a [u8], path: &Path) -> anyhow::Result<safetensors::SafeTensors<'a>> {
    safetensors::SafeTensors::deserialize(bytes).map_err(|e| {
        anyhow::anyhow!(
            "{} is truncated or not a safetensors file: {e}",
            path.display()
        )
    })
}

/// Converts one safetensors view (f32 only: our checkpoints are f32) into a CPU tensor.
pub fn safetensor_to_tensor(view: &safetensors::tensor::TensorView<'_>) -> anyhow::Result<Tensor> {
    if view.dtype() != safetensors::Dtype::F32 {
        bail!("dtype {:?}, expected F32", view.dtype());
    }
    let data: Vec<f32> = view
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    Ok(Tensor::from_vec(data, view.shape(), &Device::Cpu)?)
}

impl ParamStore {
    fn init(&self, shape: &Shape, h: Init) -> Result<Tensor> {
        let n = shape.elem_count();
        let mut rng = self
            .rng
            .lock()
            .expect("param store poisoned: this is a bug");
        let data: Vec<f32> = match h {
            Init::Const(v) => vec![v as f32; n],
            Init::Randn { mean, stdev } => (0..n)
                .map(|_| (mean + stdev * rng.normal()) as f32)
                .collect(),
            Init::Uniform { lo, up } => (0..n)
                .map(|_| (lo + (up - lo) * rng.uniform()) as f32)
                .collect(),
            Init::Kaiming {
                dist,
                fan,
                non_linearity,
            } => {
                let std = non_linearity.gain() / (fan.for_shape(shape) as f64).sqrt();
                match dist {
                    candle_nn::init::NormalOrUniform::Normal => {
                        (0..n).map(|_| (std * rng.normal()) as f32).collect()
                    }
                    candle_nn::init::NormalOrUniform::Uniform => {
                        let b = 3f64.sqrt() * std;
                        (0..n)
                            .map(|_| (b * (2.0 * rng.uniform() - 1.0)) as f32)
                            .collect()
                    }
                }
            }
        };
        Tensor::from_vec(data, shape, &Device::Cpu)
    }
}

impl SimpleBackend for ParamStore {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        if let Some(var) = self.get(name) {
            if var.shape() != &s {
                candle_core::bail!(
                    "shape mismatch for {name}: {:?} vs {:?}",
                    var.dims(),
                    s.dims()
                );
            }
            return var.as_tensor().to_dtype(dtype)?.to_device(dev);
        }
        let t = self.init(&s, h)?;
        Ok(self.insert(name, &t)?.as_tensor().clone())
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> Result<Tensor> {
        match self.get(name) {
            Some(v) => Ok(v.as_tensor().clone()),
            None => candle_core::bail!("no tensor named {name}"),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.get(name).is_some()
    }
}
