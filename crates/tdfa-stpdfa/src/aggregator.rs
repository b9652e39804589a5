//! [`Stpdfa`]: the pyramid, the DFA layers from coarse to fine, the head.

use candle::Tensor;
use candle_nn::VarBuilder;
use rand_chacha::ChaCha8Rng;

use crate::config::{LEVELS, StpdfaConfig};
use crate::dfa::DfaLayer;
use crate::error::{Error, Result};
use crate::head::GemHead;
use crate::nn::to_tokens;
use crate::op::OpPath;
use crate::pyramid::Pyramid;

/// Spatio-temporal pyramid deformable feature aggregation and the head:
/// K aligned BEV maps in, one descriptor out.
///
/// With the pyramid, every frame goes through the shared residual stages
/// (the K frames as one batch) to levels 0..3; DFA layers run from level 3
/// (`Q_3 = F_{t,3}`) to level 0, each query `Q_l = Linear([F_{t,l},
/// Upsample(A_{l+1})])`; the head pools `A_0`. Without the pyramid one
/// DFA layer aggregates at the input's scale. Variables: `pyramid.*`,
/// `dfa{l}.*`, `head.*`.
#[derive(Debug, Clone)]
pub struct Stpdfa {
    cfg: StpdfaConfig,
    pyramid: Option<Pyramid>,
    /// Coarsest first.
    layers: Vec<(usize, DfaLayer)>,
    head: GemHead,
}

impl Stpdfa {
    /// The aggregator for `cfg`.
    pub fn new(cfg: StpdfaConfig, vb: VarBuilder<'_>) -> Result<Self> {
        cfg.validate()?;
        let (pyramid, levels): (Option<Pyramid>, Vec<usize>) = if cfg.pyramid {
            (
                Some(Pyramid::new(&cfg, vb.pp("pyramid"))?),
                (0..LEVELS).rev().collect(),
            )
        } else {
            (None, vec![0])
        };
        let mut layers = Vec::with_capacity(levels.len());
        let mut coarser = None;
        for &l in &levels {
            let c = cfg.level_channels(l);
            layers.push((
                l,
                DfaLayer::new(c, coarser, &cfg, vb.pp(format!("dfa{l}")))?,
            ));
            coarser = Some(c);
        }
        let head = GemHead::new(cfg.channels, &cfg, vb.pp("head"))?;
        Ok(Self {
            cfg,
            pyramid,
            layers,
            head,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &StpdfaConfig {
        &self.cfg
    }

    /// The head (for GeM's exponent).
    pub fn head(&self) -> &GemHead {
        &self.head
    }

    /// The same aggregator with another deformable-attention op path.
    pub fn with_path(mut self, path: OpPath) -> Self {
        for (_, layer) in &mut self.layers {
            layer.set_path(path);
        }
        self
    }

    /// The descriptors `[B, d]` of windows of aligned maps: `frames[k]` is
    /// frame k's map `[B, C, H, W]`, oldest first, the newest last.
    /// Training is `rng` (BatchNorm on batch statistics, dropout masks from
    /// it); `None` is evaluation.
    pub fn forward(&self, frames: &[Tensor], rng: Option<&mut ChaCha8Rng>) -> Result<Tensor> {
        let train = rng.is_some();
        let Some(newest) = frames.last() else {
            return Err(Error::Mismatch("a window of no frames".into()));
        };
        let (_, c, _, _) = newest.dims4()?;
        if c != self.cfg.channels || frames.iter().any(|f| f.dims() != newest.dims()) {
            return Err(Error::Mismatch(format!(
                "frames of {:?}, expected equal [B, {}, H, W]",
                frames.iter().map(|f| f.dims().to_vec()).collect::<Vec<_>>(),
                self.cfg.channels
            )));
        }
        let k = frames.len();
        let batch = Tensor::cat(frames, 0)?;
        let levels = self.levels(&batch, train)?;
        self.forward_levels(&levels, k, rng)
    }

    /// The pyramid's levels of maps `[N, C, H, W]` (finest first; the maps
    /// alone without the pyramid). In evaluation each item's levels depend
    /// on it alone, so streaming can compute a scan's levels once. Where
    /// nothing is tracked, levels 1-3 are stored channels last (views of
    /// `[N, H, W, C]`, the DFA tokens' layout); any op takes them, and
    /// `.contiguous()` gives the usual layout.
    pub fn levels(&self, maps: &Tensor, train: bool) -> Result<Vec<Tensor>> {
        match &self.pyramid {
            Some(p) => p.forward(maps, train),
            None => Ok(vec![maps.clone()]),
        }
    }

    /// The DFA layers and the head on given levels: `levels[l]` holds K
    /// frames of B windows at level `l`, `[K B, C_l, H_l, W_l]`, frame-major
    /// (all windows' oldest frame first), the newest frame last.
    pub fn forward_levels(
        &self,
        levels: &[Tensor],
        k: usize,
        mut rng: Option<&mut ChaCha8Rng>,
    ) -> Result<Tensor> {
        let need = if self.pyramid.is_some() { LEVELS } else { 1 };
        let Some(first) = levels.first().filter(|_| levels.len() == need && k > 0) else {
            return Err(Error::Mismatch(format!(
                "{} levels of {k} frames, the aggregator takes {need}",
                levels.len()
            )));
        };
        let b = first.dim(0)? / k;
        let mut above: Option<(Tensor, (usize, usize))> = None;
        for (l, layer) in &self.layers {
            let level = levels
                .get(*l)
                .ok_or_else(|| Error::Mismatch(format!("no level {l}")))?;
            let (_, _, h, w) = level.dims4()?;
            let tokens = to_tokens(level)?;
            // Two views: the older frames are one batch (frame-major).
            let current = tokens.narrow(0, (k - 1) * b, b)?;
            let older = (k > 1)
                .then(|| tokens.narrow(0, 0, (k - 1) * b))
                .transpose()?;
            let a = layer.forward(
                &current,
                older.as_ref(),
                above.as_ref().map(|(a, hw)| (a, *hw)),
                (h, w),
                rng.as_deref_mut(),
            )?;
            above = Some((a, (h, w)));
        }
        let (a, _) = above.ok_or_else(|| Error::Mismatch("no DFA layer".into()))?;
        if !self.cfg.gem_occupied_only && self.head.is_global() {
            return self.head.forward(&a);
        }
        // Each window's GeM over its occupied cells alone (every cell:
        // an empty list), per region.
        let (_, _, h, w) = first.dims4()?;
        let cells = if self.cfg.gem_occupied_only {
            occupied_cells(first, k)?
        } else {
            vec![Vec::new(); b]
        };
        let descriptors = cells
            .iter()
            .enumerate()
            .map(|(i, idx)| self.head.forward_window(&a.narrow(0, i, 1)?, idx, (h, w)))
            .collect::<Result<Vec<_>>>()?;
        Ok(Tensor::cat(&descriptors, 0)?)
    }
}

/// Per window, the cells (row-major `y W + x` of level 0) where any of its
/// K frames has a nonzero map, from level 0's `[K B, C, H, W]`
/// (frame-major). A window with no occupied cell gets none, and its GeM
/// falls back to every cell (a window of K empty scans has nothing to
/// describe either way).
fn occupied_cells(level0: &Tensor, k: usize) -> Result<Vec<Vec<u32>>> {
    let (kb, _, h, w) = level0.dims4()?;
    let b = kb / k;
    // Detached: no gradient.
    #[allow(clippy::disallowed_methods)]
    let any = level0
        .detach()
        .abs()?
        .sum(1)?
        .reshape((k, b, h * w))?
        .max(0)?
        .to_dtype(candle::DType::F32)?
        .to_vec2::<f32>()?;
    Ok(any
        .iter()
        .map(|row| {
            row.iter()
                .enumerate()
                .filter(|&(_, &v)| v > 0.0)
                .map(|(i, _)| i as u32)
                .collect()
        })
        .collect())
}
