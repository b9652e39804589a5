//! The descriptor head: a 1x1 MLP to the descriptor size, GeM (over the
//! whole grid or per region), L2.

use candle::{D, Tensor};
use candle_nn::{Init, Linear, VarBuilder};

use crate::config::StpdfaConfig;
use crate::error::{Error, Result};
use crate::gem::gem_of_mlp;

/// `[B, n, C]` tokens to a unit-norm descriptor `[B, d]`: Linear(C -> d),
/// ReLU, Linear(d -> d / R) per cell, then generalised mean pooling
/// `(mean max(x, eps)^p)^(1/p)` with a learnable `p` over each of the R
/// regions of the grid (`gem_regions`; R = 1: the whole grid), the
/// regions' `d / R` pooled channels concatenated, then L2 normalisation.
#[derive(Debug, Clone)]
pub struct GemHead {
    fc1: Linear,
    fc2: Linear,
    p: Tensor,
    eps: f64,
    regions: [usize; 2],
}

impl GemHead {
    /// The head (`fc1`, `fc2`, `gem_p`).
    pub fn new(channels: usize, cfg: &StpdfaConfig, vb: VarBuilder<'_>) -> Result<Self> {
        let per_region = cfg.descriptor_dim / cfg.regions().max(1);
        Ok(Self {
            fc1: candle_nn::linear(channels, cfg.descriptor_dim, vb.pp("fc1"))?,
            fc2: candle_nn::linear(cfg.descriptor_dim, per_region, vb.pp("fc2"))?,
            p: vb.get_with_hints(1, "gem_p", Init::Const(cfg.gem_p))?,
            eps: cfg.gem_eps,
            regions: cfg.gem_regions,
        })
    }

    /// GeM's current exponent.
    pub fn p(&self) -> Result<f64> {
        Ok(self.p.to_dtype(candle::DType::F64)?.to_vec1::<f64>()?[0])
    }

    /// Whether the head pools the whole grid at once (one region).
    pub fn is_global(&self) -> bool {
        self.regions == [1, 1]
    }

    /// The descriptors of tokens `[B, n, C]`, each item's n tokens pooled
    /// as one region (the head of `gem_regions = [1, 1]`; with regions,
    /// [`GemHead::forward_window`]).
    pub fn forward(&self, tokens: &Tensor) -> Result<Tensor> {
        if !self.is_global() {
            return Err(Error::Mismatch(format!(
                "a head of {:?} regions pools a window at a time (forward_window)",
                self.regions
            )));
        }
        normalised(&self.pool(tokens)?)
    }

    /// The descriptor `[1, d]` of one window's tokens `[1, h w, C]`
    /// (row-major: `i w + j` is the cell `i` along x, `j` along y) from
    /// the tokens of `cells` alone (GeM over the occupied cells). A
    /// region none of whose cells is in `cells`, and every region when
    /// `cells` is empty, pools all its cells instead (an empty stretch
    /// of the field of view has nothing to describe either way).
    pub fn forward_window(
        &self,
        tokens: &Tensor,
        cells: &[u32],
        hw: (usize, usize),
    ) -> Result<Tensor> {
        let (h, w) = hw;
        let [rows, cols] = self.regions;
        if tokens.dims3()?.1 != h * w || h < rows || w < cols {
            return Err(Error::Mismatch(format!(
                "tokens {:?} of a {h} x {w} grid in {rows} x {cols} regions",
                tokens.dims()
            )));
        }
        let region = |c: u32| {
            let (i, j) = (c as usize / w, c as usize % w);
            (i * rows / h) * cols + j * cols / w
        };
        let mut members = vec![Vec::new(); rows * cols];
        for &c in cells {
            members[region(c)].push(c);
        }
        let pooled = members
            .into_iter()
            .enumerate()
            .map(|(r, mut idx)| {
                if idx.is_empty() {
                    idx = (0..(h * w) as u32).filter(|&c| region(c) == r).collect();
                }
                if idx.len() == h * w {
                    return self.pool(tokens);
                }
                let idx = Tensor::from_slice(&idx, idx.len(), tokens.device())?;
                self.pool(&tokens.index_select(&idx, 1)?)
            })
            .collect::<Result<Vec<_>>>()?;
        normalised(&Tensor::cat(&pooled, 1)?)
    }

    /// GeM of the MLP of tokens `[B, n, C]`: `[B, d / R]`, not normalised.
    fn pool(&self, tokens: &Tensor) -> Result<Tensor> {
        // One op: in inference the MLP's output is never whole; in
        // training it keeps that output, not the hidden layer.
        gem_of_mlp(tokens, (&self.fc1, &self.fc2), &self.p, self.eps)
    }
}

/// `x / |x|` along the last dimension.
fn normalised(x: &Tensor) -> Result<Tensor> {
    let norm = x.sqr()?.sum_keepdim(D::Minus1)?.sqrt()?;
    Ok(x.broadcast_div(&norm)?)
}
