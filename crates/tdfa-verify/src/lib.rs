//! Geometric verification of a retrieved loop-closure candidate, usable
//! without the model (like `tdfa-radar`): the static points of a short
//! query window, brought into its newest scan's frame by the ego-motion
//! already estimated, registered against the candidate's built the same
//! way.
//!
//! 1. A coarse search that cannot miss a yaw or a lane offset: the query's
//!    points are turned by every yaw of a grid, dropped into BEV cells, and
//!    every offset of a grid is scored by the cells that land on the
//!    candidate's (dilated) occupancy.
//! 2. A robust refinement: point-to-point ICP on the ground plane, each
//!    query point paired with its nearest candidate point within a distance
//!    that shrinks over the iterations (a kiddo tree while it is wide,
//!    buckets of the inlier distance once it is not), the pose solved in
//!    closed form. The hypotheses run on an even sample of the query's
//!    points; the winner is refined on all of them.
//! 3. The fit: inlier share and residual RMS, and an information matrix
//!    from the final pairs in which a point on a line (a wall) constrains
//!    only the direction across it, so that a corridor or a single wall
//!    shows as a degenerate fit instead of a confident one.
//!
//! The relative pose is SE(2), the query's newest scan in the candidate's
//! newest scan's frame (`candidate_from_query`); z, roll and pitch are not
//! fixed by a radar's sparse points and are left at zero.
//!
//! ```
//! use tdfa_verify::{Points, Se2, VerifyConfig, verify};
//!
//! // Scattered static points, and the same seen 3.5 m to the left and 1 m
//! // on, turned 4 deg.
//! let spread = |i: usize, k: f64| ((i as f64 * k).sin() * 43_758.545).fract().abs();
//! let here: Vec<[f64; 2]> = (0..80)
//!     .map(|i| [10.0 + 30.0 * spread(i, 12.9898), -12.0 + 24.0 * spread(i, 78.233)])
//!     .collect();
//! let truth = Se2 { x: 1.0, y: 3.5, yaw: 4f64.to_radians() };
//! let seen: Vec<[f64; 2]> = here.iter().map(|p| truth.inverse().apply(*p)).collect();
//! let v = verify(&Points::new(seen), &Points::new(here), &VerifyConfig::default())?;
//! assert!(v.accepted);
//! assert!((v.relative_pose.x - 1.0).abs() < 0.01 && (v.relative_pose.y - 3.5).abs() < 0.01);
//! assert!((v.relative_pose.yaw - truth.yaw).abs() < 0.05f64.to_radians());
//! # Ok::<(), tdfa_verify::Error>(())
//! ```

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use tdfa_radar::RadarScan;

/// Everything that can go wrong.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Error {
    /// Too few usable points to register.
    #[error("the {which} has {points} usable points, verification needs at least {needed}")]
    TooFewPoints {
        /// "query" or "candidate".
        which: &'static str,
        /// Finite points it has.
        points: usize,
        /// The least that [`VerifyConfig::min_points`] asks for.
        needed: usize,
    },
    /// A window whose arrays disagree.
    #[error("a window of {scans} scans with {velocities} velocities")]
    Window {
        /// Scans given.
        scans: usize,
        /// Velocities given.
        velocities: usize,
    },
    /// A configuration value that cannot be used.
    #[error("verify config: {key} {reason}")]
    InvalidConfig {
        /// The key.
        key: &'static str,
        /// Why.
        reason: &'static str,
    },
}

/// `Result` with this crate's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// A rigid motion of the ground plane: `p' = R(yaw) p + (x, y)`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Se2 {
    /// Translation along x (m).
    pub x: f64,
    /// Translation along y (m).
    pub y: f64,
    /// Rotation about z (rad).
    pub yaw: f64,
}

impl Se2 {
    /// The motion applied to a point.
    pub fn apply(&self, p: [f64; 2]) -> [f64; 2] {
        let (s, c) = self.yaw.sin_cos();
        [c * p[0] - s * p[1] + self.x, s * p[0] + c * p[1] + self.y]
    }

    /// The motion as a function of a point, its sine and cosine taken
    /// once (for applying it to many points).
    fn applier(&self) -> impl Fn([f64; 2]) -> [f64; 2] + use<> {
        let (s, c) = self.yaw.sin_cos();
        let (x, y) = (self.x, self.y);
        move |p| [c * p[0] - s * p[1] + x, s * p[0] + c * p[1] + y]
    }

    /// The inverse motion.
    pub fn inverse(&self) -> Se2 {
        let (s, c) = self.yaw.sin_cos();
        Se2 {
            x: -(c * self.x + s * self.y),
            y: s * self.x - c * self.y,
            yaw: -self.yaw,
        }
    }

    /// `self` after `other`: `self.compose(other).apply(p) = self.apply(other.apply(p))`.
    pub fn compose(&self, other: &Se2) -> Se2 {
        let [x, y] = self.apply([other.x, other.y]);
        Se2 {
            x,
            y,
            yaw: wrap(self.yaw + other.yaw),
        }
    }
}

/// An angle in (-pi, pi].
fn wrap(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    let r = a.rem_euclid(t);
    if r > std::f64::consts::PI { r - t } else { r }
}

/// Points on the ground plane (x forward, y left, metres) in one frame.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Points {
    xy: Vec<[f64; 2]>,
}

impl Points {
    /// From coordinates; non-finite points are dropped.
    pub fn new(xy: Vec<[f64; 2]>) -> Self {
        let xy = xy
            .into_iter()
            .filter(|p| p[0].is_finite() && p[1].is_finite())
            .collect();
        Self { xy }
    }

    /// A scan's points (finite ones) projected on the ground plane.
    pub fn from_scan(scan: &RadarScan) -> Self {
        Self::from_window(&[scan], &[[0.0; 3]]).unwrap_or_default()
    }

    /// The points of a window of scans, oldest first, in the newest scan's
    /// frame: a static point at `p` in scan k lies at `p - d(k -> t)` in
    /// the newest, `d` the radar's displacement from k to t, the sum of
    /// each later scan's ego-velocity times the time step (the alignment's
    /// convention, DESIGN.md; a turn within the window is not modelled).
    /// `velocities` holds each scan's ego-velocity (radar frame, m/s).
    pub fn from_window(scans: &[&RadarScan], velocities: &[[f64; 3]]) -> Result<Self> {
        if scans.len() != velocities.len() {
            return Err(Error::Window {
                scans: scans.len(),
                velocities: velocities.len(),
            });
        }
        let n = scans.len();
        let mut xy = Vec::with_capacity(scans.iter().map(|s| s.len()).sum());
        for (k, scan) in scans.iter().enumerate() {
            let mut d = [0.0f64; 2];
            for j in k + 1..n {
                let dt = scans[j].timestamp_secs() - scans[j - 1].timestamp_secs();
                let dt = if dt.is_finite() { dt } else { 0.0 };
                d[0] += velocities[j][0] * dt;
                d[1] += velocities[j][1] * dt;
            }
            for (&x, &y) in scan.x().iter().zip(scan.y()) {
                let p = [f64::from(x) - d[0], f64::from(y) - d[1]];
                if p[0].is_finite() && p[1].is_finite() {
                    xy.push(p);
                }
            }
        }
        Ok(Self { xy })
    }

    /// The points.
    pub fn xy(&self) -> &[[f64; 2]] {
        &self.xy
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.xy.len()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.xy.is_empty()
    }
}

/// How a candidate is verified and when it is accepted. The acceptance
/// defaults (inlier distance 0.35 m, inlier share 0.5, RMS 0.2 m) trade
/// accepted revisits for wrong places, measured on the simulator's streets
/// (docs/benchmarks.md, "verify"): against the earlier 0.5 m / 0.26 m, the
/// revisits of the `demo` streets at seed 2024 went from 17 of 28 accepted
/// with 1 of 28 other-town places accepted to 10 of 28 with none, and an
/// untrained model's candidates in the one-block `tiny` town (which
/// repeats itself) from 447 closures accepted, 64 % within 5 m, to 293,
/// 77 % within 5 m. A deployment calibrates the score threshold above
/// them on its own validation split (`tdfa::closure::calibrate`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VerifyConfig {
    /// BEV cell of the coarse search (m).
    pub cell_m: f64,
    /// The coarse search covers offsets within this (m) on each axis.
    pub max_offset_m: f64,
    /// ... and yaws within this (rad) of zero.
    pub max_yaw_rad: f64,
    /// The yaw grid's step (rad).
    pub yaw_step_rad: f64,
    /// ICP starts from this many of the coarse search's best yaws.
    pub hypotheses: usize,
    /// The coarse search scores at most this many of the query's cells
    /// (evenly spread).
    pub coarse_cells: usize,
    /// ICP pairs at most this many of the query's points (evenly spread);
    /// the fit counts them all.
    pub icp_points: usize,
    /// ICP iterations at most.
    pub icp_iterations: usize,
    /// Pairs farther apart than this (m) are not used in the first ICP
    /// iteration; the bound shrinks by 0.7 an iteration to
    /// `inlier_distance_m`.
    pub icp_start_distance_m: f64,
    /// A query point within this distance (m) of its nearest candidate
    /// point after the fit is an inlier.
    pub inlier_distance_m: f64,
    /// Each side needs at least this many points.
    pub min_points: usize,
    /// Acceptance: the inlier share of the query's points at least this.
    pub min_inlier_ratio: f64,
    /// Acceptance: the inliers' RMS residual at most this (m).
    pub max_rmse_m: f64,
    /// Acceptance: the information matrix's translation block must have
    /// its smaller eigenvalue at least this fraction of its larger one
    /// (a single wall fixes only the offset across it).
    pub min_constraint_ratio: f64,
}

impl Default for VerifyConfig {
    fn default() -> Self {
        Self {
            cell_m: 1.0,
            max_offset_m: 8.0,
            max_yaw_rad: 30f64.to_radians(),
            yaw_step_rad: 3f64.to_radians(),
            hypotheses: 3,
            coarse_cells: 160,
            icp_points: 250,
            icp_iterations: 30,
            icp_start_distance_m: 2.0,
            inlier_distance_m: 0.35,
            min_points: 10,
            min_inlier_ratio: 0.5,
            max_rmse_m: 0.2,
            min_constraint_ratio: 0.05,
        }
    }
}

impl VerifyConfig {
    /// Checks the ranges.
    pub fn validate(&self) -> Result<()> {
        let bad = |key, reason| Err(Error::InvalidConfig { key, reason });
        let pos = |v: f64| v.is_finite() && v > 0.0;
        if !pos(self.cell_m) {
            return bad("cell_m", "must be positive");
        }
        if !(self.max_offset_m.is_finite() && self.max_offset_m >= 0.0) {
            return bad("max_offset_m", "must be finite and non-negative");
        }
        if !(self.max_yaw_rad.is_finite()
            && (0.0..=std::f64::consts::PI).contains(&self.max_yaw_rad))
        {
            return bad("max_yaw_rad", "must lie in [0, pi]");
        }
        if self.max_offset_m / self.cell_m > MAX_REACH_CELLS {
            return bad("max_offset_m", "must be at most 1000 cells of cell_m");
        }
        if !pos(self.yaw_step_rad) {
            return bad("yaw_step_rad", "must be positive");
        }
        if !pos(self.icp_start_distance_m) || !pos(self.inlier_distance_m) {
            return bad(
                "icp_start_distance_m",
                "and inlier_distance_m must be positive",
            );
        }
        if self.min_points < 3 {
            return bad("min_points", "must be at least 3");
        }
        if !(0.0..=1.0).contains(&self.min_inlier_ratio)
            || !(0.0..=1.0).contains(&self.min_constraint_ratio)
        {
            return bad(
                "min_inlier_ratio",
                "and min_constraint_ratio must lie in [0, 1]",
            );
        }
        if !pos(self.max_rmse_m) {
            return bad("max_rmse_m", "must be positive");
        }
        Ok(())
    }
}

/// The coarse search's reach at most, in cells.
const MAX_REACH_CELLS: f64 = 1000.0;

/// Why a candidate was rejected.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rejection {
    /// Too few of the query's points landed near the candidate's.
    LowOverlap,
    /// The inliers' residuals are too large.
    LargeResidual,
    /// The points fix the pose along one direction only (a wall, a
    /// corridor).
    Degenerate,
}

/// The outcome of [`verify`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Verification {
    /// The query's newest scan in the candidate's frame
    /// (`candidate_from_query`).
    pub relative_pose: Se2,
    /// Query points within [`VerifyConfig::inlier_distance_m`] of a
    /// candidate point after the fit.
    pub inliers: usize,
    /// `inliers` over the query's points.
    pub inlier_ratio: f64,
    /// The share of the candidate's points within the inlier distance of
    /// a moved query point: the overlap seen from the other side.
    pub candidate_inlier_ratio: f64,
    /// RMS distance of the inliers to their nearest candidate point (m).
    pub rmse_m: f64,
    /// Information matrix of (x, y, yaw) from the final pairs, in the
    /// residuals' units (1/m^2, 1/(m rad), 1/rad^2): each pair's Jacobian
    /// weighted by its candidate point's local structure (across the line
    /// only, for a point on a line) over the residual variance.
    pub information: [[f64; 3]; 3],
    /// The smaller eigenvalue of the information's translation block over
    /// the larger (0: unconstrained along one direction).
    pub constraint_ratio: f64,
    /// The share of the query's BEV cells on the candidate's occupancy at
    /// the coarse search's best yaw and offset.
    pub coarse_overlap: f64,
    /// ICP iterations run.
    pub iterations: usize,
    /// Whether the fit passes the configured thresholds.
    pub accepted: bool,
    /// Why not, when not.
    pub rejection: Option<Rejection>,
}

/// ICP iterations at most of the final refinement on every query point.
const REFINE_ITERATIONS: usize = 8;

/// Registers `query` against `candidate` and decides: the coarse search,
/// ICP from its best hypothesis, the fit and its information.
pub fn verify(query: &Points, candidate: &Points, cfg: &VerifyConfig) -> Result<Verification> {
    cfg.validate()?;
    for (which, p) in [("query", query), ("candidate", candidate)] {
        if p.len() < cfg.min_points {
            return Err(Error::TooFewPoints {
                which,
                points: p.len(),
                needed: cfg.min_points,
            });
        }
    }
    let reach = (cfg.max_offset_m / cfg.cell_m).round() as isize;
    let grid = Occupancy::new(candidate.xy(), cfg.cell_m, reach);
    let hypotheses = coarse_search(query.xy(), &grid, cfg);
    let near =
        Neighbours::new(candidate.xy(), cfg.inlier_distance_m).ok_or(Error::TooFewPoints {
            which: "candidate",
            points: candidate.len(),
            needed: cfg.min_points,
        })?;
    // ICP from the best hypothesis, and from the next ones while the fit
    // is not accepted (streets repeat: the best coarse overlap is not
    // always the right yaw); the fit with the most inliers wins. Each
    // hypothesis is scored on the ICP's sample, the winner on every point.
    let mut best: Option<(Se2, usize, usize, f64)> = None;
    let stride = query.len().div_ceil(cfg.icp_points.max(3)).max(1);
    let sample: Vec<[f64; 2]> = query.xy().iter().step_by(stride).copied().collect();
    for &(start, overlap) in hypotheses.iter().take(cfg.hypotheses.max(1)) {
        let (pose, iterations) = icp(&sample, candidate.xy(), &near, start, cfg);
        let (inliers, sum_sq) = residuals(&sample, &near, &pose, cfg.inlier_distance_m);
        let ratio = inliers as f64 / sample.len() as f64;
        let rmse = (sum_sq / inliers.max(1) as f64).sqrt();
        if best.as_ref().is_none_or(|b| inliers > b.2) {
            best = Some((pose, iterations, inliers, overlap));
        }
        if ratio >= cfg.min_inlier_ratio && rmse <= cfg.max_rmse_m {
            break;
        }
    }
    let Some((pose, iterations, _, coarse_overlap)) = best else {
        return Err(Error::InvalidConfig {
            key: "max_yaw_rad",
            reason: "gives no yaw to search",
        });
    };
    // The winner refined on every query point, from where it is: it has
    // converged on the sample, so a few iterations settle it.
    let settled = VerifyConfig {
        icp_start_distance_m: cfg.inlier_distance_m,
        icp_iterations: cfg.icp_iterations.min(REFINE_ITERATIONS),
        ..*cfg
    };
    let (pose, more) = if stride > 1 {
        icp(query.xy(), candidate.xy(), &near, pose, &settled)
    } else {
        (pose, 0)
    };
    let iterations = iterations + more;
    let fit = fit(query.xy(), candidate.xy(), &near, &pose, cfg);
    let candidate_inlier_ratio = overlap_back(query.xy(), candidate.xy(), &pose, cfg);
    let rejection = rejection(&fit, cfg);
    Ok(Verification {
        relative_pose: pose,
        inliers: fit.inliers,
        inlier_ratio: fit.inlier_ratio,
        candidate_inlier_ratio,
        rmse_m: fit.rmse_m,
        information: fit.information,
        constraint_ratio: fit.constraint_ratio,
        coarse_overlap,
        iterations,
        accepted: rejection.is_none(),
        rejection,
    })
}

/// The share of the candidate's points within the inlier distance of a
/// query point moved by `pose`.
fn overlap_back(query: &[[f64; 2]], candidate: &[[f64; 2]], pose: &Se2, cfg: &VerifyConfig) -> f64 {
    let moved = pose.applier();
    let moved: Vec<[f64; 2]> = query.iter().map(|&q| moved(q)).collect();
    // Only the nearest within the inlier distance: buckets, no tree.
    let Some(near) = Buckets::new(&moved, cfg.inlier_distance_m) else {
        return 0.0;
    };
    let hits = candidate
        .iter()
        .filter(|&&c| near.within(c, cfg.inlier_distance_m).is_some())
        .count();
    hits as f64 / candidate.len().max(1) as f64
}

/// Why a fit is not accepted, if it is not.
fn rejection(fit: &Fit, cfg: &VerifyConfig) -> Option<Rejection> {
    if fit.inlier_ratio < cfg.min_inlier_ratio {
        Some(Rejection::LowOverlap)
    } else if fit.rmse_m > cfg.max_rmse_m {
        Some(Rejection::LargeResidual)
    } else if fit.constraint_ratio < cfg.min_constraint_ratio {
        Some(Rejection::Degenerate)
    } else {
        None
    }
}

/// The candidate's BEV occupancy, dilated by one cell, over its extent
/// plus a border of twice the search's reach: a query cell is clamped into
/// the grid at least `reach` cells from its edge, so that every offset of
/// the search reads a cell of the grid (no bounds test in the inner loop)
/// and a clamped cell reads only the empty border.
struct Occupancy {
    origin: [f64; 2],
    cell: f64,
    size: [usize; 2],
    reach: isize,
    cells: Vec<u8>,
}

impl Occupancy {
    fn new(points: &[[f64; 2]], cell: f64, reach: isize) -> Self {
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for p in points {
            for k in 0..2 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        let pad = (2 * reach + 3) as f64 * cell;
        let origin = [lo[0] - pad, lo[1] - pad];
        // Bounded: a scan's extent is its range; a cell count from it is
        // capped so that a wild point cannot allocate without bound (the
        // cap keeps the border: clamped cells stay inside it).
        let cap = 4096 + 2 * (2 * reach.max(0) as usize + 3);
        let size =
            [0, 1].map(|k| (((hi[k] + pad - origin[k]) / cell).ceil() as usize + 1).min(cap));
        let mut cells = vec![0u8; size[0] * size[1]];
        let mut grid = Self {
            origin,
            cell,
            size,
            reach,
            cells: Vec::new(),
        };
        for p in points {
            let [i, j] = grid.cell_of(*p);
            for di in -1..=1 {
                for dj in -1..=1 {
                    let (a, b) = (i + di, j + dj);
                    if a >= 0 && b >= 0 && (a as usize) < size[0] && (b as usize) < size[1] {
                        cells[a as usize * size[1] + b as usize] = 1;
                    }
                }
            }
        }
        grid.cells = cells;
        grid
    }

    fn cell_of(&self, p: [f64; 2]) -> [isize; 2] {
        [
            ((p[0] - self.origin[0]) / self.cell).floor() as isize,
            ((p[1] - self.origin[1]) / self.cell).floor() as isize,
        ]
    }

    /// The linear index of the cell of `p`, clamped `reach` cells inside
    /// the grid's edge.
    fn index_of(&self, p: [f64; 2]) -> isize {
        let [i, j] = self.cell_of(p);
        let r = self.reach;
        let i = i.clamp(r, self.size[0] as isize - 1 - r);
        let j = j.clamp(r, self.size[1] as isize - 1 - r);
        i * self.size[1] as isize + j
    }

    /// How many of `cells` (from [`Occupancy::index_of`]) land on the
    /// occupancy when moved by (di, dj) cells, |di|, |dj| <= reach.
    fn score(&self, cells: &[isize], di: isize, dj: isize) -> usize {
        let off = di * self.size[1] as isize + dj;
        cells
            .iter()
            .map(|&c| usize::from(self.cells[(c + off) as usize]))
            .sum()
    }
}

/// The best (yaw, offset) of each yaw of the grid with its overlap share,
/// best first: offsets on a two-cell grid first, then the cells around the
/// best.
fn coarse_search(query: &[[f64; 2]], grid: &Occupancy, cfg: &VerifyConfig) -> Vec<(Se2, f64)> {
    let steps = (cfg.max_yaw_rad / cfg.yaw_step_rad).floor() as i64;
    let reach = grid.reach;
    let mut out: Vec<(Se2, f64)> = Vec::new();
    let mut cells: Vec<isize> = Vec::with_capacity(query.len());
    for s in -steps..=steps {
        let yaw = s as f64 * cfg.yaw_step_rad;
        let turn = Se2 {
            x: 0.0,
            y: 0.0,
            yaw,
        };
        cells.clear();
        let turn = turn.applier();
        cells.extend(query.iter().map(|p| grid.index_of(turn(*p))));
        cells.sort_unstable();
        cells.dedup();
        // At most `coarse_cells` of them, evenly spread: the score's
        // resolution is the cell, its cost the cells times the offsets.
        let stride = cells.len().div_ceil(cfg.coarse_cells.max(1)).max(1);
        if stride > 1 {
            let mut k = 0;
            cells.retain(|_| {
                k += 1;
                (k - 1) % stride == 0
            });
        }
        let mut here = (0usize, 0isize, 0isize);
        for di in (-reach..=reach).step_by(2) {
            for dj in (-reach..=reach).step_by(2) {
                let sc = grid.score(&cells, di, dj);
                if sc > here.0 {
                    here = (sc, di, dj);
                }
            }
        }
        let (_, ci, cj) = here;
        for di in (ci - 1).max(-reach)..=(ci + 1).min(reach) {
            for dj in (cj - 1).max(-reach)..=(cj + 1).min(reach) {
                let sc = grid.score(&cells, di, dj);
                if sc > here.0 {
                    here = (sc, di, dj);
                }
            }
        }
        let pose = Se2 {
            x: here.1 as f64 * cfg.cell_m,
            y: here.2 as f64 * cfg.cell_m,
            yaw,
        };
        out.push((pose, here.0 as f64 / cells.len().max(1) as f64));
    }
    out.sort_by(|a, b| b.1.total_cmp(&a.1));
    out
}

/// Point-to-point ICP from `start`: the pair distance bound shrinks
/// geometrically from `icp_start_distance_m` to `inlier_distance_m`, then
/// the iterations go on until the pose moves less than 1 mm (or
/// `icp_iterations`).
fn icp(
    query: &[[f64; 2]],
    candidate: &[[f64; 2]],
    near: &Neighbours,
    start: Se2,
    cfg: &VerifyConfig,
) -> (Se2, usize) {
    let mut pose = start;
    let mut bound = cfg.icp_start_distance_m.max(cfg.inlier_distance_m);
    let mut pairs: Vec<([f64; 2], [f64; 2])> = Vec::with_capacity(query.len());
    for it in 0..cfg.icp_iterations.max(1) {
        pairs.clear();
        let moved = pose.applier();
        for &q in query {
            if let Some((item, _)) = near.within(moved(q), bound) {
                pairs.push((q, candidate[item]));
            }
        }
        if pairs.len() < 3 {
            return (pose, it);
        }
        let next = align(&pairs);
        let moved = (next.x - pose.x).hypot(next.y - pose.y) + 10.0 * (next.yaw - pose.yaw).abs();
        pose = next;
        let settled = bound <= cfg.inlier_distance_m;
        bound = (0.7 * bound).max(cfg.inlier_distance_m);
        if settled && moved < 1e-3 {
            return (pose, it + 1);
        }
    }
    (pose, cfg.icp_iterations.max(1))
}

/// The least-squares rigid motion taking each pair's first point onto its
/// second (closed form: centroids and the 2 x 2 cross-covariance).
fn align(pairs: &[([f64; 2], [f64; 2])]) -> Se2 {
    let n = pairs.len() as f64;
    let (mut a, mut b) = ([0.0f64; 2], [0.0f64; 2]);
    for (p, q) in pairs {
        for k in 0..2 {
            a[k] += p[k] / n;
            b[k] += q[k] / n;
        }
    }
    let (mut sxx, mut sxy, mut syx, mut syy) = (0.0, 0.0, 0.0, 0.0);
    for (p, q) in pairs {
        let (px, py) = (p[0] - a[0], p[1] - a[1]);
        let (qx, qy) = (q[0] - b[0], q[1] - b[1]);
        sxx += px * qx;
        sxy += px * qy;
        syx += py * qx;
        syy += py * qy;
    }
    let yaw = (sxy - syx).atan2(sxx + syy);
    let (s, c) = yaw.sin_cos();
    Se2 {
        x: b[0] - (c * a[0] - s * a[1]),
        y: b[1] - (s * a[0] + c * a[1]),
        yaw,
    }
}

/// The candidate's points for nearest-neighbour queries: a kiddo tree for
/// the k nearest of a point (its local structure) and for the nearest
/// within a bound wider than the buckets' cell (the first ICP
/// iterations), and [`Buckets`] of the inlier distance for the nearest
/// within it (the settled ICP and the fit).
struct Neighbours {
    tree: ImmutableKdTree<f64, 2>,
    buckets: Buckets,
}

impl Neighbours {
    /// `None` for no points (or more than `u32` can count).
    fn new(points: &[[f64; 2]], bound: f64) -> Option<Self> {
        let buckets = Buckets::new(points, bound)?;
        let tree = ImmutableKdTree::<f64, 2>::new_from_slice(points).ok()?;
        Some(Self { tree, buckets })
    }

    /// The nearest point to `p` within `bound`, with its squared distance.
    fn within(&self, p: [f64; 2], bound: f64) -> Option<(usize, f64)> {
        if bound <= self.buckets.cell {
            return self.buckets.within(p, bound);
        }
        let nn = self
            .tree
            .query(&p)
            .nearest_one::<SquaredEuclidean<f64>>()
            .execute();
        (nn.distance <= bound * bound).then_some((nn.item as usize, nn.distance))
    }
}

/// Points bucketed on a square grid: the nearest within a bound no larger
/// than the cell reads the 3 x 3 cells around the point (about a quarter
/// of the tree's time at these point counts).
struct Buckets {
    origin: [f64; 2],
    cell: f64,
    size: [usize; 2],
    /// `items[start[c]..start[c + 1]]` are the points of cell `c`: each
    /// point's index and coordinates, cell by cell.
    start: Vec<u32>,
    items: Vec<(u32, [f64; 2])>,
}

impl Buckets {
    /// Cells of `cell` (wider when the points span more than 1024 of
    /// them); `None` for no points (or more than `u32` can count).
    fn new(points: &[[f64; 2]], cell: f64) -> Option<Self> {
        if points.is_empty() || u32::try_from(points.len()).is_err() {
            return None;
        }
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for p in points {
            for k in 0..2 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        let extent = (hi[0] - lo[0]).max(hi[1] - lo[1]);
        let cell = cell.max(extent / 1024.0);
        let size = [0, 1].map(|k| ((hi[k] - lo[k]) / cell).floor() as usize + 1);
        let cell_of = |p: &[f64; 2]| {
            let i = (((p[0] - lo[0]) / cell).floor() as usize).min(size[0] - 1);
            let j = (((p[1] - lo[1]) / cell).floor() as usize).min(size[1] - 1);
            i * size[1] + j
        };
        let mut start = vec![0u32; size[0] * size[1] + 1];
        for p in points {
            start[cell_of(p) + 1] += 1;
        }
        for c in 1..start.len() {
            start[c] += start[c - 1];
        }
        let mut fill = start.clone();
        let mut items = vec![(0u32, [0.0; 2]); points.len()];
        for (n, p) in points.iter().enumerate() {
            let c = cell_of(p);
            items[fill[c] as usize] = (n as u32, *p);
            fill[c] += 1;
        }
        Some(Self {
            origin: lo,
            cell,
            size,
            start,
            items,
        })
    }

    /// The nearest point to `p` within `bound` (at most the cell), with
    /// its squared distance.
    fn within(&self, p: [f64; 2], bound: f64) -> Option<(usize, f64)> {
        let b2 = bound.min(self.cell).powi(2);
        let fi = ((p[0] - self.origin[0]) / self.cell).floor();
        let fj = ((p[1] - self.origin[1]) / self.cell).floor();
        let (n0, n1) = (self.size[0] as f64, self.size[1] as f64);
        if !(fi >= -1.0 && fj >= -1.0 && fi <= n0 && fj <= n1) {
            return None;
        }
        let (i, j) = (fi as isize, fj as isize);
        let mut best: Option<(usize, f64)> = None;
        for a in (i - 1).max(0)..=(i + 1).min(self.size[0] as isize - 1) {
            for b in (j - 1).max(0)..=(j + 1).min(self.size[1] as isize - 1) {
                let c = a as usize * self.size[1] + b as usize;
                for &(n, q) in &self.items[self.start[c] as usize..self.start[c + 1] as usize] {
                    let d2 = (q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2);
                    if d2 <= b2 && best.is_none_or(|(_, e)| d2 < e) {
                        best = Some((n as usize, d2));
                    }
                }
            }
        }
        best
    }
}

/// Query points within `within` of their nearest candidate point after
/// `pose`, and the sum of their squared distances.
fn residuals(query: &[[f64; 2]], near: &Neighbours, pose: &Se2, within: f64) -> (usize, f64) {
    let mut n = 0;
    let mut sum = 0.0;
    let moved = pose.applier();
    for &q in query {
        if let Some((_, d2)) = near.within(moved(q), within) {
            n += 1;
            sum += d2;
        }
    }
    (n, sum)
}

struct Fit {
    inliers: usize,
    inlier_ratio: f64,
    rmse_m: f64,
    information: [[f64; 3]; 3],
    constraint_ratio: f64,
}

/// Inliers, their RMS, and the information: per pair `J^T W J` with `J`
/// the residual's Jacobian in (x, y, yaw) and `W` the candidate point's
/// local structure (`n n^T` across a line of its neighbours, the identity
/// where they spread both ways), over the residual variance.
fn fit(
    query: &[[f64; 2]],
    candidate: &[[f64; 2]],
    near: &Neighbours,
    pose: &Se2,
    cfg: &VerifyConfig,
) -> Fit {
    let (s, c) = pose.yaw.sin_cos();
    let moved = pose.applier();
    let mut sum_sq = 0.0;
    let mut h = [[0.0f64; 3]; 3];
    let mut inliers = 0usize;
    let neighbours = std::num::NonZeroUsize::new(6).unwrap_or(std::num::NonZeroUsize::MIN);
    let mut weights: Vec<Option<[[f64; 2]; 2]>> = vec![None; candidate.len()];
    for &q in query {
        let Some((item, d2)) = near.within(moved(q), cfg.inlier_distance_m) else {
            continue;
        };
        inliers += 1;
        sum_sq += d2;
        // Each candidate point's structure once, however many query
        // points pair with it.
        let w = *weights[item].get_or_insert_with(|| {
            let around = near
                .tree
                .query(&candidate[item])
                .nearest_n::<SquaredEuclidean<f64>>(neighbours)
                .execute();
            structure(around.iter().map(|r| candidate[r.item as usize]))
        });
        // d(R p + t)/d(x, y, yaw) = [I | dR/dyaw p].
        let dyaw = [-s * q[0] - c * q[1], c * q[0] - s * q[1]];
        let j = [[1.0, 0.0, dyaw[0]], [0.0, 1.0, dyaw[1]]];
        // h += J^T W J.
        for a in 0..3 {
            for b in 0..3 {
                let mut v = 0.0;
                for r in 0..2 {
                    for t in 0..2 {
                        v += j[r][a] * w[r][t] * j[t][b];
                    }
                }
                h[a][b] += v;
            }
        }
    }
    let rmse_m = if inliers > 0 {
        (sum_sq / inliers as f64).sqrt()
    } else {
        f64::INFINITY
    };
    // The residual variance, floored so that an exact fit of synthetic
    // points does not claim infinite certainty (1 cm).
    let var = rmse_m.max(0.01).powi(2);
    for row in &mut h {
        for v in row.iter_mut() {
            *v /= var;
        }
    }
    let (l_small, l_large) = eig2([[h[0][0], h[0][1]], [h[1][0], h[1][1]]]);
    Fit {
        inliers,
        inlier_ratio: inliers as f64 / query.len().max(1) as f64,
        rmse_m,
        information: h,
        constraint_ratio: if l_large > 0.0 {
            l_small / l_large
        } else {
            0.0
        },
    }
}

/// The weight of a pair whose candidate point has these neighbours: the
/// projection across their line when they lie on one (the smaller
/// eigenvalue of their scatter under a tenth of the larger), else the
/// identity.
fn structure(neighbours: impl Iterator<Item = [f64; 2]> + Clone) -> [[f64; 2]; 2] {
    let identity = [[1.0, 0.0], [0.0, 1.0]];
    let count = neighbours.clone().count();
    if count < 3 {
        return identity;
    }
    let n = count as f64;
    let mut m = [0.0f64; 2];
    for p in neighbours.clone() {
        m[0] += p[0] / n;
        m[1] += p[1] / n;
    }
    let mut cov = [[0.0f64; 2]; 2];
    for p in neighbours {
        let d = [p[0] - m[0], p[1] - m[1]];
        for a in 0..2 {
            for b in 0..2 {
                cov[a][b] += d[a] * d[b] / n;
            }
        }
    }
    let (small, large) = eig2(cov);
    if large.is_nan() || large <= 0.0 || small > 0.1 * large {
        return identity;
    }
    // The normal is the eigenvector of the smaller eigenvalue: orthogonal
    // to the first row (a, b) of `cov - small I`, so (-b, a); when that row
    // vanishes, `cov[0][0]` is the small eigenvalue and the normal is x.
    let (a, b) = (cov[0][0] - small, cov[0][1]);
    let len = a.hypot(b);
    let (nx, ny) = if len > 1e-12 {
        (-b / len, a / len)
    } else {
        (1.0, 0.0)
    };
    [[nx * nx, nx * ny], [nx * ny, ny * ny]]
}

/// Eigenvalues (smaller, larger) of a symmetric 2 x 2 matrix.
fn eig2(m: [[f64; 2]; 2]) -> (f64, f64) {
    let tr = m[0][0] + m[1][1];
    let det = m[0][0] * m[1][1] - m[0][1] * m[1][0];
    let disc = (tr * tr / 4.0 - det).max(0.0).sqrt();
    (tr / 2.0 - disc, tr / 2.0 + disc)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The buckets' nearest within a bound is the brute-force nearest, at
    /// bounds under and over the cell, inside and outside the points'
    /// extent.
    #[test]
    fn nearest_within_agrees_with_brute_force() {
        let spread = |i: usize, k: f64| ((i as f64 * k).sin() * 43_758.545).fract();
        let points: Vec<[f64; 2]> = (0..300)
            .map(|i| [40.0 * spread(i, 12.9898), 25.0 * spread(i, 78.233)])
            .collect();
        let near = Neighbours::new(&points, 0.5).expect("points");
        for k in 0..2000 {
            let p = [
                -45.0 + 90.0 * spread(k + 7, 3.1),
                -30.0 + 60.0 * spread(k + 7, 5.7),
            ];
            for bound in [0.2, 0.5, 1.7] {
                let brute = points
                    .iter()
                    .map(|q| (q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2))
                    .filter(|&d2| d2 <= bound * bound)
                    .min_by(f64::total_cmp);
                let got = near.within(p, bound).map(|(i, d2)| {
                    let q = points[i];
                    assert!((d2 - ((q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2))).abs() < 1e-9);
                    d2
                });
                assert_eq!(got, brute, "{p:?} within {bound}");
            }
        }
    }
}
