//! How well the trajectory-guided alignment (Sec. III-B) lines a window's
//! oldest frame up with its newest, measured against ground-truth poses:
//! what Table II's FA row changes in the model's input, without training.
//!
//! For each window, every static point `p` of the newest frame (the points
//! the BEV encoder sees, in the radar frame) is placed in the oldest frame
//! three ways and compared with where the poses put it: unaligned (`p`,
//! what a model without FA sums), by the alignment from the estimated
//! ego-velocities (`R(yaw) p + shift`, the shift as the warp applies it,
//! [`tdfa_align::Aligner::applied_shift`]), and by
//! the true translation without the rotation (the floor of a
//! translation-only warp such as the paper's). A window's residual is the
//! mean distance over its points; the summaries are over windows, and
//! apart over the turning ones, where a translation cannot line the
//! frames up.
//!
//! The poses are taken as the radar's: a lever arm between the posed body
//! and the radar shows as residual in turns.

use tdfa_data::Sequence;
use tdfa_verify::Se2;

use crate::closure::planar_pose;
use crate::inference::front_ends;
use crate::model::{MotionStatus, TdfaNet};
use crate::{Error, Result};

/// A window turns when the true heading changes by more than this over it.
pub const TURNING_DEG: f64 = 1.0;

/// Median and 95th percentile of per-window residuals (m).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct Residuals {
    /// Windows summarised.
    pub windows: usize,
    /// Their median (m).
    pub median_m: f64,
    /// Their 95th percentile (nearest rank, m).
    pub p95_m: f64,
}

impl Residuals {
    fn of(mut values: Vec<f64>) -> Self {
        values.sort_by(f64::total_cmp);
        let rank = |q: f64| {
            if values.is_empty() {
                f64::NAN
            } else {
                let i = ((q * values.len() as f64).ceil() as usize).clamp(1, values.len());
                values[i - 1]
            }
        };
        Self {
            windows: values.len(),
            median_m: rank(0.5),
            p95_m: rank(0.95),
        }
    }
}

/// The three placements' residuals over one set of windows.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct Placements {
    /// The older frame taken as it is (no alignment).
    pub unaligned: Residuals,
    /// The alignment from the estimated ego-velocities.
    pub aligned: Residuals,
    /// The true translation, no rotation.
    pub true_translation: Residuals,
}

/// One sequence's alignment check.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct AlignmentCheck {
    /// The sequence.
    pub sequence: String,
    /// Scans between the oldest frame of a window and its newest (K - 1).
    pub lag: usize,
    /// Windows skipped: a frame's ego-velocity estimate failed (the model
    /// then takes it as standing still) or the newest frame has no point.
    pub skipped: usize,
    /// Every scored window.
    pub all: Placements,
    /// The windows whose true heading changes by more than
    /// [`TURNING_DEG`].
    pub turning: Placements,
    /// The cell size of the model's grid along x and y (m), to read the
    /// residuals in cells.
    pub cell_m: [f64; 2],
}

/// The alignment check of `seq` (its `index` in the list the front ends'
/// seeds come from, as in evaluation) under `net`'s front end and
/// alignment. A model with one frame has nothing to align: an error.
pub fn alignment_check(
    net: &TdfaNet,
    seq: &Sequence,
    index: usize,
    seed: u64,
) -> Result<AlignmentCheck> {
    let cfg = net.config();
    let k = cfg.frames;
    if k < 2 {
        return Err(Error::Model(format!(
            "a model of {k} frame has no older frame to align"
        )));
    }
    if seq.poses.len() != seq.scans.len() {
        return Err(Error::Model(format!(
            "sequence {}: {} poses for {} scans",
            seq.info.name,
            seq.poses.len(),
            seq.scans.len()
        )));
    }
    let fronts = front_ends(net, seq, index, seed);
    let mut skipped = 0;
    // Per scored window: (turning, unaligned, aligned, true translation).
    let mut rows = Vec::new();
    for newest in k - 1..fronts.len() {
        let oldest = newest + 1 - k;
        let window = &fronts[oldest..=newest];
        let points = &window[k - 1].scan;
        if window.iter().any(|f| f.status == MotionStatus::Failed) || points.is_empty() {
            skipped += 1;
            continue;
        }
        let motions: Vec<_> = window.iter().map(|f| f.motion).collect();
        let offset = net.trajectory(&motions)?.offsets[0];
        // The translation as the warp applies it (whole cells with
        // `whole_cells`), in metres.
        let cells = net.aligner().applied_shift(&offset, 0);
        let cell_m = net.aligner().grid().cell_m;
        // Where the poses put the newest frame's points in the oldest
        // frame, and the two placements tried against it.
        let truth = planar_pose(&seq.poses[oldest])
            .inverse()
            .compose(&planar_pose(&seq.poses[newest]));
        let placements = [
            None,
            Some(Se2 {
                x: cells[0] * cell_m[0],
                y: cells[1] * cell_m[1],
                yaw: offset.yaw_rad,
            }),
            Some(Se2 { yaw: 0.0, ..truth }),
        ];
        let mut sums = [0.0; 3];
        for (&x, &y) in points.x().iter().zip(points.y()) {
            let p = [f64::from(x), f64::from(y)];
            let t = truth.apply(p);
            for (sum, placement) in sums.iter_mut().zip(&placements) {
                let q = placement.map_or(p, |m| m.apply(p));
                *sum += (q[0] - t[0]).hypot(q[1] - t[1]);
            }
        }
        let n = points.len() as f64;
        let turning = truth.yaw.abs().to_degrees() > TURNING_DEG;
        rows.push((turning, sums.map(|s| s / n)));
    }
    let placements = |keep: &dyn Fn(bool) -> bool| {
        let column = |c: usize| {
            Residuals::of(
                rows.iter()
                    .filter(|(t, _)| keep(*t))
                    .map(|(_, r)| r[c])
                    .collect(),
            )
        };
        Placements {
            unaligned: column(0),
            aligned: column(1),
            true_translation: column(2),
        }
    };
    let grid = cfg.grid();
    Ok(AlignmentCheck {
        sequence: seq.info.name.clone(),
        lag: k - 1,
        skipped,
        all: placements(&|_| true),
        turning: placements(&|t| t),
        cell_m: grid.cell_m,
    })
}
