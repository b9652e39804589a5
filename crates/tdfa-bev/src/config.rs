//! [`BevConfig`]: the pillar grid and the pillar feature net's sizes.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// Number of features of a decorated point: x, y, z, v_r, rcs, the offsets
/// to the pillar's mean (3) and to the pillar's centre (2).
pub const POINT_FEATURES: usize = 10;

/// The pillar grid and the pillar feature net (DESIGN.md's defaults).
///
/// The grid's rows run along x (forward), its columns along y (left): cell
/// `(i, j)` covers `x in [x_min + i dx, x_min + (i + 1) dx)` and likewise in
/// y; its centre is `x_min + (i + 0.5) dx`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BevConfig {
    /// `[min, max)` forward range in metres.
    pub x_range_m: [f32; 2],
    /// `[min, max)` lateral range in metres.
    pub y_range_m: [f32; 2],
    /// `[min, max)` height range in metres.
    pub z_range_m: [f32; 2],
    /// Pillar size along x and y in metres.
    pub pillar_size_m: [f32; 2],
    /// Points kept in one pillar; the rest are dropped and counted.
    pub max_points_per_pillar: usize,
    /// Pillars kept in one scan; the rest are dropped and counted.
    pub max_pillars: usize,
    /// Channels `C` of the BEV map.
    pub channels: usize,
    /// BatchNorm epsilon.
    pub bn_eps: f64,
    /// BatchNorm momentum (PyTorch's convention: the weight of the new batch).
    pub bn_momentum: f64,
}

impl BevConfig {
    /// The paper's grid: 0.32 m pillars over [0, 69.12] x [-39.68, 39.68] x
    /// [-3, 10] m (216 x 248 cells), 64 channels.
    pub fn paper() -> Self {
        Self {
            x_range_m: [0.0, 69.12],
            y_range_m: [-39.68, 39.68],
            z_range_m: [-3.0, 10.0],
            pillar_size_m: [0.32, 0.32],
            max_points_per_pillar: 32,
            max_pillars: 12_000,
            channels: 64,
            bn_eps: 1e-3,
            bn_momentum: 0.01,
        }
    }

    /// The CPU demo's grid: the same range in 0.64 m pillars (108 x 124
    /// cells), 16 channels.
    pub fn tiny() -> Self {
        Self {
            pillar_size_m: [0.64, 0.64],
            max_pillars: 4_000,
            channels: 16,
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

    /// Checks every value; the grid must hold a whole number of pillars
    /// (to 1e-3 of a pillar).
    pub fn validate(&self) -> Result<()> {
        let bad = |key, reason: String| Err(Error::InvalidConfig { key, reason });
        for (key, r) in [
            ("x_range_m", self.x_range_m),
            ("y_range_m", self.y_range_m),
            ("z_range_m", self.z_range_m),
        ] {
            if !(r[0].is_finite() && r[1].is_finite() && r[0] < r[1]) {
                return bad(
                    key,
                    format!("{r:?} is not a finite [min, max) with min < max"),
                );
            }
        }
        for (axis, size, range) in [
            (0, self.pillar_size_m[0], self.x_range_m),
            (1, self.pillar_size_m[1], self.y_range_m),
        ] {
            if !(size.is_finite() && size > 0.0) {
                return bad("pillar_size_m", format!("{size} must be positive"));
            }
            let cells = f64::from(range[1] - range[0]) / f64::from(size);
            if (cells - cells.round()).abs() > 1e-3 || cells.round() < 1.0 {
                return bad(
                    "pillar_size_m",
                    format!("axis {axis}: the range holds {cells} pillars, not a whole number"),
                );
            }
            if cells.round() > f64::from(u16::MAX) {
                return bad(
                    "pillar_size_m",
                    format!("axis {axis}: {cells} cells is too many"),
                );
            }
        }
        if self.max_points_per_pillar == 0 {
            return bad("max_points_per_pillar", "must be at least 1".into());
        }
        if self.max_pillars == 0 {
            return bad("max_pillars", "must be at least 1".into());
        }
        if self.channels == 0 {
            return bad("channels", "must be at least 1".into());
        }
        if !(self.bn_eps.is_finite() && self.bn_eps > 0.0) {
            return bad("bn_eps", format!("{} must be positive", self.bn_eps));
        }
        if !(self.bn_momentum.is_finite() && (0.0..=1.0).contains(&self.bn_momentum)) {
            return bad(
                "bn_momentum",
                format!("{} must be in [0, 1]", self.bn_momentum),
            );
        }
        Ok(())
    }

    /// Rows `H` (along x) and columns `W` (along y) of the grid.
    pub fn grid(&self) -> (usize, usize) {
        let cells = |range: [f32; 2], size: f32| {
            (f64::from(range[1] - range[0]) / f64::from(size)).round() as usize
        };
        (
            cells(self.x_range_m, self.pillar_size_m[0]),
            cells(self.y_range_m, self.pillar_size_m[1]),
        )
    }

    /// The centre of cell `(i, j)` in metres.
    pub fn cell_centre(&self, i: usize, j: usize) -> [f32; 2] {
        [
            self.x_range_m[0] + (i as f32 + 0.5) * self.pillar_size_m[0],
            self.y_range_m[0] + (j as f32 + 0.5) * self.pillar_size_m[1],
        ]
    }
}

impl Default for BevConfig {
    fn default() -> Self {
        Self::paper()
    }
}
