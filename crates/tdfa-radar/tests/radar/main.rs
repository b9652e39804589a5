//! Integration tests of tdfa-radar: synthetic scans with a known
//! ego-velocity, bad inputs, property tests, and the real samples in
//! `../shared/data/real` (skipped with a message when that folder is absent).

mod bad_input;
mod props;
mod real_data;
mod synthetic;
mod track;
mod truth;

use std::path::PathBuf;

use tdfa_radar::{EgoVelocity, EgoVelocityEstimator, RadarScan};

/// The estimator with DESIGN.md's defaults.
pub fn estimator() -> EgoVelocityEstimator {
    EgoVelocityEstimator::new(Default::default()).expect("default config is valid")
}

/// `|v_r + u . v_e|` of point `i`, computed here in f64 independently of the crate.
pub fn residual(scan: &RadarScan, i: usize, v: [f64; 3]) -> f64 {
    let p = [scan.x()[i], scan.y()[i], scan.z()[i]].map(f64::from);
    let r = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
    (f64::from(scan.v_r()[i]) + (p[0] * v[0] + p[1] * v[1] + p[2] * v[2]) / r).abs()
}

/// Euclidean distance of two vectors.
pub fn norm_diff(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Checks what every estimate must satisfy, whatever the scan.
pub fn check_invariants(scan: &RadarScan, est: &EgoVelocity, threshold: f64) {
    assert!(est.velocity.iter().all(|v| v.is_finite()), "{est:?}");
    assert!(
        est.inliers.windows(2).all(|w| w[0] < w[1]),
        "inliers not sorted/unique"
    );
    for &i in &est.inliers {
        assert!(i < scan.len());
        let r = residual(scan, i, est.velocity);
        // The crate computes directions from f32; allow for that rounding.
        assert!(r < threshold + 1e-4, "inlier {i} has residual {r}");
    }
    assert_eq!(est.valid_points + est.ignored_points, scan.len());
    assert!((0.0..=1.0).contains(&est.inlier_ratio));
}

/// `../shared/data/real` beside the project root, or `$TDFA_REAL_DATA`;
/// `None` (with a message) when it is not there.
pub fn real_data_dir(sub: &str) -> Option<PathBuf> {
    let base = std::env::var_os("TDFA_REAL_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/real")
        });
    let dir = base.join(sub);
    if dir.is_dir() {
        Some(dir)
    } else {
        eprintln!("skipping: real radar sample {} not found", dir.display());
        None
    }
}
