use proptest::prelude::*;
use tdfa_radar::{Error, RadarPoint, RadarScan, scan_rng};

use crate::{check_invariants, estimator};

fn any_point() -> impl Strategy<Value = RadarPoint> {
    (
        -100f32..100.0,
        -100f32..100.0,
        -20f32..20.0,
        -50f32..50.0,
        -30f32..40.0,
    )
        .prop_map(|(x, y, z, v_r, rcs)| RadarPoint { x, y, z, v_r, rcs })
}

/// Half the points explained by one ego-velocity, the rest arbitrary: scans
/// that reach the refit, unlike fully random ones.
fn structured_scan() -> impl Strategy<Value = RadarScan> {
    (
        prop::collection::vec(any_point(), 0..80),
        prop::array::uniform3(-30f64..30.0),
        any::<bool>(),
    )
        .prop_map(|(mut pts, v, flat)| {
            for (i, p) in pts.iter_mut().enumerate() {
                if flat {
                    p.z = 0.0;
                }
                if i % 2 == 0 {
                    let r = p.range_m().max(1e-3) as f64;
                    let u = [p.x, p.y, p.z].map(|c| f64::from(c) / r);
                    p.v_r = -(u[0] * v[0] + u[1] * v[1] + u[2] * v[2]) as f32;
                }
            }
            RadarScan::from_points(&pts, 0.0)
        })
}

fn check(scan: &RadarScan, seed: u64) -> Result<(), TestCaseError> {
    match estimator().estimate(scan, &mut scan_rng(seed, 0)) {
        Ok(est) => check_invariants(scan, &est, 0.15),
        Err(Error::TooFewPoints { .. } | Error::NoConsensus { .. } | Error::Degenerate { .. }) => {}
        Err(other) => prop_assert!(false, "unexpected error {other:?}"),
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    #[test]
    fn estimator_never_panics_on_arbitrary_finite_scans(
        pts in prop::collection::vec(any_point(), 0..60),
        seed in any::<u64>(),
    ) {
        check(&RadarScan::from_points(&pts, 0.0), seed)?;
    }

    #[test]
    fn reported_inliers_are_under_the_threshold(scan in structured_scan(), seed in any::<u64>()) {
        check(&scan, seed)?;
    }
}
