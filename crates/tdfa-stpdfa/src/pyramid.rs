//! The spatio-temporal pyramid: three residual stages with stride 2.

use candle::Tensor;
use candle_nn::{BatchNorm, BatchNormConfig, ModuleT, VarBuilder};

use crate::config::{LEVELS, StpdfaConfig};
use crate::conv::Conv;
use crate::error::Result;

/// ResNet's BasicBlock with a stride-2 first convolution and a projection
/// shortcut: `relu(bn(conv3x3(relu(bn(conv3x3_s2(x))))) + bn(conv1x1_s2(x)))`.
#[derive(Debug, Clone)]
pub struct BasicBlock {
    conv1: Conv,
    bn1: BatchNorm,
    conv2: Conv,
    bn2: BatchNorm,
    shortcut: Conv,
    bn_shortcut: BatchNorm,
}

impl BasicBlock {
    /// A block from `inp` to `out` channels.
    pub fn new(inp: usize, out: usize, cfg: &StpdfaConfig, vb: VarBuilder<'_>) -> Result<Self> {
        let bn = BatchNormConfig {
            eps: cfg.bn_eps,
            momentum: cfg.bn_momentum,
            ..Default::default()
        };
        Ok(Self {
            conv1: Conv::new(inp, out, 3, 2, 1, vb.pp("conv1"))?,
            bn1: candle_nn::batch_norm(out, bn, vb.pp("bn1"))?,
            conv2: Conv::new(out, out, 3, 1, 1, vb.pp("conv2"))?,
            bn2: candle_nn::batch_norm(out, bn, vb.pp("bn2"))?,
            shortcut: Conv::new(inp, out, 1, 2, 0, vb.pp("shortcut"))?,
            bn_shortcut: candle_nn::batch_norm(out, bn, vb.pp("bn_shortcut"))?,
        })
    }

    /// The block on `[N, inp, H, W]`: `[N, out, ceil(H / 2), ceil(W / 2)]`.
    pub fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let y = conv_bn(&self.conv1, &self.bn1, x, train)?.relu()?;
        let y = conv_bn(&self.conv2, &self.bn2, &y, train)?;
        let s = conv_bn(&self.shortcut, &self.bn_shortcut, x, train)?;
        Ok((y + s)?.relu()?)
    }
}

/// `bn(conv(x))`; in evaluation mode the BatchNorm is folded into the
/// convolution (`gamma / sqrt(var + eps)` scales the weights, `beta - mean
/// gamma / sqrt(var + eps)` is added once).
fn conv_bn(conv: &Conv, bn: &BatchNorm, x: &Tensor, train: bool) -> Result<Tensor> {
    let Some((gamma, beta)) = bn.weight_and_bias().filter(|_| !train) else {
        return Ok(bn.forward_t(&conv.forward(x)?, train)?);
    };
    let scale = gamma.div(&(bn.running_var() + bn.eps())?.sqrt()?)?;
    let shift = beta.sub(&bn.running_mean().mul(&scale)?)?;
    conv.forward_affine(x, Some((&scale, &shift)))
}

/// The pyramid: level 0 is the input, level `l` the output of stage `l`,
/// with `2^l C` channels at `1 / 2^l` of the resolution.
#[derive(Debug, Clone)]
pub struct Pyramid {
    stages: Vec<BasicBlock>,
}

impl Pyramid {
    /// The three stages (`stage1`..`stage3`).
    pub fn new(cfg: &StpdfaConfig, vb: VarBuilder<'_>) -> Result<Self> {
        let stages = (1..LEVELS)
            .map(|l| {
                BasicBlock::new(
                    cfg.level_channels(l - 1),
                    cfg.level_channels(l),
                    cfg,
                    vb.pp(format!("stage{l}")),
                )
            })
            .collect::<Result<_>>()?;
        Ok(Self { stages })
    }

    /// Every level of `x` `[N, C, H, W]`, finest first.
    pub fn forward(&self, x: &Tensor, train: bool) -> Result<Vec<Tensor>> {
        let mut levels = vec![x.clone()];
        for stage in &self.stages {
            let next = stage.forward(levels.last().unwrap_or(x), train)?;
            levels.push(next);
        }
        Ok(levels)
    }
}
