//! The descriptor head: a 1x1 MLP to the descriptor size, GeM, L2.

use candle::{D, Tensor};
use candle_nn::{Init, Linear, VarBuilder};

use crate::config::StpdfaConfig;
use crate::error::Result;
use crate::gem::gem_of_mlp;

/// `[B, n, C]` tokens to a unit-norm descriptor `[B, d]`: Linear(C -> d),
/// ReLU, Linear(d -> d) per cell, then generalised mean pooling
/// `(mean max(x, eps)^p)^(1/p)` with a learnable `p`, then L2
/// normalisation.
#[derive(Debug, Clone)]
pub struct GemHead {
    fc1: Linear,
    fc2: Linear,
    p: Tensor,
    eps: f64,
}

impl GemHead {
    /// The head (`fc1`, `fc2`, `gem_p`).
    pub fn new(channels: usize, cfg: &StpdfaConfig, vb: VarBuilder<'_>) -> Result<Self> {
        Ok(Self {
            fc1: candle_nn::linear(channels, cfg.descriptor_dim, vb.pp("fc1"))?,
            fc2: candle_nn::linear(cfg.descriptor_dim, cfg.descriptor_dim, vb.pp("fc2"))?,
            p: vb.get_with_hints(1, "gem_p", Init::Const(cfg.gem_p))?,
            eps: cfg.gem_eps,
        })
    }

    /// GeM's current exponent.
    pub fn p(&self) -> Result<f64> {
        Ok(self.p.to_dtype(candle::DType::F64)?.to_vec1::<f64>()?[0])
    }

    /// The descriptors of tokens `[B, n, C]`.
    pub fn forward(&self, tokens: &Tensor) -> Result<Tensor> {
        // One op: in inference the MLP's output is never whole; in
        // training it keeps that output, not the hidden layer.
        let gem = gem_of_mlp(tokens, (&self.fc1, &self.fc2), &self.p, self.eps)?;
        let norm = gem.sqr()?.sum_keepdim(D::Minus1)?.sqrt()?;
        Ok(gem.broadcast_div(&norm)?)
    }
}
