//! The LOReL image encoder (Nair et al. 2021), as SkillDiffuser uses it on LOReL.
//!
//! `(B, H, W, 3)` u8 → /255 → 8 × [Conv2d k4 p1, ReLU] with strides 2,1,2,1,2,1,2,1 and channels
//! 32,32,64,64,128,128,256,256 → flatten → MLP 512×4 (ReLU) → `latent_dim`. At 64×64 the spatial
//! size goes 64→32→31→15→14→7→6→3→2, so the flatten is 1024.
//!
//! Here it is the `lorel_cnn` image encoder: trained by us before the planner (on the
//! demonstrations: the simulator state, which exists only at training time, and the action
//! between consecutive frames; `train/encoder_pretrain.rs`), then frozen. With no pretraining it
//! stays at its random initialisation: a random-feature baseline (docs/images.md).
//!
//! The convolutions are channels-last im2col + matmul built from ops that all have a backward
//! (candle's own conv weight gradient is wrong for batches > 1; docs/method.md).

use candle_core::{DType, Module, Result, Tensor};
use candle_nn::{Linear, VarBuilder};

const CHANNELS: [usize; 8] = [32, 32, 64, 64, 128, 128, 256, 256];
const STRIDES: [usize; 8] = [2, 1, 2, 1, 2, 1, 2, 1];
const K: usize = 4;

/// A 4×4 convolution, padding 1, over `(B, H, W, C)`.
#[derive(Debug, Clone)]
struct Conv2d {
    /// `(k·k·C_in, C_out)`, rows in (ky, kx, c) order.
    weight: Tensor,
    bias: Tensor,
    stride: usize,
}

impl Conv2d {
    fn new(c_in: usize, c_out: usize, stride: usize, vb: VarBuilder) -> Result<Self> {
        let fan_in = (K * K * c_in) as f64;
        let weight = vb.get_with_hints(
            (K * K * c_in, c_out),
            "weight",
            candle_nn::Init::Randn {
                mean: 0.0,
                stdev: (2.0 / fan_in).sqrt(),
            },
        )?;
        let bias = vb.get_with_hints(c_out, "bias", candle_nn::Init::Const(0.0))?;
        Ok(Self {
            weight,
            bias,
            stride,
        })
    }
}

impl Module for Conv2d {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let (b, h, w, c) = xs.dims4()?;
        let s = self.stride;
        let (ho, wo) = ((h + 2 - K) / s + 1, (w + 2 - K) / s + 1);
        // Pad by 1 (plus one more row/column when needed so a stride-2 map reshapes evenly).
        let (hp, wp) = ((h + 2).next_multiple_of(s), (w + 2).next_multiple_of(s));
        let x = xs
            .pad_with_zeros(1, 1, hp - h - 1)?
            .pad_with_zeros(2, 1, wp - w - 1)?;
        // Row ky + s·oy = s·(ky / s + oy) + ky % s: split each spatial axis into (·, s).
        let x = x.reshape((b, hp / s, s, wp / s, s, c))?;
        let mut taps = Vec::with_capacity(K * K);
        for ky in 0..K {
            for kx in 0..K {
                taps.push(
                    x.narrow(1, ky / s, ho)?
                        .narrow(2, ky % s, 1)?
                        .narrow(3, kx / s, wo)?
                        .narrow(4, kx % s, 1)?
                        .reshape((b, ho, wo, c))?,
                );
            }
        }
        let cols = Tensor::cat(&taps, 3)?.reshape((b * ho * wo, K * K * c))?;
        cols.matmul(&self.weight)?
            .broadcast_add(&self.bias)?
            .reshape((b, ho, wo, ()))
    }
}

/// The CNN.
#[derive(Debug, Clone)]
pub struct LorelCnn {
    convs: Vec<Conv2d>,
    mlp: Vec<Linear>,
}

impl LorelCnn {
    /// Builds the CNN for `height × width` images and `latent_dim` outputs.
    pub fn new(height: usize, width: usize, latent_dim: usize, vb: VarBuilder) -> Result<Self> {
        let (mut h, mut w, mut c_in) = (height, width, 3);
        let mut convs = Vec::new();
        for (i, (&c, &s)) in CHANNELS.iter().zip(&STRIDES).enumerate() {
            if h + 2 < K || w + 2 < K {
                candle_core::bail!("image encoder: {height}x{width} images are too small");
            }
            convs.push(Conv2d::new(c_in, c, s, vb.pp(format!("convs.{i}")))?);
            (h, w, c_in) = ((h + 2 - K) / s + 1, (w + 2 - K) / s + 1, c);
        }
        let dims = [c_in * h * w, 512, 512, 512, 512, latent_dim];
        let mlp = dims
            .windows(2)
            .enumerate()
            .map(|(i, d)| candle_nn::linear(d[0], d[1], vb.pp(format!("mlp.{i}"))))
            .collect::<Result<_>>()?;
        Ok(Self { convs, mlp })
    }

    /// `(B, H, W, 3)` u8 → `(B, latent_dim)`.
    pub fn forward_u8(&self, images: &Tensor) -> Result<Tensor> {
        self.forward(&(images.to_dtype(DType::F32)? / 255.0)?)
    }
}

impl Module for LorelCnn {
    /// `(B, H, W, 3)` in [0, 1] → `(B, latent_dim)`.
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let mut h = xs.clone();
        for conv in &self.convs {
            h = conv.forward(&h)?.relu()?;
        }
        let mut h = h.flatten_from(1)?;
        for (i, l) in self.mlp.iter().enumerate() {
            h = l.forward(&h)?;
            if i + 1 < self.mlp.len() {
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
    use candle_core::{Device, Var};

    #[test]
    fn encodes_64x64_to_the_latent() -> Result<()> {
        let store = ParamStore::new(0);
        let cnn = LorelCnn::new(64, 64, 128, store.var_builder())?;
        let img = Tensor::zeros((2, 64, 64, 3), DType::U8, &Device::Cpu)?;
        assert_eq!(cnn.forward_u8(&img)?.dims(), &[2, 128]);
        Ok(())
    }

    /// The im2col convolution against a direct loop, and its weight gradient (batch 3) against
    /// central finite differences.
    #[test]
    fn conv_matches_a_direct_loop_and_finite_differences() -> Result<()> {
        let dev = Device::Cpu;
        let store = ParamStore::new(1);
        let conv = Conv2d::new(2, 3, 2, store.var_builder())?;
        let (b, h, w, c) = (3usize, 7usize, 6usize, 2usize);
        let mut rng = crate::policy::rng::Rng::new(2);
        let xv: Vec<f32> = (0..b * h * w * c).map(|_| rng.normal() as f32).collect();
        let x = Tensor::from_vec(xv.clone(), (b, h, w, c), &dev)?;
        let wv = conv.weight.flatten_all()?.to_vec1::<f32>()?;
        let y = conv.forward(&x)?;
        let (_, ho, wo, co) = y.dims4()?;
        let yv = y.flatten_all()?.to_vec1::<f32>()?;
        for (bi, oy, ox, o) in [(0, 0, 0, 0), (2, ho - 1, wo - 1, 2), (1, 1, 2, 1)] {
            let mut want = 0f32;
            for ky in 0..K {
                for kx in 0..K {
                    let (iy, ix) = ((oy * 2 + ky) as isize - 1, (ox * 2 + kx) as isize - 1);
                    if iy < 0 || ix < 0 || iy as usize >= h || ix as usize >= w {
                        continue;
                    }
                    for ci in 0..c {
                        let xi = ((bi * h + iy as usize) * w + ix as usize) * c + ci;
                        want += xv[xi] * wv[((ky * K + kx) * c + ci) * co + o];
                    }
                }
            }
            let got = yv[((bi * ho + oy) * wo + ox) * co + o];
            assert!(
                (got - want).abs() < 1e-4,
                "({bi},{oy},{ox},{o}): {got} vs {want}"
            );
        }
        // Gradient of sum(y²) w.r.t. one weight entry.
        let wvar = Var::from_tensor(&conv.weight)?;
        let with = |wt: &Tensor| -> Result<Tensor> {
            let cv = Conv2d {
                weight: wt.clone(),
                ..conv.clone()
            };
            cv.forward(&x)?.sqr()?.sum_all()
        };
        let g = with(wvar.as_tensor())?.backward()?;
        let g = g
            .get(wvar.as_tensor())
            .unwrap()
            .flatten_all()?
            .to_vec1::<f32>()?;
        for idx in [0usize, 7, 20] {
            let eps = 1e-2f32;
            let bump = |d: f32| -> Result<f32> {
                let mut v = wv.clone();
                v[idx] += d;
                with(&Tensor::from_vec(v, conv.weight.dims(), &dev)?)?.to_scalar::<f32>()
            };
            let fd = (bump(eps)? - bump(-eps)?) / (2.0 * eps);
            assert!(
                (fd - g[idx]).abs() < 1e-2 * fd.abs().max(1.0),
                "w[{idx}]: {} vs {fd}",
                g[idx]
            );
        }
        Ok(())
    }
}
