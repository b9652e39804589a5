use proptest::prelude::*;
use tdfa_radar::{
    AngleNoise, EgoVelocityConfig, EgoVelocityEstimator, Error, RadarPoint, RadarScan, SnrScaling,
    scan_rng,
};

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

/// With the angle-noise correction (SNR-scaled), the estimator also
/// returns Ok or a typed error, and each inlier's residual is under the
/// widened threshold's bound `sqrt(t^2 + 9 f_max^2 |v|^2 (sigma_az^2 +
/// sigma_el^2))` (each direction derivative has at most unit length).
fn check_with_angle_noise(scan: &RadarScan, seed: u64) -> Result<(), TestCaseError> {
    let noise = AngleNoise {
        azimuth_rad: 1f64.to_radians(),
        elevation_rad: 2f64.to_radians(),
        snr: Some(SnrScaling {
            snr_at_1m_db: 70.0,
            reference_snr_db: 10.0,
            factor_range: [0.3, 3.0],
        }),
        doppler_mps: 0.05,
    };
    let est = EgoVelocityEstimator::new(EgoVelocityConfig {
        angle_noise: Some(noise),
        ..Default::default()
    })
    .expect("valid config");
    match est.estimate(scan, &mut scan_rng(seed, 0)) {
        Ok(e) => {
            prop_assert!(e.velocity.iter().all(|v| v.is_finite()));
            prop_assert!(e.covariance.iter().flatten().all(|v| v.is_finite()));
            let v2: f64 = e.velocity.iter().map(|v| v * v).sum();
            let spread = 9.0 * 9.0 * v2 * (noise.azimuth_rad.powi(2) + noise.elevation_rad.powi(2));
            let bound = (0.15f64.powi(2) + spread).sqrt() + 1e-4;
            for &i in &e.inliers {
                let r = crate::residual(scan, i, e.velocity);
                prop_assert!(r < bound, "inlier {i}: residual {r} over {bound}");
            }
        }
        Err(Error::TooFewPoints { .. } | Error::NoConsensus { .. } | Error::Degenerate { .. }) => {}
        Err(other) => prop_assert!(false, "unexpected error {other:?}"),
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    #[test]
    fn the_angle_noise_correction_never_panics(scan in structured_scan(), seed in any::<u64>()) {
        check_with_angle_noise(&scan, seed)?;
    }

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
