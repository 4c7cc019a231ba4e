//! The LOReL image encoder (Nair et al. 2021), as SkillDiffuser uses it on LOReL.
//!
//! `(B, H, W, 3)` u8 → /255 → `(B, 3, H, W)` → 8 × [Conv2d k4 p1, ReLU] with strides
//! 2,1,2,1,2,1,2,1 and channels 32,32,64,64,128,128,256,256 → flatten → MLP 512×4 (ReLU) → 128.
//! At 64×64 the spatial size goes 64→32→31→15→14→7→6→3→2, so the flatten is 1024.
//!
//! Here it is the `lorel_cnn` image encoder: randomly initialised from the seed and frozen, a
//! random-feature baseline for the pretrained EfficientNet (docs/images.md).

use candle_core::{DType, Module, Result, Tensor};
use candle_nn::{Conv2d, Conv2dConfig, Linear, VarBuilder};

const CHANNELS: [usize; 8] = [32, 32, 64, 64, 128, 128, 256, 256];
const STRIDES: [usize; 8] = [2, 1, 2, 1, 2, 1, 2, 1];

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
            let conv_cfg = Conv2dConfig {
                padding: 1,
                stride: s,
                ..Default::default()
            };
            convs.push(candle_nn::conv2d(
                c_in,
                c,
                4,
                conv_cfg,
                vb.pp(format!("convs.{i}")),
            )?);
            if h + 2 < 4 || w + 2 < 4 {
                candle_core::bail!("image encoder: {}x{} images are too small", height, width);
            }
            (h, w, c_in) = ((h + 2 - 4) / s + 1, (w + 2 - 4) / s + 1, c);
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
        let x = (images.to_dtype(DType::F32)? / 255.0)?
            .permute((0, 3, 1, 2))?
            .contiguous()?;
        self.forward(&x)
    }
}

impl Module for LorelCnn {
    /// `(B, 3, H, W)` in [0, 1] → `(B, latent_dim)`.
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

    #[test]
    fn encodes_64x64_to_128() -> Result<()> {
        let store = ParamStore::new(0);
        let cnn = LorelCnn::new(64, 64, 128, store.var_builder())?;
        let img = Tensor::zeros((2, 64, 64, 3), DType::U8, &candle_core::Device::Cpu)?;
        assert_eq!(cnn.forward_u8(&img)?.dims(), &[2, 128]);
        Ok(())
    }
}
