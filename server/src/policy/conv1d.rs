//! Channels-last 1-D layers of the temporal U-Net: `(B, L, C)` convolution as im2col + one
//! matmul, GroupNorm, and the Conv → GroupNorm → Mish block.
//!
//! Each layer has a [`frozen`](Conv::frozen) twin for planning: the same function over packed
//! weights and fused forward-only ops ([`super::inference_ops`]), with no gradient.

use super::inference_ops::{GroupNormMish, PackedConv};
use super::packed::{PackedMatrix, WeightPrecision};
use super::train_ops::{AddOverRowsOp, GroupNormMishOp, Im2colOp};
use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;
use std::ops::Range;
use std::sync::Arc;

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
    /// Set on a frozen copy: the weight and bias packed for [`PackedConv`].
    packed: Option<Arc<PackedMatrix>>,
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
            packed: None,
        })
    }

    /// A forward-only copy over packed weights (snapshot of the current values).
    pub fn frozen(&self, precision: WeightPrecision) -> Result<Self> {
        let (k, c_in, c_out) = self.weight.dims3()?;
        let w = self.weight.flatten_all()?.to_vec1::<f32>()?; // (k·C_in, C_out) row-major
        let b = self.bias.to_vec1::<f32>()?;
        Ok(Self {
            packed: Some(Arc::new(PackedMatrix::new(
                &w,
                &b,
                k * c_in,
                c_out,
                precision,
            ))),
            ..self.clone()
        })
    }

    /// A frozen `k = 1` convolution computing `linear` on `(B, L, C_in)`: how planning runs the
    /// U-Net's embedding projections over packed weights too.
    pub fn frozen_linear(linear: &candle_nn::Linear, precision: WeightPrecision) -> Result<Self> {
        let w = linear.weight().t()?.contiguous()?; // (C_in, C_out)
        let (c_in, c_out) = w.dims2()?;
        let bias = match linear.bias() {
            Some(b) => b.clone(),
            None => Tensor::zeros(c_out, w.dtype(), w.device())?,
        };
        Self {
            weight: w.reshape((1, c_in, c_out))?,
            bias,
            k: 1,
            pad: (0, 0),
            packed: None,
        }
        .frozen(precision)
    }

    /// Bytes of weights a frozen forward streams (0 before freezing).
    pub fn packed_bytes(&self) -> usize {
        self.packed.as_ref().map_or(0, |p| p.bytes())
    }

    /// The convolution at stride 2: outputs at even positions only.
    pub fn forward_stride2(&self, xs: &Tensor) -> Result<Tensor> {
        if let Some(packed) = &self.packed {
            return self.packed_forward(packed, xs, 2);
        }
        self.training_forward(xs, 2)
    }

    fn packed_forward(
        &self,
        packed: &Arc<PackedMatrix>,
        xs: &Tensor,
        stride: usize,
    ) -> Result<Tensor> {
        let live = self.live_taps(xs.dim(1)?, stride)?;
        xs.contiguous()?.apply_op1_no_bwd(&PackedConv {
            packed: packed.clone(),
            kernel: self.k,
            stride,
            pad: self.pad,
            live,
        })
    }

    /// The differentiable convolution at `stride`: im2col over the live taps, one matmul, the
    /// bias added over rows. At stride 2 only the kept outputs are computed (the down-sampling
    /// layers once ran at stride 1 and dropped every other row, whose backward was a copy of the
    /// whole gradient through a concatenation).
    fn training_forward(&self, xs: &Tensor, stride: usize) -> Result<Tensor> {
        let (b, l, c_in) = xs.dims3()?;
        let live = self.live_taps(l, stride)?;
        let k = live.len();
        // The same convolution over the live taps: padding shrinks by the taps left out.
        let pad = (self.pad.0 - live.start, self.pad.1 - (self.k - live.end));
        let patches = if k == 1 && pad == (0, 0) && stride == 1 {
            xs.contiguous()?
        } else {
            // (B, L_out, k·C_in), tap-major
            xs.contiguous()?.apply_op1(Im2colOp { k, pad, stride })?
        };
        let l_out = patches.dim(1)?;
        let c_out = self.bias.dim(0)?;
        let w = self
            .weight
            .narrow(0, live.start, k)?
            .reshape((k * c_in, c_out))?;
        patches
            .reshape((b * l_out, k * c_in))?
            .matmul(&w)?
            .unsqueeze(0)? // (1, B·L_out, C_out)
            .apply_op2(&self.bias.unsqueeze(0)?, AddOverRowsOp)? // bias gradient: one column sum
            .reshape((b, l_out, c_out))
    }
}

impl Conv {
    /// The taps that meet an input of length `l` at `stride`: the others only ever multiply
    /// padding. At the U-Net's deepest length (2 positions, k = 5, padding 2) only the middle
    /// three do, and those layers hold most of the weights, so training skips 40% of their
    /// multiply-adds and planning 40% of the weights it streams there.
    fn live_taps(&self, l: usize, stride: usize) -> Result<Range<usize>> {
        let l_out = self.out_len(l, stride)?;
        // tap j meets input t·stride + j − pad.0 ∈ [0, l) for some output t
        let meets = |j: usize| {
            (0..l_out).any(|t| {
                (t * stride + j)
                    .checked_sub(self.pad.0)
                    .is_some_and(|i| i < l)
            })
        };
        let first = (0..self.k).find(|&j| meets(j)).unwrap_or(0);
        let last = (0..self.k).rev().find(|&j| meets(j)).unwrap_or(self.k - 1);
        Ok(first..last + 1)
    }

    /// Output positions over an input of length `l` at `stride`.
    fn out_len(&self, l: usize, stride: usize) -> Result<usize> {
        let padded = l + self.pad.0 + self.pad.1;
        if l == 0 || padded < self.k {
            candle_core::bail!("conv: kernel {} over {padded} padded positions", self.k)
        }
        Ok((padded - self.k) / stride + 1)
    }

    /// Multiply-adds of a forward over an input of length `l` at `stride` (the live taps only),
    /// and bytes of packed weights a frozen forward streams for it (0 before freezing).
    pub fn cost(&self, l: usize, stride: usize) -> Result<(usize, usize)> {
        let live = self.live_taps(l, stride)?.len();
        let l_out = self.out_len(l, stride)?;
        let share = |total: usize| total / self.k * live;
        Ok((
            share(self.weight.elem_count()) * l_out,
            share(self.packed_bytes()),
        ))
    }
}

impl Module for Conv {
    /// `(B, L, C_in)` → `(B, L + pad − k + 1, C_out)`.
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        if let Some(packed) = &self.packed {
            return self.packed_forward(packed, xs, 1);
        }
        self.training_forward(xs, 1)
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
    /// Set on a frozen copy: the norm and activation as one op.
    fused: Option<Arc<GroupNormMish>>,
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
            fused: None,
        })
    }

    /// A forward-only copy: packed conv, fused GroupNorm → Mish.
    pub fn frozen(&self, precision: WeightPrecision) -> Result<Self> {
        Ok(Self {
            conv: self.conv.frozen(precision)?,
            norm: self.norm.clone(),
            fused: Some(Arc::new(GroupNormMish {
                weight: self.norm.weight.to_vec1()?,
                bias: self.norm.bias.to_vec1()?,
                groups: self.norm.groups,
            })),
        })
    }

    /// The block's convolution.
    pub fn conv(&self) -> &Conv {
        &self.conv
    }
}

impl Module for ConvBlock {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let h = self.conv.forward(xs)?;
        match &self.fused {
            Some(op) => h.apply_op1_no_bwd(op.as_ref()),
            None => h.apply_op3(
                &self.norm.weight,
                &self.norm.bias,
                GroupNormMishOp {
                    groups: self.norm.groups,
                },
            ),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::params::ParamStore;
    use candle_core::Device;

    /// Every tap, by loops in f64: `y[b, t, o] = bias[o] + Σ_j Σ_c x[b, t·stride + j − pad.0, c] · w[j, c, o]`.
    fn every_tap(conv: &Conv, x: &Tensor, stride: usize) -> Result<Tensor> {
        let (b, l, c_in) = x.dims3()?;
        let (k, _, c_out) = conv.weight.dims3()?;
        let x_all = x.flatten_all()?.to_vec1::<f32>()?;
        let w = conv.weight.flatten_all()?.to_vec1::<f32>()?;
        let bias = conv.bias.to_vec1::<f32>()?;
        let l_out = conv.out_len(l, stride)?;
        let mut y = Vec::with_capacity(b * l_out * c_out);
        for (bi, t) in (0..b).flat_map(|bi| (0..l_out).map(move |t| (bi, t))) {
            for (o, &bias) in bias.iter().enumerate() {
                let mut acc = bias as f64;
                for j in 0..k {
                    let Some(i) = (t * stride + j).checked_sub(conv.pad.0).filter(|&i| i < l)
                    else {
                        continue; // padding
                    };
                    for c in 0..c_in {
                        acc += x_all[(bi * l + i) * c_in + c] as f64
                            * w[(j * c_in + c) * c_out + o] as f64;
                    }
                }
                y.push(acc as f32);
            }
        }
        Tensor::from_vec(y, (b, l_out, c_out), x.device())
    }

    /// Restricted to the taps that meet the input, the training convolution and its frozen twin
    /// still compute the full one, at stride 1 and 2, at lengths where taps drop out and where
    /// none do.
    #[test]
    fn live_taps_compute_the_full_convolution() -> Result<()> {
        let store = ParamStore::new(5);
        let k5 = Conv::new(6, 4, 5, (2, 2), store.var_builder().pp("k5"))?;
        let k3 = Conv::new(6, 4, 3, (1, 1), store.var_builder().pp("k3"))?;
        let mut rng = crate::policy::rng::Rng::new(1);
        let cases = [
            (&k5, 1, 1, 1),
            (&k5, 2, 1, 3),
            (&k5, 3, 1, 5),
            (&k5, 8, 1, 5),
        ]
        .into_iter()
        .chain([(&k3, 2, 2, 2), (&k3, 4, 2, 3), (&k3, 8, 2, 3)]);
        for (conv, l, stride, taps) in cases {
            assert_eq!(
                conv.live_taps(l, stride)?.len(),
                taps,
                "length {l} stride {stride}"
            );
            let frozen = conv.frozen(WeightPrecision::F32)?;
            let x = Tensor::from_vec(rng.normal_vec(2 * l * 6), (2, l, 6), &Device::Cpu)?;
            let want = every_tap(conv, &x, stride)?;
            for (path, c) in [("training", conv), ("frozen", &frozen)] {
                let got = match stride {
                    1 => c.forward(&x)?,
                    _ => c.forward_stride2(&x)?,
                };
                assert_eq!(got.dims(), want.dims(), "{path}");
                let err = (got - &want)?.abs()?.max_all()?.to_scalar::<f32>()?;
                assert!(
                    err < 1e-5,
                    "{path}, length {l} stride {stride}: max error {err}"
                );
            }
        }
        Ok(())
    }
}
