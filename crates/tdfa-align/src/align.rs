//! Trajectory-guided alignment of a window's BEV maps (paper Sec. III-B).

use candle::Tensor;

use crate::error::{Error, Result};
use crate::trajectory::{AlignConfig, FrameOffset, Grid, MotionSample, Trajectory};
use crate::warp::{WarpPath, sample_bilinear, translate};

/// Aligns the older BEV maps of a window to its newest.
#[derive(Debug, Clone)]
pub struct Aligner {
    cfg: AlignConfig,
    grid: Grid,
    path: WarpPath,
}

impl Aligner {
    /// An aligner for maps on `grid`, checked.
    pub fn new(cfg: AlignConfig, grid: Grid) -> Result<Self> {
        cfg.validate()?;
        grid.validate()?;
        Ok(Self {
            cfg,
            grid,
            path: WarpPath::Auto,
        })
    }

    /// The same aligner with another translation path (for tests and
    /// benchmarks; [`WarpPath::Auto`] is the default).
    pub fn with_path(mut self, path: WarpPath) -> Self {
        self.path = path;
        self
    }

    /// The configuration.
    pub fn config(&self) -> &AlignConfig {
        &self.cfg
    }

    /// The grid.
    pub fn grid(&self) -> &Grid {
        &self.grid
    }

    /// The trajectory of a window's motion, oldest sample first.
    pub fn trajectory(&self, motion: &[MotionSample]) -> Result<Trajectory> {
        Trajectory::from_motion(motion, &self.cfg, &self.grid)
    }

    /// Warps a batch of one frame's maps `[N, C, H, W]`, each item by its
    /// own offset: the fast translation when every offset is one, the
    /// general sampler when any rotates.
    pub fn warp(&self, maps: &Tensor, offsets: &[FrameOffset]) -> Result<Tensor> {
        let (n, _, h, w) = maps.dims4()?;
        if (h, w) != (self.grid.rows, self.grid.cols) || offsets.len() != n {
            return Err(Error::Mismatch(format!(
                "maps {:?} with {} offsets on a {} x {} grid",
                maps.dims(),
                offsets.len(),
                self.grid.rows,
                self.grid.cols
            )));
        }
        if offsets.iter().all(FrameOffset::is_translation) {
            let shifts: Vec<[f64; 2]> = offsets.iter().map(|o| self.applied_shift(o, 0)).collect();
            return translate(maps, &shifts, self.path);
        }
        let coords: Vec<Vec<[f64; 2]>> = offsets
            .iter()
            .map(|o| {
                (0..h * w)
                    .map(|c| Trajectory::source_cell(o, &self.grid, c / w, c % w))
                    .collect()
            })
            .collect();
        sample_bilinear(maps, &coords)
    }

    /// Warps maps at a coarser level of a stride-2 pyramid built on this
    /// grid, `[N, C, H / 2^level, W / 2^level]` (rounded up): the offsets'
    /// translations in cells divided by `2^level` (a cell of level `l` sits
    /// over cell `2^l i` of the grid). Translations only: an offset that
    /// rotates is an error (warp the full-resolution map instead).
    pub fn warp_level(&self, maps: &Tensor, offsets: &[FrameOffset], level: u32) -> Result<Tensor> {
        let (n, _, h, w) = maps.dims4()?;
        let expect = (
            self.grid.rows.div_ceil(1 << level.min(16)),
            self.grid.cols.div_ceil(1 << level.min(16)),
        );
        if (h, w) != expect || offsets.len() != n {
            return Err(Error::Mismatch(format!(
                "level-{level} maps {:?} with {} offsets, expected {} x {}",
                maps.dims(),
                offsets.len(),
                expect.0,
                expect.1
            )));
        }
        if !offsets.iter().all(FrameOffset::is_translation) {
            return Err(Error::Mismatch(
                "a coarser level can only be translated, and an offset rotates".into(),
            ));
        }
        let shifts: Vec<[f64; 2]> = offsets
            .iter()
            .map(|o| self.applied_shift(o, level))
            .collect();
        translate(maps, &shifts, self.path)
    }

    /// The translation the warp applies for `offset` at pyramid `level`,
    /// in cells of that level: the offset's cells over `2^level`, rounded
    /// with [`AlignConfig::whole_cells`]. (What [`Aligner::warp`] and
    /// [`Aligner::warp_level`] shift by, for checks against the poses.)
    pub fn applied_shift(&self, offset: &FrameOffset, level: u32) -> [f64; 2] {
        let scale = f64::from(1u32 << level.min(16));
        let s = offset.shift_cells.map(|c| c / scale);
        if self.cfg.whole_cells {
            s.map(f64::round)
        } else {
            s
        }
    }

    /// Aligns one window: `maps[k]` is frame k's map `[1, C, H, W]` (or a
    /// batch of windows' frame k, `[N, C, H, W]`, with one trajectory per
    /// window), oldest first. Returns the maps with every older frame
    /// warped to the newest, which is returned as it is.
    pub fn align(&self, maps: &[Tensor], trajectories: &[Trajectory]) -> Result<Vec<Tensor>> {
        let k = maps.len();
        if trajectories.iter().any(|t| t.offsets.len() != k) {
            return Err(Error::Mismatch(format!(
                "{k} maps but trajectories of {:?} frames",
                trajectories
                    .iter()
                    .map(|t| t.offsets.len())
                    .collect::<Vec<_>>()
            )));
        }
        maps.iter()
            .enumerate()
            .map(|(frame, map)| {
                if frame + 1 == k {
                    return Ok(map.clone());
                }
                let offsets: Vec<FrameOffset> =
                    trajectories.iter().map(|t| t.offsets[frame]).collect();
                self.warp(map, &offsets)
            })
            .collect()
    }
}
