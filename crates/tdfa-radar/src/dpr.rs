//! Dynamic point removal (paper Sec. III-A.1): the points whose range rate
//! the ego-velocity explains are static; the rest move.

use rand_chacha::ChaCha8Rng;

use crate::ego::{EgoVelocity, EgoVelocityEstimator};
use crate::error::Result;
use crate::linalg::dot3;
use crate::scan::{RadarScan, usable_range};

/// A scan split into static and dynamic points by an ego-velocity.
///
/// Every index of the scan is in exactly one of the three lists, in
/// increasing order: nothing is lost, unusable points included.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct DynamicSplit {
    /// Points whose Doppler residual is under the threshold.
    pub static_indices: Vec<usize>,
    /// Points the ego-velocity does not explain: moving objects (and
    /// outliers such as multipath ghosts).
    pub dynamic_indices: Vec<usize>,
    /// Points with a non-finite field or at zero range.
    pub invalid_indices: Vec<usize>,
}

impl DynamicSplit {
    /// Splits `scan` by the ego-velocity `velocity` (radar frame, m/s): a
    /// point is static when `|v_r + u . v_e| < threshold_mps`.
    pub fn by_velocity(scan: &RadarScan, velocity: [f64; 3], threshold_mps: f64) -> Self {
        let mut split = Self::default();
        let (xs, ys, zs, vs, rcs) = (scan.x(), scan.y(), scan.z(), scan.v_r(), scan.rcs());
        for i in 0..scan.len() {
            let u = usable_range(xs[i], ys[i], zs[i], vs[i], rcs[i])
                .ok()
                .map(|r| {
                    [
                        f64::from(xs[i]) / r,
                        f64::from(ys[i]) / r,
                        f64::from(zs[i]) / r,
                    ]
                });
            match u {
                None => split.invalid_indices.push(i),
                Some(u) => {
                    let r = f64::from(vs[i]) + dot3(u, velocity);
                    if r.abs() < threshold_mps {
                        split.static_indices.push(i);
                    } else {
                        split.dynamic_indices.push(i);
                    }
                }
            }
        }
        split
    }

    /// The static points as a scan (the input of the BEV encoder).
    pub fn static_scan(&self, scan: &RadarScan) -> Result<RadarScan> {
        scan.select(&self.static_indices)
    }

    /// The dynamic points as a scan.
    pub fn dynamic_scan(&self, scan: &RadarScan) -> Result<RadarScan> {
        scan.select(&self.dynamic_indices)
    }
}

/// What [`remove_dynamic_points`] returns.
#[derive(Debug, Clone, PartialEq)]
pub struct Dpr {
    /// The static points.
    pub static_scan: RadarScan,
    /// The ego-velocity they came from.
    pub ego_velocity: EgoVelocity,
    /// Which point went where.
    pub split: DynamicSplit,
}

/// Estimates the ego-velocity and removes the points it does not explain,
/// with the estimator's own inlier threshold. A failed estimate is returned
/// as its error: the caller decides whether to keep the whole scan.
pub fn remove_dynamic_points(
    scan: &RadarScan,
    estimator: &EgoVelocityEstimator,
    rng: &mut ChaCha8Rng,
) -> Result<Dpr> {
    let ego_velocity = estimator.estimate(scan, rng)?;
    let split = DynamicSplit::by_velocity(
        scan,
        ego_velocity.velocity,
        estimator.config().inlier_threshold_mps,
    );
    let static_scan = split.static_scan(scan)?;
    Ok(Dpr {
        static_scan,
        ego_velocity,
        split,
    })
}
