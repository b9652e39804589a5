//! Integration tests of tdfa-bev: pillarization by hand-placed points, the
//! pillar feature net's gradients and BatchNorm, batches of mixed sizes.

#![allow(clippy::unwrap_used)]

mod net;
mod pillars;

use tdfa_radar::{RadarPoint, RadarScan};

/// A point with the given fields.
pub fn pt(x: f32, y: f32, z: f32, v_r: f32, rcs: f32) -> RadarPoint {
    RadarPoint { x, y, z, v_r, rcs }
}

/// A scan of the given points at time 0.
pub fn scan(points: &[RadarPoint]) -> RadarScan {
    RadarScan::from_points(points, 0.0)
}

/// `|a - b| <= tol` for every pair, with the index of the first failure.
pub fn assert_close(a: &[f32], b: &[f32], tol: f32, what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: lengths");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!((x - y).abs() <= tol, "{what}[{i}]: {x} vs {y}");
    }
}
