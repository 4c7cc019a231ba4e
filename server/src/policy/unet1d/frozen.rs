//! The U-Net's planning twin: convolutions over packed weights, the time embedding tabulated, the
//! blocks' embedding projections as one product — and what a forward of it costs.

use super::{DownLevel, ResidualBlock, TemporalUnet, UpLevel};
use crate::policy::conv1d::Conv;
use crate::policy::packed::WeightPrecision;
use candle_core::{DType, Result, Tensor};
use candle_nn::Linear;

impl ResidualBlock {
    fn frozen(&self, precision: WeightPrecision) -> Result<Self> {
        Ok(Self {
            block1: self.block1.frozen(precision)?,
            block2: self.block2.frozen(precision)?,
            emb_proj: self.emb_proj.clone(),
            residual: self
                .residual
                .as_ref()
                .map(|r| r.frozen(precision))
                .transpose()?,
        })
    }

    /// Multiply-adds per sample at sequence length `l`, and bytes of convolution weights a frozen
    /// forward reads (the embedding projection's are the U-Net's: one product for all blocks).
    fn cost(&self, l: usize) -> Result<(usize, usize)> {
        let mut total = (self.emb_proj.weight().elem_count(), 0);
        let convs = [Some(self.block1.conv()), Some(self.block2.conv())];
        for conv in convs.into_iter().chain([self.residual.as_ref()]).flatten() {
            let (macs, bytes) = conv.cost(l, 1)?;
            total = (total.0 + macs, total.1 + bytes);
        }
        Ok(total)
    }
}

impl TemporalUnet {
    /// A forward-only copy for planning: convolutions over packed weights (a snapshot of the
    /// current values, in `precision`), GroupNorm → Mish fused, the time embedding of each of
    /// the `timesteps` steps tabulated, the blocks' embedding projections one product. No
    /// gradient flows through it.
    pub fn frozen(&self, precision: WeightPrecision, timesteps: usize) -> Result<Self> {
        let down = |l: &DownLevel| -> Result<DownLevel> {
            Ok(DownLevel {
                res1: l.res1.frozen(precision)?,
                res2: l.res2.frozen(precision)?,
                down: l.down.as_ref().map(|c| c.frozen(precision)).transpose()?,
            })
        };
        let up = |l: &UpLevel| -> Result<UpLevel> {
            Ok(UpLevel {
                res1: l.res1.frozen(precision)?,
                res2: l.res2.frozen(precision)?,
                up: l.up.as_ref().map(|c| c.frozen(precision)).transpose()?,
            })
        };
        Ok(Self {
            time_mlp: self.time_mlp.clone(),
            cond_mlp: self.cond_mlp.clone(),
            obs_mlp: self.obs_mlp.clone(),
            observation: self.observation,
            downs: self.downs.iter().map(down).collect::<Result<_>>()?,
            mid1: self.mid1.frozen(precision)?,
            mid2: self.mid2.frozen(precision)?,
            ups: self.ups.iter().map(up).collect::<Result<_>>()?,
            final_block: self.final_block.frozen(precision)?,
            final_conv: self.final_conv.frozen(precision)?,
            dim: self.dim,
            time_table: Some(self.time_table(timesteps)?),
            emb_projection: Some(self.joint_emb_projection(precision)?),
        })
    }

    /// The blocks' embedding projections stacked into one frozen linear layer.
    fn joint_emb_projection(&self, precision: WeightPrecision) -> Result<Conv> {
        let blocks = self.blocks();
        let weights: Vec<&Tensor> = blocks.iter().map(|b| b.emb_proj.weight()).collect();
        let biases = blocks
            .iter()
            .map(|b| match b.emb_proj.bias() {
                Some(bias) => Ok(bias.clone()),
                None => Tensor::zeros(b.emb_proj.weight().dim(0)?, DType::F32, weights[0].device()),
            })
            .collect::<Result<Vec<_>>>()?;
        let joint = Linear::new(Tensor::cat(&weights, 0)?, Some(Tensor::cat(&biases, 0)?));
        Conv::frozen_linear(&joint, precision)
    }

    /// `mish` of the time embedding of every step `0 .. timesteps`, `(timesteps, dim)`: one row
    /// at a time, so that each row is computed as planning would compute it (a product of more
    /// rows may round differently).
    fn time_table(&self, timesteps: usize) -> Result<Tensor> {
        let rows = (0..timesteps as u32)
            .map(|t| self.time_embedding(&Tensor::new(&[t], &candle_core::Device::Cpu)?))
            .collect::<Result<Vec<_>>>()?;
        Ok(Tensor::cat(&rows, 0)?.detach())
    }

    /// Per forward of one sample over a `horizon`-long plan: multiply-adds in convolutions and
    /// the blocks' embedding projections (the rest is negligible), and bytes of weights a frozen
    /// forward streams whatever the batch (0 for the convolutions of an unfrozen network). Both
    /// count only the taps that meet the input (`Conv::cost`): the others are not computed.
    pub fn cost_per_sample(&self, horizon: usize) -> Result<(usize, usize)> {
        let (mut macs, mut bytes) = (0, 0);
        let mut add = |(m, b): (usize, usize)| {
            macs += m;
            bytes += b;
        };
        let mut l = horizon;
        for level in &self.downs {
            add(level.res1.cost(l)?);
            add(level.res2.cost(l)?);
            if let Some(down) = &level.down {
                add(down.cost(l, 2)?);
                l /= 2;
            }
        }
        add(self.mid1.cost(l)?);
        add(self.mid2.cost(l)?);
        for level in &self.ups {
            add(level.res1.cost(l)?);
            add(level.res2.cost(l)?);
            if let Some(up) = &level.up {
                l *= 2;
                add(up.cost(l, 1)?);
            }
        }
        add(self.final_block.conv().cost(l, 1)?);
        add(self.final_conv.cost(l, 1)?);
        add((
            0,
            self.emb_projection.as_ref().map_or(0, Conv::packed_bytes),
        ));
        Ok((macs, bytes))
    }
}
