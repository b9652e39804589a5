//! [`StpdfaConfig`]: the aggregator's sizes and switches.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// Levels of the pyramid: the input and three stride-2 stages.
pub const LEVELS: usize = 4;

/// The aggregator and the head (DESIGN.md's defaults).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StpdfaConfig {
    /// Channels `C` of the BEV maps; level `l` has `level_growth^l C`.
    pub channels: usize,
    /// How the channels grow from one pyramid level to the next: level
    /// `l` has `level_growth^l C` channels. 2 is the paper's `2^l C`
    /// (at `tiny` the three stride-2 stages then hold most of the
    /// model's parameters); 1 keeps every level at `C`. Beyond the
    /// paper; absent in a config written before it: 2.
    #[serde(default = "paper_growth")]
    pub level_growth: usize,
    /// Attention heads; must divide `C`.
    pub heads: usize,
    /// Sampling points per head.
    pub points: usize,
    /// FFN width as a multiple of the level's channels.
    pub ffn_ratio: usize,
    /// Dropout after the attention and in the FFN.
    pub dropout: f32,
    /// Size of the descriptor.
    pub descriptor_dim: usize,
    /// GeM's initial exponent (learnable).
    pub gem_p: f64,
    /// GeM's clamp.
    pub gem_eps: f64,
    /// GeM over the occupied cells only: those where any frame of the
    /// window has a pillar (its aligned map is nonzero). Off, the paper's
    /// GeM over every cell, where the empty cells (most of a radar's BEV
    /// map) contribute one common vector that dominates the descriptor.
    /// Beyond the paper; absent in a config written before it: off.
    #[serde(default)]
    pub gem_occupied_only: bool,
    /// GeM per region of the BEV grid, `[along x, along y]` (near to far,
    /// right to left), the regions' descriptors concatenated: the head's
    /// MLP gives `descriptor_dim / (rows x columns)` channels a cell. One
    /// GeM over the whole grid (`[1, 1]`, the paper's) cannot tell a
    /// street from its mirror image (the same street driven the other
    /// way) or a structure on the left from one on the right; regions
    /// keep that much of the layout. Beyond the paper; absent in a config
    /// written before it: `[1, 1]`.
    #[serde(default = "one_region")]
    pub gem_regions: [usize; 2],
    /// A fresh model starts as the aligned sum: each DFA layer's query
    /// projection as the identity on `F_{t,l}` and zero on the coarser
    /// output, the attention's value and output projections as the
    /// identity, its sampling points within `identity_reach` cells of the
    /// query's cell. So at the first step the level-0 layer sums the
    /// aligned maps as the -DPR-FA variant does (exactly at reach 0; at
    /// the default half a cell, each read up to that far off its cell),
    /// and the pyramid and the attention
    /// grow from there (zero-initialised residual branches, as in
    /// Fixup or ReZero). Off: the paper's Deformable DETR initialisation
    /// (a random query projection, points on a ring 1 to `points` cells
    /// out). Only initialisation: a loaded model is the same either way.
    /// Beyond the paper; absent in a config written before it: off.
    #[serde(default)]
    pub identity_init: bool,
    /// With `identity_init`: how far (in cells) the fresh sampling points
    /// reach from the query's cell, head `h`'s point `p` at `(p + 1) /
    /// points` of it along the head's direction. 0.5 (the default) was
    /// every model's before the key: the older frames then start
    /// sampled 0.125 to 0.5 cells off their own cell, each head's
    /// channels shifted a mean 0.31 cells its own way (a blur of a sparse
    /// map); near 0 the layer starts as the aligned sum exactly. Only
    /// initialisation. Beyond the paper; absent in a config written
    /// before it: 0.5.
    #[serde(default = "half_a_cell")]
    pub identity_reach: f64,
    /// LayerNorm epsilon.
    pub ln_eps: f64,
    /// BatchNorm epsilon of the pyramid.
    pub bn_eps: f64,
    /// BatchNorm momentum of the pyramid (PyTorch's convention).
    pub bn_momentum: f64,
    /// The spatio-temporal pyramid (Table II's TSP); off: one DFA layer at
    /// the input's scale.
    pub pyramid: bool,
    /// Deformable attention (Table II's DA); off: the older frames' maps
    /// are summed at each level instead of sampled.
    pub deformable: bool,
}

impl StpdfaConfig {
    /// `paper`: C = 64, 8 heads, 4 points.
    pub fn paper() -> Self {
        Self {
            channels: 64,
            level_growth: paper_growth(),
            heads: 8,
            points: 4,
            ffn_ratio: 4,
            dropout: 0.1,
            descriptor_dim: 256,
            gem_p: 3.0,
            gem_eps: 1e-6,
            gem_occupied_only: false,
            gem_regions: one_region(),
            identity_init: false,
            identity_reach: half_a_cell(),
            ln_eps: 1e-5,
            bn_eps: 1e-5,
            bn_momentum: 0.1,
            pyramid: true,
            deformable: true,
        }
    }

    /// `tiny`: C = 16, 4 heads, 4 points, GeM over the occupied cells
    /// and the identity initialisation (both beyond the paper: measured
    /// better on the demo world, docs/results.md).
    pub fn tiny() -> Self {
        Self {
            channels: 16,
            heads: 4,
            gem_occupied_only: true,
            identity_init: true,
            ..Self::paper()
        }
    }

    /// A preset by name (`paper`, `tiny`).
    pub fn preset(name: &str) -> Option<Self> {
        match name {
            "paper" => Some(Self::paper()),
            "tiny" => Some(Self::tiny()),
            _ => None,
        }
    }

    /// Regions of the head's GeM (`gem_regions`' product).
    pub fn regions(&self) -> usize {
        self.gem_regions[0] * self.gem_regions[1]
    }

    /// Channels of level `l` (`level_growth^l C`; [`Self::validate`]
    /// keeps every level of the pyramid in range).
    pub fn level_channels(&self, l: usize) -> usize {
        self.channels * self.level_growth.pow(l as u32)
    }

    /// How far a fresh deformable attention's sampling points reach, in
    /// cells of its level: `identity_reach` with the identity
    /// initialisation, Deformable DETR's `points` without.
    pub fn initial_reach(&self) -> f64 {
        if self.identity_init {
            self.identity_reach
        } else {
            self.points as f64
        }
    }

    /// Checks every value.
    pub fn validate(&self) -> Result<()> {
        let bad = |key, reason: String| Err(Error::InvalidConfig { key, reason });
        if self.channels == 0 {
            return bad("channels", "must be at least 1".into());
        }
        if self.heads == 0 || !self.channels.is_multiple_of(self.heads) {
            return bad(
                "heads",
                format!(
                    "{} heads do not divide {} channels",
                    self.heads, self.channels
                ),
            );
        }
        if self.level_growth == 0 || self.level_growth > MAX_LEVEL_GROWTH {
            return bad(
                "level_growth",
                format!("{} is not in 1..={MAX_LEVEL_GROWTH}", self.level_growth),
            );
        }
        // The coarsest level's channels, its FFN's width: bounded, so
        // that no size overflows and a config cannot ask for an absurd
        // allocation.
        let coarsest = (self.level_growth as u128).pow(LEVELS as u32 - 1)
            * self.channels as u128
            * self.ffn_ratio.max(1) as u128;
        if coarsest > MAX_LEVEL_WIDTH as u128 {
            return bad(
                "level_growth",
                format!(
                    "level {} would be {coarsest} wide (channels x level_growth^{} x ffn_ratio), \
                     more than {MAX_LEVEL_WIDTH}",
                    LEVELS - 1,
                    LEVELS - 1
                ),
            );
        }
        for (key, v) in [
            ("points", self.points),
            ("ffn_ratio", self.ffn_ratio),
            ("descriptor_dim", self.descriptor_dim),
        ] {
            if v == 0 {
                return bad(key, "must be at least 1".into());
            }
        }
        if self.gem_regions.contains(&0) || !self.descriptor_dim.is_multiple_of(self.regions()) {
            return bad(
                "gem_regions",
                format!(
                    "{:?} regions must be at least 1 each and divide descriptor_dim {}",
                    self.gem_regions, self.descriptor_dim
                ),
            );
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return bad("dropout", format!("{} is not in [0, 1)", self.dropout));
        }
        if !(self.identity_reach.is_finite()
            && (0.0..=self.points as f64).contains(&self.identity_reach))
        {
            return bad(
                "identity_reach",
                format!(
                    "{} is not in [0, points = {}] cells",
                    self.identity_reach, self.points
                ),
            );
        }
        for (key, v) in [
            ("gem_p", self.gem_p),
            ("gem_eps", self.gem_eps),
            ("ln_eps", self.ln_eps),
            ("bn_eps", self.bn_eps),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return bad(key, format!("{v} must be positive"));
            }
        }
        if !(0.0..=1.0).contains(&self.bn_momentum) {
            return bad(
                "bn_momentum",
                format!("{} is not in [0, 1]", self.bn_momentum),
            );
        }
        Ok(())
    }
}

/// The largest `level_growth`.
pub const MAX_LEVEL_GROWTH: usize = 4;

/// The widest the coarsest level's FFN may be (channels x
/// `level_growth^3` x `ffn_ratio`).
pub const MAX_LEVEL_WIDTH: usize = 1 << 20;

/// `identity_reach`'s default: within half a cell.
fn half_a_cell() -> f64 {
    0.5
}

/// `level_growth`'s default: the paper's doubling.
fn paper_growth() -> usize {
    2
}

/// `gem_regions`' default: one GeM over the whole grid.
fn one_region() -> [usize; 2] {
    [1, 1]
}

impl Default for StpdfaConfig {
    fn default() -> Self {
        Self::paper()
    }
}
