use tdfa_radar::synthetic::{SyntheticScanConfig, synthetic_scan};
use tdfa_radar::{DynamicSplit, Error, RadarPoint, RadarScan, remove_dynamic_points, scan_rng};

use crate::{check_invariants, estimator, norm_diff};

fn point(x: f32, y: f32, z: f32, v_r: f32) -> RadarPoint {
    RadarPoint {
        x,
        y,
        z,
        v_r,
        rcs: 1.0,
    }
}

/// Checks that `scan` gives exactly the error `want`.
fn check_err(scan: &RadarScan, want: impl Fn(&Error) -> bool, what: &str) {
    match estimator().estimate(scan, &mut scan_rng(0, 0)) {
        Err(e) if want(&e) => {}
        other => panic!("{what}: unexpected {other:?}"),
    }
}

#[test]
fn empty_scan_is_too_few_points() {
    check_err(
        &RadarScan::empty(0.0),
        |e| {
            matches!(
                e,
                Error::TooFewPoints {
                    total: 0,
                    valid: 0,
                    ..
                }
            )
        },
        "empty",
    );
}

#[test]
fn one_or_two_points_are_too_few() {
    for n in 1..=2 {
        let pts: Vec<_> = (0..n).map(|i| point(10.0, i as f32, 0.0, -3.0)).collect();
        check_err(
            &RadarScan::from_points(&pts, 0.0),
            |e| matches!(e, Error::TooFewPoints { total, valid, .. } if *total == n && *valid == n),
            "1-2 points",
        );
    }
}

#[test]
fn non_finite_values_in_any_field_are_skipped_and_counted() {
    let base = synthetic_scan(&SyntheticScanConfig::default(), &mut scan_rng(3, 0));
    for field in 0..5 {
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            let mut pts: Vec<RadarPoint> = base.scan.points().collect();
            for p in pts.iter_mut().step_by(10) {
                match field {
                    0 => p.x = bad,
                    1 => p.y = bad,
                    2 => p.z = bad,
                    3 => p.v_r = bad,
                    _ => p.rcs = bad,
                }
            }
            let scan = RadarScan::from_points(&pts, 0.0);
            let got = estimator().estimate(&scan, &mut scan_rng(1, 1)).unwrap();
            assert_eq!(got.ignored_points, 50, "field {field}");
            check_invariants(&scan, &got, 0.15);
            assert!(
                got.inliers.iter().all(|i| i % 10 != 0),
                "a bad point became an inlier"
            );
            assert!(norm_diff(got.velocity, base.ego_velocity) < 0.05);
            let split = DynamicSplit::by_velocity(&scan, got.velocity, 0.15);
            assert_eq!(split.invalid_indices.len(), 50);
            assert_eq!(
                split.invalid_indices.len()
                    + split.static_indices.len()
                    + split.dynamic_indices.len(),
                scan.len()
            );
        }
    }
    // All points bad: nothing to estimate from.
    let nan = vec![point(f32::NAN, 1.0, 0.0, 0.0); 30];
    check_err(
        &RadarScan::from_points(&nan, 0.0),
        |e| {
            matches!(
                e,
                Error::TooFewPoints {
                    total: 30,
                    valid: 0,
                    ignored: 30,
                    ..
                }
            )
        },
        "all NaN",
    );
}

#[test]
fn zero_range_points_are_skipped_and_counted() {
    let base = synthetic_scan(&SyntheticScanConfig::default(), &mut scan_rng(4, 0));
    let mut pts: Vec<RadarPoint> = base.scan.points().collect();
    for p in pts.iter_mut().take(25) {
        *p = point(0.0, 0.0, 0.0, 0.0);
    }
    let mut scan = RadarScan::from_points(&pts, 0.0);
    let got = estimator().estimate(&scan, &mut scan_rng(1, 1)).unwrap();
    assert_eq!(got.ignored_points, 25);
    assert!(got.inliers.iter().all(|&i| i >= 25));
    let report = scan.sanitize();
    assert_eq!(
        (report.zero_range, report.non_finite, report.kept),
        (25, 0, 475)
    );
}

#[test]
fn all_points_in_one_direction_is_degenerate() {
    let pts: Vec<_> = (0..50)
        .map(|i| {
            point(
                3.0 + i as f32,
                1.5 + 0.5 * i as f32,
                0.3 + 0.1 * i as f32,
                -2.0,
            )
        })
        .collect();
    check_err(
        &RadarScan::from_points(&pts, 0.0),
        |e| matches!(e, Error::Degenerate { rank: 1, .. }),
        "one direction",
    );
}

#[test]
fn fully_dynamic_random_doppler_has_no_consensus() {
    let mut rng = scan_rng(12, 0);
    let truth = synthetic_scan(
        &SyntheticScanConfig {
            dynamic_fraction: 1.0,
            ..Default::default()
        },
        &mut rng,
    );
    // Scramble every range rate uniformly in +-15 m/s.
    let pts: Vec<RadarPoint> = truth
        .scan
        .points()
        .enumerate()
        .map(|(i, mut p)| {
            let h = (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 40;
            p.v_r = (h as f32 / (1u64 << 24) as f32) * 30.0 - 15.0;
            p
        })
        .collect();
    let scan = RadarScan::from_points(&pts, 0.0);
    check_err(
        &scan,
        |e| matches!(e, Error::NoConsensus { valid: 500, best_inliers, required: 100, .. } if *best_inliers < 100),
        "random Doppler",
    );
    let est = estimator();
    assert!(remove_dynamic_points(&scan, &est, &mut scan_rng(0, 0)).is_err());
}

#[test]
fn stationary_radar_estimates_near_zero() {
    let cfg = SyntheticScanConfig {
        ego_velocity: [0.0; 3],
        dynamic_fraction: 0.2,
        ..Default::default()
    };
    for seed in 0..10 {
        let truth = synthetic_scan(&cfg, &mut scan_rng(seed, 40));
        let got = estimator()
            .estimate(&truth.scan, &mut scan_rng(seed, 41))
            .unwrap();
        check_invariants(&truth.scan, &got, 0.15);
        assert!(got.speed_mps() < 0.05, "{got:?}");
    }
}
