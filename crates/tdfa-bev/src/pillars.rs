//! Pillarization on the CPU: points to pillars of decorated points.

use tdfa_radar::RadarScan;

use crate::config::{BevConfig, POINT_FEATURES};
use crate::error::{Error, Result};

/// Where the points of one scan went.
///
/// `points == kept + non_finite + out_of_range + pillar_overflow +
/// pillar_limit` always holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct PillarReport {
    /// Points in the scan.
    pub points: usize,
    /// Points in the pillars.
    pub kept: usize,
    /// Points with a NaN or infinite field.
    pub non_finite: usize,
    /// Points outside the voxel range (x, y or z).
    pub out_of_range: usize,
    /// Points beyond `max_points_per_pillar` in a full pillar.
    pub pillar_overflow: usize,
    /// Points of pillars beyond `max_pillars`.
    pub pillar_limit: usize,
    /// Non-empty pillars kept.
    pub pillars: usize,
    /// Non-empty pillars dropped by `max_pillars`.
    pub pillars_dropped: usize,
}

impl PillarReport {
    /// Points dropped for any reason.
    pub fn dropped(&self) -> usize {
        self.points - self.kept
    }
}

/// The pillars of a batch of scans, ready for the pillar feature net.
///
/// Pillars are stored scan by scan, and within a scan in row-major cell
/// order, whatever the order of the points: the same set of points gives
/// the same pillars.
#[derive(Debug, Clone, PartialEq)]
pub struct PillarBatch {
    /// `[pillars, max_points, POINT_FEATURES]`, row-major; padding is zero.
    pub features: Vec<f32>,
    /// `[pillars, max_points]`: 1 for a point, 0 for padding.
    pub mask: Vec<f32>,
    /// Per pillar, its cell in the batch's flattened grid:
    /// `scan * H * W + i * W + j`.
    pub cells: Vec<u32>,
    /// Per pillar, its number of points.
    pub counts: Vec<u32>,
    /// Per scan, where its points went.
    pub reports: Vec<PillarReport>,
    /// Points a pillar can hold.
    pub max_points: usize,
    /// The grid, rows along x and columns along y.
    pub grid: (usize, usize),
}

impl PillarBatch {
    /// Number of pillars in the batch.
    pub fn len(&self) -> usize {
        self.cells.len()
    }

    /// Whether the batch has no pillar at all.
    pub fn is_empty(&self) -> bool {
        self.cells.is_empty()
    }

    /// Number of scans.
    pub fn batch_size(&self) -> usize {
        self.reports.len()
    }

    /// Real points in the batch (the sum of the counts).
    pub fn points(&self) -> usize {
        self.counts.iter().map(|&c| c as usize).sum()
    }

    /// The decorated features of point `p` of pillar `k`.
    pub fn point_features(&self, k: usize, p: usize) -> Option<&[f32]> {
        if k >= self.len() || p >= self.max_points {
            return None;
        }
        let at = (k * self.max_points + p) * POINT_FEATURES;
        Some(&self.features[at..at + POINT_FEATURES])
    }

    /// The scan and the cell `(i, j)` of pillar `k`.
    pub fn cell_of(&self, k: usize) -> Option<(usize, usize, usize)> {
        let (h, w) = self.grid;
        let c = *self.cells.get(k)? as usize;
        Some((c / (h * w), (c % (h * w)) / w, c % w))
    }
}

/// Turns scans into pillars of decorated points (PointPillars).
///
/// - A point is kept when every field is finite and `x`, `y`, `z` lie in the
///   `[min, max)` voxel range; the others are counted in the report.
/// - When a pillar holds more than `max_points_per_pillar` points, it keeps
///   the strongest by RCS (ties by the point's index in the scan): strong
///   reflectors are the stable ones, and the choice does not depend on the
///   order of the points.
/// - When a scan fills more than `max_pillars` pillars, it keeps those with
///   the most points (ties by cell index).
/// - Decoration, per kept point: x, y, z, v_r, rcs, the offsets to the mean
///   of the pillar's kept points (x, y, z), the offsets to the pillar's
///   centre (x, y).
#[derive(Debug, Clone)]
pub struct Pillarizer {
    cfg: BevConfig,
    grid: (usize, usize),
}

impl Pillarizer {
    /// A pillarizer for `cfg`, checked.
    pub fn new(cfg: BevConfig) -> Result<Self> {
        cfg.validate()?;
        let grid = cfg.grid();
        let cells = (grid.0 * grid.1) as u64;
        if cells > u64::from(u32::MAX) {
            return Err(Error::InvalidConfig {
                key: "pillar_size_m",
                reason: format!("{cells} cells do not fit the u32 cell index"),
            });
        }
        Ok(Self { cfg, grid })
    }

    /// The configuration.
    pub fn config(&self) -> &BevConfig {
        &self.cfg
    }

    /// Rows and columns of the grid.
    pub fn grid(&self) -> (usize, usize) {
        self.grid
    }

    /// The pillars of one scan.
    pub fn pillarize(&self, scan: &RadarScan) -> Result<PillarBatch> {
        self.pillarize_batch(std::slice::from_ref(scan))
    }

    /// The pillars of a batch of scans of any sizes, scan by scan.
    pub fn pillarize_batch<S: std::borrow::Borrow<RadarScan>>(
        &self,
        scans: &[S],
    ) -> Result<PillarBatch> {
        let (h, w) = self.grid;
        let batch_cells = (h * w) as u64 * scans.len() as u64;
        if batch_cells > u64::from(u32::MAX) {
            return Err(Error::Mismatch(format!(
                "a batch of {} scans has {batch_cells} cells, more than a u32 index holds",
                scans.len()
            )));
        }
        let m = self.cfg.max_points_per_pillar;
        let mut out = PillarBatch {
            features: Vec::new(),
            mask: Vec::new(),
            cells: Vec::new(),
            counts: Vec::new(),
            reports: Vec::with_capacity(scans.len()),
            max_points: m,
            grid: self.grid,
        };
        let mut scratch = Vec::new();
        for (b, scan) in scans.iter().enumerate() {
            let report = self.push_scan(scan.borrow(), (b * h * w) as u32, &mut scratch, &mut out);
            out.reports.push(report);
        }
        Ok(out)
    }

    /// The cell `(i, j)` of a point, or `None` outside the range.
    pub fn cell(&self, x: f32, y: f32, z: f32) -> Option<(usize, usize)> {
        let c = &self.cfg;
        if !(z >= c.z_range_m[0] && z < c.z_range_m[1]) {
            return None;
        }
        let u = (f64::from(x) - f64::from(c.x_range_m[0])) / f64::from(c.pillar_size_m[0]);
        let v = (f64::from(y) - f64::from(c.y_range_m[0])) / f64::from(c.pillar_size_m[1]);
        let (h, w) = self.grid;
        // `!(a >= b)` is also true for NaN.
        if !(u >= 0.0 && u < h as f64 && v >= 0.0 && v < w as f64) {
            return None;
        }
        Some((
            (u.floor() as usize).min(h - 1),
            (v.floor() as usize).min(w - 1),
        ))
    }

    fn push_scan(
        &self,
        scan: &RadarScan,
        cell_offset: u32,
        scratch: &mut Vec<(u32, u32)>,
        out: &mut PillarBatch,
    ) -> PillarReport {
        let (xs, ys, zs, vs, rs) = (scan.x(), scan.y(), scan.z(), scan.v_r(), scan.rcs());
        let w = self.grid.1;
        let mut report = PillarReport {
            points: scan.len(),
            ..Default::default()
        };
        // (cell, point) for every kept point.
        scratch.clear();
        for p in 0..scan.len() {
            if !(xs[p].is_finite()
                && ys[p].is_finite()
                && zs[p].is_finite()
                && vs[p].is_finite()
                && rs[p].is_finite())
            {
                report.non_finite += 1;
                continue;
            }
            match self.cell(xs[p], ys[p], zs[p]) {
                Some((i, j)) => scratch.push(((i * w + j) as u32, p as u32)),
                None => report.out_of_range += 1,
            }
        }
        // By cell, then strongest first, then by index: a total order.
        scratch.sort_unstable_by(|a, b| {
            a.0.cmp(&b.0)
                .then_with(|| rs[b.1 as usize].total_cmp(&rs[a.1 as usize]))
                .then_with(|| a.1.cmp(&b.1))
        });
        // The runs of one cell: (start, len).
        let mut runs: Vec<(usize, usize)> = Vec::new();
        let mut start = 0;
        while start < scratch.len() {
            let cell = scratch[start].0;
            let mut end = start + 1;
            while end < scratch.len() && scratch[end].0 == cell {
                end += 1;
            }
            runs.push((start, end - start));
            start = end;
        }
        if runs.len() > self.cfg.max_pillars {
            // Keep the fullest pillars; then back to cell order.
            runs.sort_by(|a, b| b.1.cmp(&a.1).then(scratch[a.0].0.cmp(&scratch[b.0].0)));
            for &(_, len) in &runs[self.cfg.max_pillars..] {
                report.pillar_limit += len;
            }
            report.pillars_dropped = runs.len() - self.cfg.max_pillars;
            runs.truncate(self.cfg.max_pillars);
            runs.sort_by_key(|r| scratch[r.0].0);
        }
        let m = self.cfg.max_points_per_pillar;
        let (x0, y0) = (self.cfg.x_range_m[0], self.cfg.y_range_m[0]);
        let (dx, dy) = (self.cfg.pillar_size_m[0], self.cfg.pillar_size_m[1]);
        for &(start, len) in &runs {
            let kept = len.min(m);
            report.pillar_overflow += len - kept;
            report.kept += kept;
            let members = &scratch[start..start + kept];
            let cell = members[0].0 as usize;
            let (i, j) = (cell / w, cell % w);
            let centre = [x0 + (i as f32 + 0.5) * dx, y0 + (j as f32 + 0.5) * dy];
            let mut mean = [0f64; 3];
            for &(_, p) in members {
                let p = p as usize;
                mean[0] += f64::from(xs[p]);
                mean[1] += f64::from(ys[p]);
                mean[2] += f64::from(zs[p]);
            }
            let mean = mean.map(|s| (s / kept as f64) as f32);
            for &(_, p) in members {
                let p = p as usize;
                out.features.extend_from_slice(&[
                    xs[p],
                    ys[p],
                    zs[p],
                    vs[p],
                    rs[p],
                    xs[p] - mean[0],
                    ys[p] - mean[1],
                    zs[p] - mean[2],
                    xs[p] - centre[0],
                    ys[p] - centre[1],
                ]);
                out.mask.push(1.0);
            }
            let pad = m - kept;
            out.features
                .extend(std::iter::repeat_n(0.0, pad * POINT_FEATURES));
            out.mask.extend(std::iter::repeat_n(0.0, pad));
            out.cells.push(cell_offset + cell as u32);
            out.counts.push(kept as u32);
        }
        report.pillars = runs.len();
        debug_assert_eq!(
            report.points,
            report.kept
                + report.non_finite
                + report.out_of_range
                + report.pillar_overflow
                + report.pillar_limit
        );
        report
    }
}
