//! Channels-last 1-D layers of the temporal U-Net: `(B, L, C)` convolution as im2col + one
//! matmul, GroupNorm, and the Conv → GroupNorm → Mish block.

use super::layers::mish;
use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

/// A 1-D convolution over `(B, L, C)` sequences, as im2col + one matmul.
///
/// Written out because candle 0.11.1's conv1d weight gradient is wrong for batches larger than
/// one (measured against finite differences; see docs/method.md), and because keeping the
/// channels last avoids transposes between layers. The weight is stored as `(k, C_in, C_out)`,
/// which reshapes for free into the matmul's `(k·C_in, C_out)`.
#[derive(Debug, Clone)]
pub struct Conv {
    weight: Tensor,
    bias: Tensor,
    k: usize,
    pad: (usize, usize),
}

impl Conv {
    /// `c_in → c_out` channels, kernel `k`, zero padding `(left, right)` along L.
    pub fn new(
        c_in: usize,
        c_out: usize,
        k: usize,
        pad: (usize, usize),
        vb: VarBuilder,
    ) -> Result<Self> {
        let fan_in = (c_in * k) as f64;
        let weight = vb.get_with_hints(
            (k, c_in, c_out),
            "weight",
            candle_nn::Init::Randn {
                mean: 0.0,
                stdev: (2.0 / fan_in).sqrt(),
            },
        )?;
        let bound = 1.0 / fan_in.sqrt();
        let bias = vb.get_with_hints(
            c_out,
            "bias",
            candle_nn::Init::Uniform {
                lo: -bound,
                up: bound,
            },
        )?;
        Ok(Self {
            weight,
            bias,
            k,
            pad,
        })
    }
}

impl Module for Conv {
    /// `(B, L, C_in)` → `(B, L + pad − k + 1, C_out)`.
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let (b, _, c_in) = xs.dims3()?;
        let xs = if self.pad != (0, 0) {
            xs.pad_with_zeros(1, self.pad.0, self.pad.1)?
        } else {
            xs.clone()
        };
        let l_out = xs.dim(1)? + 1 - self.k;
        let patches = if self.k == 1 {
            xs
        } else {
            let views = (0..self.k)
                .map(|j| xs.narrow(1, j, l_out))
                .collect::<Result<Vec<_>>>()?;
            Tensor::cat(&views, 2)? // (B, L_out, k·C_in), tap-major like the weight
        };
        let c_out = self.bias.dim(0)?;
        let w = self.weight.reshape((self.k * c_in, c_out))?;
        patches
            .reshape((b * l_out, self.k * c_in))?
            .matmul(&w)?
            .broadcast_add(&self.bias)?
            .reshape((b, l_out, c_out))
    }
}

/// GroupNorm over `(B, L, C)`: statistics per sample and group of C/G channels, over all L.
#[derive(Debug, Clone)]
pub struct GroupNorm {
    weight: Tensor,
    bias: Tensor,
    groups: usize,
}

impl GroupNorm {
    pub fn new(groups: usize, c: usize, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints(c, "weight", candle_nn::Init::Const(1.0))?;
        let bias = vb.get_with_hints(c, "bias", candle_nn::Init::Const(0.0))?;
        Ok(Self {
            weight,
            bias,
            groups,
        })
    }
}

impl Module for GroupNorm {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let (b, l, c) = xs.dims3()?;
        let g = self.groups;
        let n = (l * (c / g)) as f64;
        let x = xs.reshape((b, l, g, c / g))?;
        let mean = (x.sum_keepdim(3)?.sum_keepdim(1)? / n)?;
        let xc = x.broadcast_sub(&mean)?;
        let var = (xc.sqr()?.sum_keepdim(3)?.sum_keepdim(1)? / n)?;
        let xn = xc
            .broadcast_div(&(var + 1e-5)?.sqrt()?)?
            .reshape((b, l, c))?;
        xn.broadcast_mul(&self.weight)?.broadcast_add(&self.bias)
    }
}

/// Conv → GroupNorm → Mish.
#[derive(Debug, Clone)]
pub struct ConvBlock {
    conv: Conv,
    norm: GroupNorm,
}

impl ConvBlock {
    /// `c_in → c_out` with an odd `kernel` ("same" padding) and `groups` norm groups.
    pub fn new(
        c_in: usize,
        c_out: usize,
        kernel: usize,
        groups: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        let p = kernel / 2;
        Ok(Self {
            conv: Conv::new(c_in, c_out, kernel, (p, p), vb.pp("conv"))?,
            norm: GroupNorm::new(groups, c_out, vb.pp("norm"))?,
        })
    }
}

impl Module for ConvBlock {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        mish(&self.norm.forward(&self.conv.forward(xs)?)?)
    }
}
