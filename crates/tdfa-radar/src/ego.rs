//! Ego-velocity from one radar scan (paper Sec. III-A.1, eq. 1-3).
//!
//! A static point at unit direction `u` seen by a radar moving with velocity
//! `v_e` has range rate `v_r = -u . v_e` (eq. 1-2). RANSAC over minimal
//! samples finds the velocity that most points agree with; moving points are
//! its outliers. A least-squares refit on the inliers (eq. 3, by QR) and a
//! second inlier pass with the refined velocity give the result.
//!
//! When the directions do not span 3D (a radar with almost no elevation
//! spread), the velocity along the missing direction is unobservable: the
//! estimator then fits only the planar part, sets the rest to zero and says
//! so in [`Observability::Planar`], rather than return a wild `vz`.

use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::error::{Error, Result, bad_config};
use crate::linalg::{
    M3, V3, cross3, dot3, inverse_small, is_positive_definite, lstsq_qr, mat_vec3, solve_small,
    sym_eigen3,
};
use crate::random::{scan_rng, uniform_index};
use crate::scan::{RadarScan, usable_range};

/// How the least-squares refit on the inliers is solved.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum RefitMethod {
    /// Householder QR (faer): the numerically careful choice.
    #[default]
    Qr,
    /// The paper's normal equations `(P^T P)^-1 P^T v` (eq. 3): a little
    /// faster, squares the condition number.
    NormalEquations,
}

/// Standard deviations of a radar's angle errors, for the refit's
/// errors-in-variables correction ([`EgoVelocityConfig::angle_noise`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AngleNoise {
    /// Of the azimuth, about the radar's z axis (radians).
    pub azimuth_rad: f64,
    /// Of the elevation, from the radar's x-y plane (radians).
    pub elevation_rad: f64,
    /// How the two scale from point to point; `None`: the same for all.
    pub snr: Option<SnrScaling>,
    /// The range-rate noise (m/s) that the refit's weights assume besides
    /// what the angle noise adds: a point weighs `1 / (sigma_d^2 + f^2 s)`,
    /// with `f` its SNR factor and `s` the angle noise's Doppler variance
    /// at factor 1, `(v . du/daz)^2 sigma_az^2 + (v . du/del)^2
    /// sigma_el^2`, averaged over the inliers.
    pub doppler_mps: f64,
}

/// Angle noise that falls with the signal-to-noise ratio, as an array's
/// angle estimate does (standard deviation ~ `1 / sqrt(SNR)`): a point's
/// noise is [`AngleNoise`]'s times `10^(-(snr - reference_snr_db) / 20)`,
/// clamped to `factor_range`, with its SNR from the radar equation,
/// `snr = rcs + snr_at_1m_db - 40 log10(range / 1 m)` (the scan's RCS in
/// dBsm).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SnrScaling {
    /// The SNR (dB) of a 0 dBsm point at 1 m.
    pub snr_at_1m_db: f64,
    /// The SNR (dB) at which [`AngleNoise`]'s standard deviations hold.
    pub reference_snr_db: f64,
    /// The smallest and largest factor.
    pub factor_range: [f64; 2],
}

impl AngleNoise {
    /// The factor on the standard deviations of a point with this RCS
    /// (dBsm) at this range (m): 1 without SNR scaling.
    pub fn factor(&self, rcs_dbsm: f64, range_m: f64) -> f64 {
        match self.snr {
            None => 1.0,
            Some(s) => {
                let snr = rcs_dbsm + s.snr_at_1m_db - 40.0 * range_m.max(1e-3).log10();
                10f64
                    .powf(-(snr - s.reference_snr_db) / 20.0)
                    .clamp(s.factor_range[0], s.factor_range[1])
            }
        }
    }
}

/// Settings of the ego-velocity estimator. `Default` gives DESIGN.md's values.
#[derive(Debug, Clone, PartialEq)]
pub struct EgoVelocityConfig {
    /// A point is an inlier when `|v_r + u . v_e|` is below this (m/s).
    pub inlier_threshold_mps: f64,
    /// Wanted probability that at least one sample is outlier-free.
    pub success_probability: f64,
    /// The outlier ratio assumed before any hypothesis is scored; it sets
    /// the first iteration budget, which then adapts to the best inlier
    /// ratio seen so far.
    pub assumed_outlier_ratio: f64,
    /// Iterations run at least (guards against a lucky spurious consensus).
    pub min_iterations: usize,
    /// Iterations run at most, whatever the inlier ratio.
    pub max_iterations: usize,
    /// A consensus needs at least this many inliers (at least 3).
    pub min_inliers: usize,
    /// A consensus needs at least this fraction of the usable points.
    pub min_inlier_ratio: f64,
    /// Minimal samples whose direction matrix has `|det|` below this are
    /// skipped (the directions are unit vectors, so `|det| <= 1`).
    pub min_sample_det: f64,
    /// A direction is unobservable when its eigenvalue of the direction
    /// scatter `sum u u^T` is below this fraction of the largest. For the
    /// vertical this is about the mean squared elevation: 2e-3 is an RMS
    /// spread of about 2.3 deg, near the elevation accuracy of automotive
    /// radars, so below it the elevations are mostly noise. Measured here:
    /// aiMotive's radars (no elevation field of view) 2.5e-5 to 1.0e-3,
    /// View-of-Delft 7.8e-3, a uniform +-15 deg field of view about 3e-2.
    pub min_eigen_ratio: f64,
    /// A direction is also unobservable when the velocity's standard
    /// deviation along it would exceed this many times the Doppler noise's:
    /// the gain `1 / sqrt(lambda)` for the direction's (unnormalised) scatter
    /// eigenvalue `lambda`. It matters for scans of a few points.
    pub max_noise_gain: f64,
    /// In the planar case, the direction taken as unobservable when the
    /// points' own missing direction lies within
    /// [`Self::planar_snap_angle_rad`] of it: the velocity along it is
    /// reported as exactly zero. The radar's z axis by default (`vz = 0`).
    /// (The body's up axis in the radar frame looks tempting for a tilted
    /// mounting, but on aiMotive's radars it made the front and back
    /// estimates agree worse: their elevations are noise, and a non-zero
    /// radar `vz` turns that noise into Doppler error.)
    pub planar_unobservable_axis: [f64; 3],
    /// See [`Self::planar_unobservable_axis`]; beyond this angle the fit
    /// uses the plane the points span.
    pub planar_snap_angle_rad: f64,
    /// How the refit is solved.
    pub refit: RefitMethod,
    /// Refit and inlier passes at most (at least 1): each refits on the
    /// current inliers and re-selects them with the refined velocity,
    /// stopping early when the set no longer changes.
    pub refine_passes: usize,
    /// The radar's angle noise, when known: the refit then corrects the
    /// bias that noisy directions give least squares. An elevation error
    /// `e` moves a direction's x and z parts together (by `-sin(el) e` and
    /// `cos(el) e`), so the fitted `vz` picks up about
    /// `vx sigma_el^2 mean(sin el cos el) / var(sin el)`: on the simulated
    /// streets, where most of the scene lies above the radar, +0.035 m/s
    /// (median over the demo scans). The corrected refit solves
    /// `(P^T P - sum_i J_i Sigma J_i^T) v = -P^T v_d`, with `J_i` the
    /// direction's derivatives by azimuth and elevation (bias-compensated
    /// least squares, by the normal equations whatever
    /// [`Self::refit`] says). With it, the refit passes also select
    /// inliers with a threshold widened by each point's angle-induced
    /// Doppler error and weigh the points by their SNR
    /// ([`AngleNoise::snr`], [`AngleNoise::doppler_mps`]). Where the
    /// expected noise is more than half the scatter in some direction, the
    /// correction is not trusted: the weighted refit is solved without it
    /// ([`EgoVelocity::angle_noise_compensated`] says which).
    ///
    /// The noise has to be the sensor's: told 1 and 2 deg for every point
    /// of the simulated streets, whose noise is 0.3-3x that by SNR,
    /// the 3D share within 0.1 m/s fell from 76.1 % to 63.4 %; told the
    /// simulator's own model it rose to 90.1 %. On aiMotive's two radars,
    /// whose front-back disagreement is lateral noise rather than this
    /// bias, 0.3 deg of azimuth noise made 47 of 50 frames agree within
    /// 0.3 m/s instead of 48. `None` (the default): the plain refit.
    pub angle_noise: Option<AngleNoise>,
}

impl Default for EgoVelocityConfig {
    fn default() -> Self {
        Self {
            inlier_threshold_mps: 0.15,
            success_probability: 0.999,
            assumed_outlier_ratio: 0.4,
            min_iterations: 10,
            max_iterations: 200,
            min_inliers: 6,
            min_inlier_ratio: 0.2,
            min_sample_det: 1e-3,
            min_eigen_ratio: 2e-3,
            max_noise_gain: 10.0,
            planar_unobservable_axis: [0.0, 0.0, 1.0],
            planar_snap_angle_rad: 15f64.to_radians(),
            refit: RefitMethod::Qr,
            refine_passes: 4,
            angle_noise: None,
        }
    }
}

impl EgoVelocityConfig {
    /// Checks every value's range.
    pub fn validate(&self) -> Result<()> {
        let open01 = |v: f64| v > 0.0 && v < 1.0;
        if !(self.inlier_threshold_mps.is_finite() && self.inlier_threshold_mps > 0.0) {
            return bad_config("inlier_threshold_mps", "must be finite and positive");
        }
        if !open01(self.success_probability) {
            return bad_config("success_probability", "must be in (0, 1)");
        }
        if !(0.0..1.0).contains(&self.assumed_outlier_ratio) {
            return bad_config("assumed_outlier_ratio", "must be in [0, 1)");
        }
        if self.max_iterations == 0 {
            return bad_config("max_iterations", "must be at least 1");
        }
        if self.min_iterations > self.max_iterations {
            return bad_config("min_iterations", "must not exceed max_iterations");
        }
        if self.refine_passes == 0 {
            return bad_config("refine_passes", "must be at least 1");
        }
        if self.min_inliers < 3 {
            return bad_config("min_inliers", "must be at least 3");
        }
        if !(0.0..=1.0).contains(&self.min_inlier_ratio) {
            return bad_config("min_inlier_ratio", "must be in [0, 1]");
        }
        if !(self.min_sample_det >= 0.0 && self.min_sample_det < 1.0) {
            return bad_config("min_sample_det", "must be in [0, 1)");
        }
        if !open01(self.min_eigen_ratio) {
            return bad_config("min_eigen_ratio", "must be in (0, 1)");
        }
        if !(self.max_noise_gain.is_finite() && self.max_noise_gain > 0.0) {
            return bad_config("max_noise_gain", "must be finite and positive");
        }
        let n = self.planar_unobservable_axis;
        let len = dot3(n, n).sqrt();
        if !(len.is_finite() && len > 1e-9) {
            return bad_config(
                "planar_unobservable_axis",
                "must be a finite non-zero vector",
            );
        }
        if !(0.0..=std::f64::consts::FRAC_PI_2).contains(&self.planar_snap_angle_rad) {
            return bad_config("planar_snap_angle_rad", "must be in [0, pi/2]");
        }
        if let Some(n) = self.angle_noise {
            let ok = |v: f64| (0.0..0.5).contains(&v);
            if !(ok(n.azimuth_rad) && ok(n.elevation_rad)) {
                return bad_config(
                    "angle_noise",
                    "each standard deviation must be in [0, 0.5) rad",
                );
            }
            if !(n.doppler_mps.is_finite() && n.doppler_mps > 0.0) {
                return bad_config("angle_noise.doppler_mps", "must be finite and positive");
            }
            if let Some(snr) = n.snr {
                let [lo, hi] = snr.factor_range;
                if !(snr.snr_at_1m_db.is_finite()
                    && snr.reference_snr_db.is_finite()
                    && lo > 0.0
                    && lo <= hi
                    && hi.is_finite())
                {
                    return bad_config(
                        "angle_noise.snr",
                        "needs finite SNRs and 0 < factor_range[0] <= factor_range[1]",
                    );
                }
            }
        }
        Ok(())
    }

    /// Iterations needed so that a sample of `sample_size` points is all
    /// inliers with [`Self::success_probability`] when a fraction
    /// `inlier_ratio` of the points are inliers; clamped to
    /// `[min_iterations, max_iterations]`.
    pub fn iterations_for(&self, inlier_ratio: f64, sample_size: usize) -> usize {
        let all_in = inlier_ratio.clamp(0.0, 1.0).powi(sample_size as i32);
        let n = if all_in >= 1.0 - 1e-12 {
            1.0
        } else if all_in <= 0.0 {
            f64::INFINITY
        } else {
            ((1.0 - self.success_probability).ln() / (1.0 - all_in).ln()).ceil()
        };
        let n = if n.is_finite() {
            n as usize
        } else {
            self.max_iterations
        };
        n.clamp(self.min_iterations.max(1), self.max_iterations)
    }

    fn required_inliers(&self, valid: usize) -> usize {
        let by_ratio = (self.min_inlier_ratio * valid as f64).ceil() as usize;
        self.min_inliers.max(by_ratio)
    }
}

/// Which part of the ego-velocity the scan's geometry determines.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Observability {
    /// All three components.
    Full,
    /// Only the part in a plane: the component along `unobservable_axis`
    /// (a unit vector in the radar frame; `[0, 0, 1]` for a radar with no
    /// elevation spread) is not determined and is reported as zero.
    Planar {
        /// The direction along which the velocity is unknown.
        unobservable_axis: [f64; 3],
    },
}

/// An ego-velocity estimate with the evidence for it.
#[derive(Debug, Clone, PartialEq)]
pub struct EgoVelocity {
    /// The radar's velocity in its own frame (m/s).
    pub velocity: [f64; 3],
    /// Its covariance `sigma^2 (P^T P)^-1` over the refit's inliers (m^2/s^2);
    /// zero along an unobservable axis. With the angle-noise correction,
    /// `sigma^2 N^-1 P^T P N^-1` for the corrected `N`.
    pub covariance: [[f64; 3]; 3],
    /// Indices into the scan of the points consistent with `velocity`
    /// (residual under the threshold): the static points.
    pub inliers: Vec<usize>,
    /// `inliers.len()` over the usable points.
    pub inlier_ratio: f64,
    /// Root mean square Doppler residual of the inliers (m/s).
    pub residual_rms_mps: f64,
    /// RANSAC iterations run.
    pub iterations: usize,
    /// Minimal samples skipped as near-singular (counted in `iterations`).
    pub rejected_samples: usize,
    /// Condition number of the inliers' direction matrix `P` in 3D
    /// (`sqrt(lambda_max / lambda_min)` of `P^T P`; infinite when singular).
    pub condition_number: f64,
    /// Which components are determined.
    pub observability: Observability,
    /// Whether the refit corrected for [`EgoVelocityConfig::angle_noise`]
    /// (false when none is configured, or when the noise was too large
    /// against the inliers' scatter to trust the correction).
    pub angle_noise_compensated: bool,
    /// Points that were finite and not at zero range.
    pub valid_points: usize,
    /// Points skipped as non-finite or at zero range.
    pub ignored_points: usize,
}

impl EgoVelocity {
    /// Speed, the norm of `velocity` (m/s).
    pub fn speed_mps(&self) -> f64 {
        dot3(self.velocity, self.velocity).sqrt()
    }

    /// Predicted range rate of a static point at `(x, y, z)`.
    pub fn predicted_v_r(&self, x: f32, y: f32, z: f32) -> Option<f64> {
        unit_direction(x, y, z).map(|u| -dot3(u, self.velocity))
    }
}

/// The unit direction to a point (computed in f64), or `None` for a
/// non-finite or zero-range one.
pub(crate) fn unit_direction(x: f32, y: f32, z: f32) -> Option<V3> {
    let p = [f64::from(x), f64::from(y), f64::from(z)];
    let r = dot3(p, p).sqrt();
    (r.is_finite() && r >= f64::from(crate::scan::MIN_RANGE_M)).then(|| p.map(|c| c / r))
}

/// The usable points of a scan, as directions and range rates.
struct Prepared {
    /// Scan index of each usable point.
    index: Vec<u32>,
    /// Unit directions, one array per axis (f32 for the RANSAC loop).
    u: [Vec<f32>; 3],
    /// The same directions in f64, for the refit.
    u64: Vec<V3>,
    /// Range rates.
    d: Vec<f32>,
    /// `sum u u^T` over the usable points.
    scatter: M3,
    /// With angle noise (empty without): each point's squared SNR factor on
    /// the angle variances (1 without SNR scaling).
    angle_factor2: Vec<f64>,
    /// With angle noise: each point's direction derivatives by azimuth and
    /// by elevation.
    angle_dirs: Vec<(V3, V3)>,
    /// The angle variances `(sigma_az^2, sigma_el^2)` at factor 1.
    angle_base_var: [f64; 2],
    /// The range-rate variance the weights assume (0 without angle noise).
    doppler_var: f64,
}

impl Prepared {
    fn new(scan: &RadarScan, noise: Option<AngleNoise>) -> Self {
        let (xs, ys, zs, vs, rcs) = (scan.x(), scan.y(), scan.z(), scan.v_r(), scan.rcs());
        let n = scan.len();
        let mut index = Vec::with_capacity(n);
        let mut u64 = Vec::with_capacity(n);
        let mut u: [Vec<f32>; 3] = [
            Vec::with_capacity(n),
            Vec::with_capacity(n),
            Vec::with_capacity(n),
        ];
        let mut d = Vec::with_capacity(n);
        let with_noise = if noise.is_some() { n } else { 0 };
        let mut angle_factor2 = Vec::with_capacity(with_noise);
        let mut angle_dirs = Vec::with_capacity(with_noise);
        for i in 0..n {
            // The crate's one usability test, which also gives the range.
            let Ok(r) = usable_range(xs[i], ys[i], zs[i], vs[i], rcs[i]) else {
                continue;
            };
            let dir = [
                f64::from(xs[i]) / r,
                f64::from(ys[i]) / r,
                f64::from(zs[i]) / r,
            ];
            index.push(i as u32);
            for k in 0..3 {
                u[k].push(dir[k] as f32);
            }
            u64.push(dir);
            d.push(vs[i]);
            if let Some(noise) = noise {
                angle_factor2.push(noise.factor(f64::from(rcs[i]), r).powi(2));
                angle_dirs.push(angle_derivatives(dir));
            }
        }
        let mut scatter = [[0.0; 3]; 3];
        for dir in &u64 {
            for (k, row) in scatter.iter_mut().enumerate() {
                for (l, v) in row.iter_mut().enumerate() {
                    *v += dir[k] * dir[l];
                }
            }
        }
        Self {
            index,
            u,
            u64,
            d,
            scatter,
            angle_factor2,
            angle_dirs,
            angle_base_var: noise.map_or([0.0; 2], |n| {
                [n.azimuth_rad.powi(2), n.elevation_rad.powi(2)]
            }),
            doppler_var: noise.map_or(0.0, |n| n.doppler_mps.powi(2)),
        }
    }

    /// The range-rate variance that the angle noise gives usable point `j`
    /// at velocity `v` at SNR factor 1: `(v . du/daz)^2 sigma_az^2 +
    /// (v . du/del)^2 sigma_el^2`. Needs the angle noise.
    #[inline]
    fn unit_angle_spread(&self, j: usize, v: V3) -> f64 {
        let (by_az, by_el) = self.angle_dirs[j];
        let [va, ve] = self.angle_base_var;
        va * dot3(v, by_az).powi(2) + ve * dot3(v, by_el).powi(2)
    }

    /// [`Self::unit_angle_spread`] at the point's own SNR factor.
    #[inline]
    fn angle_spread(&self, j: usize, v: V3) -> f64 {
        self.angle_factor2[j] * self.unit_angle_spread(j, v)
    }

    /// The refit's weights on `set` at velocity `v`: each point's inverse
    /// range-rate variance `1 / (sigma_d^2 + f_j^2 s)`, with `f_j` its SNR
    /// factor and `s` the angle part at factor 1 averaged over the set. The
    /// point's own direction stays out of its weight: a weight that falls
    /// with the measured elevation is correlated with the elevation's error
    /// and biases the corrected fit (measured on synthetic scans at 10 m/s:
    /// -0.041 m/s in vz with per-point spreads, against +0.068 uncorrected).
    fn weights(&self, set: &[usize], v: V3) -> Vec<f64> {
        let mean = set
            .iter()
            .map(|&j| self.unit_angle_spread(j, v))
            .sum::<f64>()
            / set.len().max(1) as f64;
        set.iter()
            .map(|&j| 1.0 / (self.doppler_var + self.angle_factor2[j] * mean))
            .collect()
    }

    fn len(&self) -> usize {
        self.d.len()
    }

    /// Unit direction of usable point `j`.
    #[inline]
    fn direction(&self, j: usize) -> V3 {
        self.u64[j]
    }

    fn columns(&self) -> [&[f32]; 3] {
        [&self.u[0][..], &self.u[1][..], &self.u[2][..]]
    }

    /// Usable points whose residual under `v` is below `threshold`.
    #[inline(always)]
    fn inliers(&self, v: V3, threshold: f64) -> Vec<usize> {
        let t = threshold as f32;
        select(&self.columns(), &self.d, v.map(|c| c as f32), t * t)
    }

    /// Usable points whose residual under `v` is below the threshold
    /// widened by three standard deviations of the Doppler error that the
    /// angle noise gives at `v`: `t_j^2 = t^2 + 9 ((v . du/daz)^2
    /// sigma_az^2 + (v . du/del)^2 sigma_el^2)`. A fixed threshold keeps the
    /// points whose angle errors happened to be small, and the corrected
    /// refit, which expects all of them, then over-corrects (measured on
    /// synthetic scans at 10 m/s, 1 and 2 deg, before the weights: a vz
    /// bias of -0.10 m/s against +0.07 uncorrected and 0.00 with no cut).
    fn inliers_with_angle_noise(&self, v: V3, threshold: f64) -> Vec<usize> {
        (0..self.len())
            .filter(|&j| {
                let r = f64::from(self.d[j]) + dot3(self.u64[j], v);
                r * r < threshold * threshold + 9.0 * self.angle_spread(j, v)
            })
            .collect()
    }
}

/// A unit direction's derivatives by azimuth and by elevation,
/// `(-sin az cos el, cos az cos el, 0)` and `(-cos az sin el, -sin az sin
/// el, cos el)`, from its components (the elevation one is zero straight
/// up or down, where the azimuth is undefined).
#[inline]
fn angle_derivatives(u: V3) -> (V3, V3) {
    let h = (u[0] * u[0] + u[1] * u[1]).sqrt();
    let by_az = [-u[1], u[0], 0.0];
    let by_el = if h > 1e-12 {
        [-u[0] * u[2] / h, -u[1] * u[2] / h, h]
    } else {
        [0.0; 3]
    };
    (by_az, by_el)
}

/// The subspace in which the velocity is fitted: `axes[..dim]`.
#[derive(Debug, Clone, Copy)]
struct Basis {
    dim: usize,
    axes: [V3; 3],
    /// Along this the velocity is unobservable (planar case only).
    unobservable: V3,
}

impl Basis {
    const FULL: Basis = Basis {
        dim: 3,
        axes: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        unobservable: [0.0; 3],
    };

    /// The fit basis for directions with this scatter.
    fn from_scatter(scatter: &M3, points: usize, cfg: &EgoVelocityConfig) -> Result<Self> {
        let degenerate = |rank, eigen_ratio, noise_gain| Error::Degenerate {
            points,
            rank,
            eigen_ratio,
            noise_gain,
        };
        let (vals, vecs) = sym_eigen3(scatter).ok_or(degenerate(0, 0.0, f64::INFINITY))?;
        if vals[2].is_nan() || vals[2] <= 0.0 {
            return Err(degenerate(0, 0.0, f64::INFINITY));
        }
        let gain = |k: usize| 1.0 / vals[k].max(0.0).sqrt();
        let observable =
            |k: usize| vals[k] / vals[2] >= cfg.min_eigen_ratio && gain(k) <= cfg.max_noise_gain;
        if !observable(2) {
            return Err(degenerate(0, 1.0, gain(2)));
        }
        if !observable(1) {
            return Err(degenerate(1, vals[1] / vals[2], gain(1)));
        }
        if observable(0) {
            return Ok(Self::FULL);
        }
        let missing = vecs[0];
        let prior = cfg.planar_unobservable_axis;
        let prior_len = dot3(prior, prior).sqrt();
        let prior = prior.map(|c| c / prior_len);
        if dot3(missing, prior).abs() >= cfg.planar_snap_angle_rad.cos() {
            // Snap: a flat radar's missing direction is (about) its z axis,
            // and `vz = 0` is what a user expects to read there.
            return Ok(Self::planar_orthogonal_to(prior));
        }
        Ok(Self {
            dim: 2,
            axes: [vecs[2], vecs[1], missing],
            unobservable: missing,
        })
    }

    /// The plane orthogonal to the unit vector `n`; for `n = e_z` exactly
    /// the x and y axes.
    fn planar_orthogonal_to(n: V3) -> Self {
        // Gram-Schmidt from whichever axis is least aligned with n.
        let pick = if n[0].abs() < 0.9 {
            [1.0, 0.0, 0.0]
        } else {
            [0.0, 1.0, 0.0]
        };
        let along = dot3(pick, n);
        let a = [0, 1, 2].map(|k| pick[k] - along * n[k]);
        let a_len = dot3(a, a).sqrt();
        let a = a.map(|c| c / a_len);
        let b = cross3(n, a);
        Self {
            dim: 2,
            axes: [a, b, n],
            unobservable: n,
        }
    }

    fn project<const D: usize>(&self, u: V3) -> [f64; D] {
        let mut w = [0.0; D];
        for (k, v) in w.iter_mut().enumerate() {
            *v = dot3(self.axes[k], u);
        }
        w
    }

    fn velocity<const D: usize>(&self, w: [f64; D]) -> V3 {
        let mut v = [0.0; 3];
        for (k, wk) in w.iter().enumerate() {
            for (c, vc) in v.iter_mut().enumerate() {
                *vc += wk * self.axes[k][c];
            }
        }
        v
    }

    fn observability(&self) -> Observability {
        if self.dim == 3 {
            Observability::Full
        } else {
            Observability::Planar {
                unobservable_axis: self.unobservable,
            }
        }
    }
}

/// The best RANSAC hypothesis.
struct Hypothesis {
    velocity: V3,
    inliers: usize,
    iterations: usize,
    rejected: usize,
}

/// Lane count of the scoring loop: wide enough for AVX2's eight f32 lanes.
const LANES: usize = 8;

/// Inlier count and MSAC cost `sum min(r^2, t^2)` of hypothesis `w`, with
/// the residual `r_i = d_i + sum_k c_k[i] w_k`. Written over fixed-size
/// lanes so that the compiler vectorises it without bounds checks (a plain
/// float sum must stay sequential).
#[inline(always)]
fn score<const D: usize>(c: &[&[f32]; D], d: &[f32], w: [f32; D], t2: f32) -> (usize, f32) {
    let n = d.len();
    let full = n - n % LANES;
    let mut count = [0u32; LANES];
    let mut cost = [0f32; LANES];
    for base in (0..full).step_by(LANES) {
        let dl: &[f32; LANES] = lane(d, base);
        let cl: [&[f32; LANES]; D] = std::array::from_fn(|k| lane(c[k], base));
        for l in 0..LANES {
            let mut r = dl[l];
            for k in 0..D {
                r += cl[k][l] * w[k];
            }
            let r2 = r * r;
            count[l] += u32::from(r2 < t2);
            // Not `f32::min`: its NaN rule costs two more instructions a lane.
            cost[l] += if r2 < t2 { r2 } else { t2 };
        }
    }
    let mut total = count.iter().sum::<u32>() as usize;
    let mut total_cost = cost.iter().sum::<f32>();
    for j in full..n {
        let r2 = residual_f32(c, d, w, j).powi(2);
        total += usize::from(r2 < t2);
        total_cost += if r2 < t2 { r2 } else { t2 };
    }
    (total, total_cost)
}

/// Indices of the points whose squared residual under `w` is below `t2`.
#[inline(always)]
fn select<const D: usize>(c: &[&[f32]; D], d: &[f32], w: [f32; D], t2: f32) -> Vec<usize> {
    let n = d.len();
    let full = n - n % LANES;
    let mut out = vec![0usize; n];
    let mut len = 0;
    for base in (0..full).step_by(LANES) {
        let dl: &[f32; LANES] = lane(d, base);
        let cl: [&[f32; LANES]; D] = std::array::from_fn(|k| lane(c[k], base));
        let mut keep = [false; LANES];
        for l in 0..LANES {
            let mut r = dl[l];
            for k in 0..D {
                r += cl[k][l] * w[k];
            }
            keep[l] = r * r < t2;
        }
        // Branch-free compaction: write every index, advance past the kept.
        for (l, &k) in keep.iter().enumerate() {
            out[len] = base + l;
            len += usize::from(k);
        }
    }
    for j in full..n {
        out[len] = j;
        len += usize::from(residual_f32(c, d, w, j).powi(2) < t2);
    }
    out.truncate(len);
    out
}

#[inline(always)]
fn lane(v: &[f32], base: usize) -> &[f32; LANES] {
    v[base..base + LANES]
        .try_into()
        .unwrap_or_else(|_| unreachable!("base + LANES <= len by construction"))
}

#[inline(always)]
fn residual_f32<const D: usize>(c: &[&[f32]; D], d: &[f32], w: [f32; D], j: usize) -> f32 {
    let mut r = d[j];
    for k in 0..D {
        r += c[k][j] * w[k];
    }
    r
}

/// RANSAC over minimal samples of `D` points in the coordinates `c`.
#[inline(always)]
fn ransac<const D: usize>(
    c: &[&[f32]; D],
    d: &[f32],
    basis: &Basis,
    cfg: &EgoVelocityConfig,
    rng: &mut ChaCha8Rng,
) -> Option<Hypothesis> {
    let n = d.len();
    if n < D {
        return None;
    }
    let t = cfg.inlier_threshold_mps as f32;
    let t2 = t * t;
    let mut budget = cfg.iterations_for(1.0 - cfg.assumed_outlier_ratio, D);
    let mut best: Option<(f32, usize, [f64; D])> = None;
    let mut iterations = 0;
    let mut rejected = 0;
    while iterations < budget {
        iterations += 1;
        let mut sample = [0usize; D];
        for s in 0..D {
            // Distinct indices by rejection: D is 2 or 3 and n >= D.
            loop {
                let j = uniform_index(rng, n);
                if !sample[..s].contains(&j) {
                    sample[s] = j;
                    break;
                }
            }
        }
        let mut a = [[0.0; D]; D];
        let mut b = [0.0; D];
        for (r, &j) in sample.iter().enumerate() {
            for k in 0..D {
                a[r][k] = f64::from(c[k][j]);
            }
            // eq. (2) for the sample: u_j . v_e = -v_r,j
            b[r] = -f64::from(d[j]);
        }
        let Some((w, _)) = solve_small(a, b).filter(|&(_, det)| det >= cfg.min_sample_det) else {
            rejected += 1;
            continue;
        };
        let wf = w.map(|v| v as f32);
        let (count, cost) = score(c, d, wf, t2);
        if best.is_none_or(|(best_cost, _, _)| cost < best_cost) {
            best = Some((cost, count, w));
            budget = cfg.iterations_for(count as f64 / n as f64, D);
        }
    }
    best.map(|(_, inliers, w)| Hypothesis {
        velocity: basis.velocity(w),
        inliers,
        iterations,
        rejected,
    })
}

/// The RANSAC ego-velocity estimator with its configuration.
///
/// ```
/// use tdfa_radar::{EgoVelocityEstimator, RadarPoint, RadarScan, scan_rng};
///
/// // A radar moving forward at 5 m/s sees static points closing in.
/// let v_e = [5.0, 0.0, 0.0];
/// let points: Vec<RadarPoint> = (0..60)
///     .map(|i| {
///         let az = -0.9 + 0.03 * i as f32;
///         let el = 0.2 * ((i % 7) as f32 / 3.0 - 1.0);
///         let (x, y, z) = (20.0 * az.cos() * el.cos(), 20.0 * az.sin() * el.cos(), 20.0 * el.sin());
///         let v_r = -(x * v_e[0] as f32) / 20.0;
///         RadarPoint { x, y, z, v_r, rcs: 1.0 }
///     })
///     .collect();
/// let scan = RadarScan::from_points(&points, 0.0);
/// let estimator = EgoVelocityEstimator::new(Default::default())?;
/// let est = estimator.estimate(&scan, &mut scan_rng(42, 0))?;
/// assert!((est.velocity[0] - 5.0).abs() < 1e-3);
/// assert_eq!(est.inliers.len(), 60);
/// # Ok::<(), tdfa_radar::Error>(())
/// ```
#[derive(Debug, Clone, Default)]
pub struct EgoVelocityEstimator {
    config: EgoVelocityConfig,
}

impl EgoVelocityEstimator {
    /// An estimator with a checked configuration.
    pub fn new(config: EgoVelocityConfig) -> Result<Self> {
        config.validate()?;
        Ok(Self { config })
    }

    /// The configuration.
    pub fn config(&self) -> &EgoVelocityConfig {
        &self.config
    }

    /// Estimates the radar's ego-velocity from one scan. Points with a
    /// non-finite field or at zero range are skipped and counted in
    /// [`EgoVelocity::ignored_points`]; indices in the result refer to the
    /// scan as given.
    pub fn estimate(&self, scan: &RadarScan, rng: &mut ChaCha8Rng) -> Result<EgoVelocity> {
        // Run with the best instruction set the processor has (AVX2 and FMA
        // on these machines; a build may only assume SSE2): the scoring and
        // selection loops are written to vectorise, and everything they
        // need is inlined into this call.
        struct Op<'a> {
            estimator: &'a EgoVelocityEstimator,
            scan: &'a RadarScan,
            rng: &'a mut ChaCha8Rng,
        }
        impl pulp::WithSimd for Op<'_> {
            type Output = Result<EgoVelocity>;
            #[inline(always)]
            fn with_simd<S: pulp::Simd>(self, _: S) -> Self::Output {
                self.estimator.estimate_impl(self.scan, self.rng)
            }
        }
        pulp::Arch::new().dispatch(Op {
            estimator: self,
            scan,
            rng,
        })
    }

    #[inline(always)]
    fn estimate_impl(&self, scan: &RadarScan, rng: &mut ChaCha8Rng) -> Result<EgoVelocity> {
        let cfg = &self.config;
        let prep = Prepared::new(scan, cfg.angle_noise);
        let valid = prep.len();
        let ignored = scan.len() - valid;
        let required = cfg.required_inliers(valid);
        if valid < cfg.min_inliers {
            return Err(Error::TooFewPoints {
                total: scan.len(),
                valid,
                ignored,
                required: cfg.min_inliers,
            });
        }

        // Choose the model from the geometry of all usable points.
        let basis = Basis::from_scatter(&prep.scatter, valid, cfg)?;
        let hyp = if basis.dim == 3 {
            ransac::<3>(&prep.columns(), &prep.d, &basis, cfg, rng)
        } else {
            let proj: [Vec<f32>; 2] = [0, 1].map(|k| {
                (0..valid)
                    .map(|j| dot3(basis.axes[k], prep.direction(j)) as f32)
                    .collect()
            });
            ransac::<2>(&[&proj[0][..], &proj[1][..]], &prep.d, &basis, cfg, rng)
        };
        let no_consensus = |best_inliers, iterations| Error::NoConsensus {
            valid,
            best_inliers,
            required,
            iterations,
        };
        let Some(hyp) = hyp else {
            return Err(no_consensus(0, cfg.max_iterations));
        };
        if hyp.inliers < required {
            return Err(no_consensus(hyp.inliers, hyp.iterations));
        }

        // Refit on the consensus set (its own geometry picks the basis), then
        // re-select the inliers with the refined velocity; repeat while the
        // set changes. The set a noisy minimal-sample hypothesis selects is
        // biased towards that hypothesis, and one pass keeps some of the
        // bias (measured: the mean normalised squared error was 1.4, the
        // reported variance 40 % too small; it is 0.99 with the passes).
        // Intermediate passes solve the normal equations (a 3 x 3 system);
        // the configured method solves the final one (with angle noise, the
        // normal equations throughout).
        let thr = cfg.inlier_threshold_mps;
        let select = |v: V3| match cfg.angle_noise {
            Some(_) => prep.inliers_with_angle_noise(v, thr),
            None => prep.inliers(v, thr),
        };
        let mut set = select(hyp.velocity);
        let mut passes = 0;
        // With angle noise, each pass weighs the points by their variance at
        // the previous pass's velocity.
        // The weights come back with the fit, so that the final residuals
        // reuse them when the set did not change.
        let fit_on = |set: &[usize], at: V3| -> Result<Fit> {
            let weights = match cfg.angle_noise {
                Some(_) => prep.weights(set, at),
                None => Vec::new(),
            };
            let moments = moments_of(&prep, set, cfg.angle_noise.map(|_| weights.as_slice()));
            let basis = Basis::from_scatter(&moments.scatter, set.len(), cfg)?;
            let fit = if basis.dim == 3 {
                refit_normal::<3>(&moments, &basis)
            } else {
                refit_normal::<2>(&moments, &basis)
            };
            let (velocity, unscaled_cov, compensated) = fit.ok_or(Error::Degenerate {
                points: set.len(),
                rank: basis.dim - 1,
                eigen_ratio: 0.0,
                noise_gain: f64::INFINITY,
            })?;
            Ok(Fit {
                velocity,
                unscaled_cov,
                basis,
                moments,
                compensated,
                weights,
            })
        };
        let mut at = hyp.velocity;
        let (fit, mut selected) = loop {
            passes += 1;
            let fit = fit_on(&set, at)?;
            let next = select(fit.velocity);
            if next == set || passes >= cfg.refine_passes || next.len() < required {
                break (fit, next);
            }
            set = next;
            at = fit.velocity;
        };
        let Fit {
            mut velocity,
            unscaled_cov,
            basis: fit_basis,
            moments: final_moments,
            compensated,
            weights: fit_weights,
        } = fit;
        // The weighted, corrected refit is defined on the normal equations;
        // QR would undo it.
        if cfg.refit == RefitMethod::Qr && cfg.angle_noise.is_none() && selected.len() >= required {
            let qr = if fit_basis.dim == 3 {
                refit_qr::<3>(&prep, &set, &fit_basis)
            } else {
                refit_qr::<2>(&prep, &set, &fit_basis)
            };
            // A QR failure where the normal equations succeeded cannot come
            // from geometry that passed the observability gate; keep the
            // normal-equation solution then.
            if let Some(v) = qr {
                velocity = v;
                selected = select(velocity);
            }
        }
        if selected.len() < required {
            return Err(no_consensus(selected.len(), hyp.iterations));
        }
        // Empty without angle noise; the last pass's when its set is final.
        let weights = match cfg.angle_noise {
            Some(_) if selected != set => prep.weights(&selected, at),
            _ => fit_weights,
        };
        let (mut rss, mut weighted_rss) = (0.0, 0.0);
        for (k, &j) in selected.iter().enumerate() {
            let r = residual(&prep, j, velocity);
            rss += r * r;
            if let Some(w) = weights.get(k) {
                weighted_rss += w * r * r;
            }
        }
        let final_scatter = if selected == set {
            final_moments.scatter
        } else {
            moments_of(&prep, &selected, None).scatter
        };
        let inliers: Vec<usize> = selected.iter().map(|&j| prep.index[j] as usize).collect();
        let m = inliers.len();
        let dof = fit_basis.dim;
        // Weighted, the unscaled covariance is in units of the assumed
        // variances and the factor is the reduced chi-square.
        let fit_rss = if weights.is_empty() {
            rss
        } else {
            weighted_rss
        };
        let sigma2 = if m > dof {
            fit_rss / (m - dof) as f64
        } else {
            0.0
        };
        let covariance = scale3(&unscaled_cov, sigma2);
        let condition_number = match sym_eigen3(&final_scatter) {
            Some((vals, _)) if vals[0] > 0.0 => (vals[2] / vals[0]).sqrt(),
            _ => f64::INFINITY,
        };
        Ok(EgoVelocity {
            velocity,
            covariance,
            inlier_ratio: m as f64 / valid as f64,
            residual_rms_mps: (rss / m as f64).sqrt(),
            inliers,
            iterations: hyp.iterations,
            rejected_samples: hyp.rejected,
            condition_number,
            observability: fit_basis.observability(),
            angle_noise_compensated: compensated,
            valid_points: valid,
            ignored_points: ignored,
        })
    }

    /// Estimates every scan, in parallel with rayon. Scan `i` uses
    /// [`scan_rng`]`(seed, i)`, so the results equal sequential calls of
    /// [`Self::estimate`] with those generators, whatever the thread count.
    pub fn estimate_batch(&self, scans: &[RadarScan], seed: u64) -> Vec<Result<EgoVelocity>> {
        scans
            .par_iter()
            .enumerate()
            .map(|(i, scan)| self.estimate(scan, &mut scan_rng(seed, i)))
            .collect()
    }
}

/// One refit pass on a set: the velocity, its unscaled covariance, the
/// basis it was fitted in, the set's moments, whether the angle-noise
/// correction applied, and the weights used (empty without angle noise).
struct Fit {
    velocity: V3,
    unscaled_cov: M3,
    basis: Basis,
    moments: Moments,
    compensated: bool,
    weights: Vec<f64>,
}

/// Sums over a set of usable points that the refit needs: the direction
/// scatter `S = sum u u^T` (= `P^T P` of eq. 3) and `g = -sum u v_r`
/// (= `-P^T v_d`), in one pass; with angle noise also their weighted
/// versions and the weighted expected noise scatter `C = sum w J Sigma J^T`.
#[derive(Debug, Clone, Copy)]
struct Moments {
    scatter: M3,
    g: V3,
    /// `None` without angle noise.
    weighted: Option<Weighted>,
}

/// The weighted sums of [`Moments`].
#[derive(Debug, Clone, Copy)]
struct Weighted {
    scatter: M3,
    g: V3,
    angle: M3,
}

/// The moments of `set`; with `weights` (one a point of `set`, from
/// [`Prepared::weights`]), also the weighted ones.
#[inline(always)]
fn moments_of(prep: &Prepared, set: &[usize], weights: Option<&[f64]>) -> Moments {
    let mut m = Moments {
        scatter: [[0.0; 3]; 3],
        g: [0.0; 3],
        weighted: None,
    };
    let mut w = Weighted {
        scatter: [[0.0; 3]; 3],
        g: [0.0; 3],
        angle: [[0.0; 3]; 3],
    };
    for (i, &j) in set.iter().enumerate() {
        let u = prep.u64[j];
        let d = f64::from(prep.d[j]);
        for k in 0..3 {
            m.g[k] -= u[k] * d;
            for l in k..3 {
                m.scatter[k][l] += u[k] * u[l];
            }
        }
        if let Some(&wj) = weights.and_then(|w| w.get(i)) {
            let (by_az, by_el) = prep.angle_dirs[j];
            let [va, ve] = prep.angle_base_var.map(|b| b * prep.angle_factor2[j]);
            for k in 0..3 {
                w.g[k] -= wj * u[k] * d;
                for l in k..3 {
                    w.scatter[k][l] += wj * u[k] * u[l];
                    w.angle[k][l] += wj * (va * by_az[k] * by_az[l] + ve * by_el[k] * by_el[l]);
                }
            }
        }
    }
    for k in 0..3 {
        for l in 0..k {
            m.scatter[k][l] = m.scatter[l][k];
            w.scatter[k][l] = w.scatter[l][k];
            w.angle[k][l] = w.angle[l][k];
        }
    }
    if weights.is_some() {
        m.weighted = Some(w);
    }
    m
}

/// The Doppler residual `v_r + u . v_e` of usable point `j`.
fn residual(prep: &Prepared, j: usize, v: V3) -> f64 {
    f64::from(prep.d[j]) + dot3(prep.direction(j), v)
}

fn scale3(m: &M3, s: f64) -> M3 {
    m.map(|row| row.map(|v| v * s))
}

/// `B^T M B` for a symmetric `M` in the radar frame.
fn in_basis<const D: usize>(m: &M3, basis: &Basis) -> [[f64; D]; D] {
    let mut out = [[0.0; D]; D];
    for k in 0..D {
        let mk = mat_vec3(m, basis.axes[k]);
        for l in 0..D {
            out[l][k] = dot3(basis.axes[l], mk);
        }
    }
    out
}

/// Least squares by the normal equations (eq. 3: `A^T A = B^T S B` and
/// `A^T b = B^T g`, since `A = P B`); with angle noise weighted, and
/// corrected for it where the correction can be trusted. Returns the
/// velocity in the radar frame, its unscaled covariance in the radar frame
/// (`B (A^T A)^-1 B^T`, or the sandwich `N^-1 A^T A N^-1` with the
/// corrected `N`) and whether it was corrected.
fn refit_normal<const D: usize>(moments: &Moments, basis: &Basis) -> Option<(V3, M3, bool)> {
    let (scatter, g) = match &moments.weighted {
        Some(w) => (&w.scatter, w.g),
        None => (&moments.scatter, moments.g),
    };
    let normal = in_basis::<D>(scatter, basis);
    let mut atb = [0.0; D];
    for (k, v) in atb.iter_mut().enumerate() {
        *v = dot3(basis.axes[k], g);
    }
    let corrected = moments.weighted.and_then(|w| {
        let noise = in_basis::<D>(&w.angle, basis);
        let minus = |f: f64| {
            let mut m = normal;
            for (row, nrow) in m.iter_mut().zip(&noise) {
                for (v, n) in row.iter_mut().zip(nrow) {
                    *v -= f * n;
                }
            }
            m
        };
        // Trusted only while the noise is under half the scatter in every
        // direction: S - 2C positive definite.
        is_positive_definite(minus(2.0)).then(|| minus(1.0))
    });
    let (system, compensated) = match corrected {
        Some(m) => (m, true),
        None => (normal, false),
    };
    // eq. (3): v_e = -(P^T P)^-1 P^T v_d
    let (w, _) = solve_small(system, atb)?;
    let inv = inverse_small(system)?;
    let inner = if compensated {
        let mut s = [[0.0; D]; D];
        for (a, row) in s.iter_mut().enumerate() {
            for (b, v) in row.iter_mut().enumerate() {
                for k in 0..D {
                    for l in 0..D {
                        *v += inv[a][k] * normal[k][l] * inv[l][b];
                    }
                }
            }
        }
        s
    } else {
        inv
    };
    let mut cov = [[0.0; 3]; 3];
    for (a, row) in cov.iter_mut().enumerate() {
        for (b, v) in row.iter_mut().enumerate() {
            for k in 0..D {
                for l in 0..D {
                    *v += basis.axes[k][a] * inner[k][l] * basis.axes[l][b];
                }
            }
        }
    }
    Some((basis.velocity(w), cov, compensated))
}

/// Least squares on `set` in the basis by QR (faer).
fn refit_qr<const D: usize>(prep: &Prepared, set: &[usize], basis: &Basis) -> Option<V3> {
    // eq. (2) on the set: A v_e = -v_d
    let w = lstsq_qr::<D>(set.len(), |i| {
        let j = set[i];
        (basis.project::<D>(prep.direction(j)), -f64::from(prep.d[j]))
    })?;
    Some(basis.velocity(w))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn iteration_budget_follows_the_textbook_formula() {
        let cfg = EgoVelocityConfig {
            min_iterations: 1,
            ..Default::default()
        };
        // ln(0.001) / ln(1 - 0.6^3) = 28.4
        assert_eq!(cfg.iterations_for(0.6, 3), 29);
        assert_eq!(cfg.iterations_for(1.0, 3), 1);
        assert_eq!(cfg.iterations_for(0.0, 3), cfg.max_iterations);
        assert_eq!(cfg.iterations_for(0.05, 3), cfg.max_iterations);
    }

    #[test]
    fn config_validation_names_the_key() {
        let cfg = EgoVelocityConfig {
            min_inliers: 2,
            ..Default::default()
        };
        match cfg.validate() {
            Err(Error::InvalidConfig { key, .. }) => assert_eq!(key, "min_inliers"),
            other => panic!("{other:?}"),
        }
        assert!(EgoVelocityConfig::default().validate().is_ok());
        let noise = AngleNoise {
            azimuth_rad: 0.01,
            elevation_rad: 0.02,
            snr: None,
            doppler_mps: 0.05,
        };
        let with = |n: AngleNoise| EgoVelocityConfig {
            angle_noise: Some(n),
            ..Default::default()
        };
        assert!(with(noise).validate().is_ok());
        let key = |cfg: EgoVelocityConfig| match cfg.validate() {
            Err(Error::InvalidConfig { key, .. }) => key,
            other => panic!("{other:?}"),
        };
        let bad_angle = AngleNoise {
            elevation_rad: -0.1,
            ..noise
        };
        assert_eq!(key(with(bad_angle)), "angle_noise");
        let bad_doppler = AngleNoise {
            doppler_mps: 0.0,
            ..noise
        };
        assert_eq!(key(with(bad_doppler)), "angle_noise.doppler_mps");
        let bad_range = AngleNoise {
            snr: Some(SnrScaling {
                snr_at_1m_db: 70.0,
                reference_snr_db: 10.0,
                factor_range: [3.0, 0.3],
            }),
            ..noise
        };
        assert_eq!(key(with(bad_range)), "angle_noise.snr");
    }

    #[test]
    fn the_snr_factor_follows_the_radar_equation() {
        let noise = AngleNoise {
            azimuth_rad: 0.01,
            elevation_rad: 0.02,
            snr: Some(SnrScaling {
                snr_at_1m_db: 80.0,
                reference_snr_db: 10.0,
                factor_range: [0.3, 3.0],
            }),
            doppler_mps: 0.05,
        };
        // 4 dBsm at 100 m: 4 + 80 - 80 = 4 dB, 6 dB under the reference:
        // 10^(6/20) times the noise.
        assert!((noise.factor(4.0, 100.0) - 10f64.powf(0.3)).abs() < 1e-12);
        // 0 dBsm there: 10 dB under, sqrt(10), clamped to 3.
        assert_eq!(noise.factor(0.0, 100.0), 3.0);
        // 20 dB over the reference: a tenth, clamped to 0.3.
        assert_eq!(noise.factor(30.0, 10.0), 0.3);
        assert_eq!(AngleNoise { snr: None, ..noise }.factor(30.0, 10.0), 1.0);
    }

    #[test]
    fn score_counts_lanes_and_tail_alike() {
        let n = 21;
        let c0: Vec<f32> = (0..n).map(|i| i as f32 * 0.1).collect();
        let d: Vec<f32> = c0.iter().map(|v| -2.0 * v).collect();
        let (count, cost) = score::<1>(&[&c0[..]], &d, [2.0], 0.01);
        assert_eq!(count, n);
        assert!(cost < 1e-9);
        let (count, _) = score::<1>(&[&c0[..]], &d, [0.0], 0.01);
        assert_eq!(count, 1); // only the point at c0 = 0
    }
}
