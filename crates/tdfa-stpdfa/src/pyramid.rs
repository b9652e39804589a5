//! The spatio-temporal pyramid: three residual stages with stride 2.

use candle::{DType, Tensor};
use candle_nn::{BatchNorm, BatchNormConfig, ModuleT, VarBuilder};

use crate::batch_norm::batch_norm_train;
use crate::config::{LEVELS, StpdfaConfig};
use crate::conv::{self, Conv};
use crate::elementwise::add_relu;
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
    /// BatchNorm's momentum (the new batch's weight).
    momentum: f64,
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
            momentum: cfg.bn_momentum,
        })
    }

    /// The block on `[N, inp, H, W]`: `[N, out, ceil(H / 2), ceil(W / 2)]`.
    /// In evaluation on the CPU with nothing tracked (inference), the three
    /// convolutions run chained in channels-last layouts with the
    /// BatchNorms folded (`conv::basic_block_eval`); otherwise one by one.
    pub fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let cpu = x.device().is_cpu() && matches!(x.dtype(), DType::F32 | DType::F64);
        // The chained block has no backward: where a gradient is tracked
        // (variables in evaluation mode), the ops one by one.
        if !train && cpu && !x.track_op() {
            let folded = [
                (&self.conv1, &self.bn1),
                (&self.conv2, &self.bn2),
                (&self.shortcut, &self.bn_shortcut),
            ]
            .into_iter()
            .map(|(conv, bn)| {
                Ok(match bn_affine(bn)? {
                    Some((scale, shift)) => Some((conv.scaled_weight(&scale)?, shift)),
                    None => None,
                })
            })
            .collect::<Result<Option<Vec<_>>>>()?;
            if let Some([(w1, b1), (w2, b2), (ws, bs)]) = folded.as_deref() {
                let tracked = [w1, b1, w2, b2, ws, bs].iter().any(|t| t.track_op());
                if !tracked {
                    return conv::basic_block_eval(x, (w1, b1), (w2, b2), (ws, bs));
                }
            }
        }
        self.forward_unfused(x, train)
    }

    /// The block one convolution at a time.
    fn forward_unfused(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let m = self.momentum;
        let y = conv_bn(&self.conv1, &self.bn1, m, x, train, true)?;
        let y = conv_bn(&self.conv2, &self.bn2, m, &y, train, false)?;
        let s = conv_bn(&self.shortcut, &self.bn_shortcut, m, x, train, false)?;
        add_relu(&y, &s)
    }
}

/// `bn(conv(x))`, then a ReLU if `relu`; in evaluation mode the BatchNorm
/// is folded into the convolution (`gamma / sqrt(var + eps)` scales the
/// weights, `beta - mean gamma / sqrt(var + eps)` is added once).
fn conv_bn(
    conv: &Conv,
    bn: &BatchNorm,
    momentum: f64,
    x: &Tensor,
    train: bool,
    relu: bool,
) -> Result<Tensor> {
    if train {
        return batch_norm_train(bn, momentum, &conv.forward(x)?, relu);
    }
    let y = match bn_affine(bn)? {
        Some((scale, shift)) => conv.forward_affine(x, Some((&scale, &shift)))?,
        None => bn.forward_t(&conv.forward(x)?, false)?,
    };
    Ok(if relu { y.relu()? } else { y })
}

/// A BatchNorm in evaluation as a per-channel scale and shift, `None`
/// without its affine parameters.
fn bn_affine(bn: &BatchNorm) -> Result<Option<(Tensor, Tensor)>> {
    let Some((gamma, beta)) = bn.weight_and_bias() else {
        return Ok(None);
    };
    // The running statistics are buffers, never trained: constants here,
    // so that they alone do not make the result tracked.
    let (mean, var) = (bn.running_mean().detach(), bn.running_var().detach());
    let scale = gamma.div(&(var + bn.eps())?.sqrt()?)?;
    let shift = beta.sub(&mean.mul(&scale)?)?;
    Ok(Some((scale, shift.contiguous()?)))
}

/// The pyramid: level 0 is the input, level `l` the output of stage `l`,
/// with `level_growth^l C` channels (`2^l C`, the paper's, by default) at `1 / 2^l` of the resolution.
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

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use candle::{DType, Device, Tensor};
    use candle_nn::{ModuleT, VarBuilder, VarMap};

    use super::BasicBlock;
    use crate::config::StpdfaConfig;

    /// candle's own ops: its `conv2d` and BatchNorm in evaluation.
    fn reference(b: &BasicBlock, x: &Tensor) -> Tensor {
        let y = b.bn1.forward_t(&b.conv1.forward_candle(x).unwrap(), false);
        let y = y.unwrap().relu().unwrap();
        let y = b.bn2.forward_t(&b.conv2.forward_candle(&y).unwrap(), false);
        let s = b
            .bn_shortcut
            .forward_t(&b.shortcut.forward_candle(x).unwrap(), false);
        (y.unwrap() + s.unwrap()).unwrap().relu().unwrap()
    }

    #[test]
    fn the_chained_block_equals_candles_ops_and_the_unchained_path() {
        let cfg = StpdfaConfig::preset("tiny").unwrap();
        for dtype in [DType::F64, DType::F32] {
            let vars = VarMap::new();
            let vb = VarBuilder::from_varmap(&vars, dtype, &Device::Cpu);
            let block = BasicBlock::new(5, 7, &cfg, vb.pp("a")).unwrap();
            // A second block reads the first's output as it is stored
            // (channels last).
            let next = BasicBlock::new(7, 9, &cfg, vb.pp("b")).unwrap();
            // BatchNorm statistics and affine parameters away from their
            // initial values, so that a wrong fold shows.
            for (name, var) in vars.data().lock().unwrap().iter() {
                if name.contains("bn") {
                    let (lo, hi) = if name.ends_with("var") {
                        (0.5, 2.0)
                    } else {
                        (-0.5, 1.5)
                    };
                    let v = Tensor::rand(lo, hi, var.shape(), &Device::Cpu).unwrap();
                    var.set(&v.to_dtype(dtype).unwrap()).unwrap();
                }
            }
            // The same blocks over plain tensors (as a checkpoint loads
            // them): nothing tracked, so the chained path runs.
            let tensors = vars
                .data()
                .lock()
                .unwrap()
                .iter()
                .map(|(k, v)| (k.clone(), v.as_tensor().detach()))
                .collect();
            let plain = VarBuilder::from_tensors(tensors, dtype, &Device::Cpu);
            let block_plain = BasicBlock::new(5, 7, &cfg, plain.pp("a")).unwrap();
            let next_plain = BasicBlock::new(7, 9, &cfg, plain.pp("b")).unwrap();
            for (n, h, w) in [(2, 12, 10), (3, 7, 9), (1, 1, 1), (1, 6, 5)] {
                let x = Tensor::rand(-1f64, 1.0, (n, 5, h, w), &Device::Cpu)
                    .unwrap()
                    .to_dtype(dtype)
                    .unwrap();
                // With variables the blocks go one convolution at a time.
                let tracked = block.forward(&x, false).unwrap();
                assert!(tracked.track_op() && tracked.is_contiguous());
                let fused = block_plain.forward(&x, false).unwrap();
                assert!(!fused.track_op());
                assert!(fused.permute((0, 2, 3, 1)).unwrap().is_contiguous());
                let fused = next_plain.forward(&fused, false).unwrap();
                let unfused = block.forward_unfused(&x, false).unwrap();
                let unfused = next.forward_unfused(&unfused, false).unwrap();
                let theirs = reference(&next, &reference(&block, &x));
                assert_eq!(fused.dims(), theirs.dims());
                let tol = if dtype == DType::F64 { 1e-12 } else { 1e-5 };
                for other in [&unfused, &theirs] {
                    let d = crate::cpu::max_abs_diff(&fused, other);
                    assert!(d < tol, "{dtype:?} {n}x{h}x{w}: {d}");
                }
            }
        }
    }
}
