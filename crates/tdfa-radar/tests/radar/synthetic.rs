use tdfa_radar::synthetic::{SyntheticScanConfig, synthetic_scan};
use tdfa_radar::{
    AngleNoise, DynamicSplit, EgoVelocityConfig, EgoVelocityEstimator, Observability, RefitMethod,
    scan_rng,
};

use crate::{check_invariants, estimator, norm_diff};

/// A random ego-velocity for seed `s`: mostly forward, some sideways and
/// vertical motion.
fn ego_for(seed: u64) -> [f64; 3] {
    let t = seed as f64;
    [
        2.0 + 18.0 * (0.5 + 0.5 * (1.7 * t).sin()),
        1.5 * (0.9 * t).cos(),
        0.3 * (2.3 * t).sin(),
    ]
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

#[test]
fn ransac_recovers_ego_velocity_with_40pct_dynamic_points_over_200_seeds() {
    let est = estimator();
    let mut errors = Vec::new();
    let mut horizontals = Vec::new();
    for seed in 0..200u64 {
        let cfg = SyntheticScanConfig {
            dynamic_fraction: 0.4,
            doppler_noise_mps: 0.05,
            ego_velocity: ego_for(seed),
            ..Default::default()
        };
        let truth = synthetic_scan(&cfg, &mut scan_rng(seed, 1));
        let got = est
            .estimate(&truth.scan, &mut scan_rng(seed, 2))
            .expect("estimate");
        check_invariants(&truth.scan, &got, 0.15);
        assert_eq!(got.observability, Observability::Full);
        let (v, t) = (got.velocity, truth.ego_velocity);
        let horizontal = ((v[0] - t[0]).powi(2) + (v[1] - t[1]).powi(2)).sqrt();
        assert!(
            horizontal < 0.05,
            "seed {seed}: horizontal error {horizontal:.4} m/s, {got:?}"
        );
        // vz rests on +-15 deg of elevation: with 300 static points at
        // 0.05 m/s its standard deviation is about 0.02 m/s (the least-squares
        // optimum), so a 0.05 m/s bound on every seed would be a 2.5 sigma
        // bound. Check each seed against its own covariance instead.
        let ez = (v[2] - t[2]) / got.covariance[2][2].sqrt();
        assert!(
            ez.abs() < 4.5,
            "seed {seed}: vz off by {ez:.1} sigma, {got:?}"
        );
        errors.push(norm_diff(v, t));
        horizontals.push(horizontal);
    }
    errors.sort_by(f64::total_cmp);
    horizontals.sort_by(f64::total_cmp);
    eprintln!(
        "ego-velocity error over 200 seeds (40% dynamic, 0.05 m/s noise): 3D median {:.4}, p95 {:.4}, max {:.4}; horizontal median {:.4}, max {:.4} m/s",
        percentile(&errors, 0.5),
        percentile(&errors, 0.95),
        percentile(&errors, 1.0),
        percentile(&horizontals, 0.5),
        percentile(&horizontals, 1.0),
    );
    assert!(percentile(&errors, 0.5) < 0.02);
    assert!(percentile(&errors, 0.95) < 0.05);
}

#[test]
fn every_clearly_dynamic_point_is_flagged_for_0_to_50pct_dynamic() {
    let est = estimator();
    let thr = est.config().inlier_threshold_mps;
    for (k, fraction) in [0.0, 0.1, 0.25, 0.4, 0.5].into_iter().enumerate() {
        for seed in 0..40u64 {
            let cfg = SyntheticScanConfig {
                dynamic_fraction: fraction,
                ego_velocity: ego_for(seed + 1000),
                ..Default::default()
            };
            let truth = synthetic_scan(&cfg, &mut scan_rng(seed, 10 + k));
            let got = est
                .estimate(&truth.scan, &mut scan_rng(seed, 20 + k))
                .expect("estimate");
            let split = DynamicSplit::by_velocity(&truth.scan, got.velocity, thr);
            assert_eq!(
                split.static_indices, got.inliers,
                "split and inliers disagree"
            );
            assert!(split.invalid_indices.is_empty());
            for (i, &dynamic) in truth.is_dynamic.iter().enumerate() {
                let off = (f64::from(truth.scan.v_r()[i]) - truth.static_v_r[i]).abs();
                if dynamic && off > 3.0 * thr {
                    assert!(
                        split.dynamic_indices.contains(&i),
                        "fraction {fraction}, seed {seed}: point {i} is {off:.2} m/s off the static prediction but not flagged"
                    );
                }
            }
            // And the static points are kept: at most a few fall out by noise.
            let lost = truth
                .is_dynamic
                .iter()
                .enumerate()
                .filter(|&(i, &d)| !d && split.dynamic_indices.contains(&i))
                .count();
            let n_static = truth.is_dynamic.iter().filter(|d| !**d).count();
            assert!(
                lost * 50 <= n_static,
                "{lost} of {n_static} static points flagged dynamic"
            );
        }
    }
}

#[test]
fn normal_equations_refit_agrees_with_qr() {
    let qr = estimator();
    let ne = EgoVelocityEstimator::new(EgoVelocityConfig {
        refit: RefitMethod::NormalEquations,
        ..Default::default()
    })
    .unwrap();
    for seed in 0..20 {
        let truth = synthetic_scan(&SyntheticScanConfig::default(), &mut scan_rng(seed, 0));
        let a = qr.estimate(&truth.scan, &mut scan_rng(seed, 1)).unwrap();
        let b = ne.estimate(&truth.scan, &mut scan_rng(seed, 1)).unwrap();
        assert!(norm_diff(a.velocity, b.velocity) < 1e-9);
        assert_eq!(a.inliers, b.inliers);
    }
}

#[test]
fn same_seed_same_result_and_batch_equals_sequential() {
    let est = estimator();
    let scans: Vec<_> = (0..64)
        .map(|s| synthetic_scan(&SyntheticScanConfig::default(), &mut scan_rng(s, 5)).scan)
        .collect();
    let batch = est.estimate_batch(&scans, 99);
    let again = est.estimate_batch(&scans, 99);
    assert_eq!(batch, again);
    for (i, scan) in scans.iter().enumerate() {
        let seq = est.estimate(scan, &mut scan_rng(99, i));
        assert_eq!(seq, batch[i], "scan {i}");
    }
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let single = pool.install(|| est.estimate_batch(&scans, 99));
    assert_eq!(single, batch);
}

#[test]
fn covariance_matches_the_observed_spread() {
    // Over many scans, the reported covariance should predict the spread of
    // the actual error: the mean normalised squared error per component is
    // 1 for a calibrated covariance. With moving objects some of their
    // points fall within the threshold by chance and widen the error.
    let est = estimator();
    for (fraction, bound) in [(0.0, 1.3), (0.2, 1.6)] {
        let mut z2 = 0.0;
        let n = 100;
        for seed in 0..n {
            let truth = synthetic_scan(
                &SyntheticScanConfig {
                    dynamic_fraction: fraction,
                    ..Default::default()
                },
                &mut scan_rng(seed, 7),
            );
            let got = est.estimate(&truth.scan, &mut scan_rng(seed, 8)).unwrap();
            for k in 0..3 {
                let e = got.velocity[k] - truth.ego_velocity[k];
                z2 += e * e / got.covariance[k][k];
            }
        }
        let mean_z2 = z2 / (3 * n) as f64;
        eprintln!("{fraction} dynamic: mean normalised squared error {mean_z2:.2}");
        assert!(
            (0.7..bound).contains(&mean_z2),
            "{fraction} dynamic: {mean_z2}"
        );
    }
}

#[test]
fn flat_radar_gives_planar_estimate_with_vz_zero() {
    let est = estimator();
    for seed in 0..30 {
        let cfg = SyntheticScanConfig {
            elevation_half_fov_rad: 0.0,
            ego_velocity: [15.0, -1.0, 0.8],
            ..Default::default()
        };
        let truth = synthetic_scan(&cfg, &mut scan_rng(seed, 3));
        let got = est.estimate(&truth.scan, &mut scan_rng(seed, 4)).unwrap();
        check_invariants(&truth.scan, &got, 0.15);
        assert_eq!(
            got.observability,
            Observability::Planar {
                unobservable_axis: [0.0, 0.0, 1.0]
            }
        );
        assert_eq!(got.velocity[2], 0.0);
        assert!((got.velocity[0] - 15.0).abs() < 0.02, "{got:?}");
        assert!((got.velocity[1] + 1.0).abs() < 0.03, "{got:?}");
        assert_eq!(got.covariance[2], [0.0; 3]);
    }
}

#[test]
fn tiny_elevation_spread_does_not_produce_a_wild_vz() {
    // 0.3 deg of elevation: formally 3D, but vz would be noise times ~100.
    let est = estimator();
    for seed in 0..30 {
        let cfg = SyntheticScanConfig {
            elevation_half_fov_rad: 0.3f64.to_radians(),
            ego_velocity: [20.0, 0.5, 0.0],
            ..Default::default()
        };
        let truth = synthetic_scan(&cfg, &mut scan_rng(seed, 30));
        let got = est.estimate(&truth.scan, &mut scan_rng(seed, 31)).unwrap();
        assert!(matches!(got.observability, Observability::Planar { .. }));
        assert!(got.velocity[2].abs() < 0.05, "{got:?}");
        assert!((got.velocity[0] - 20.0).abs() < 0.05, "{got:?}");
    }
}

#[test]
fn radar_mounted_sideways_falls_back_to_its_own_plane() {
    // A scanning plane that contains x and z (no azimuth spread): the
    // missing direction is y, not z, so no snapping happens.
    let est = estimator();
    let cfg = SyntheticScanConfig {
        azimuth_half_fov_rad: 0.0,
        elevation_half_fov_rad: 50f64.to_radians(),
        ego_velocity: [6.0, 0.0, -1.0],
        ..Default::default()
    };
    let truth = synthetic_scan(&cfg, &mut scan_rng(4, 0));
    let got = est.estimate(&truth.scan, &mut scan_rng(4, 1)).unwrap();
    let Observability::Planar { unobservable_axis } = got.observability else {
        panic!("{got:?}");
    };
    assert!(unobservable_axis[1].abs() > 0.999, "{unobservable_axis:?}");
    assert!(norm_diff(got.velocity, [6.0, 0.0, -1.0]) < 0.05, "{got:?}");
}

/// Angle noise biases plain least squares where the scene is not centred on
/// the radar's boresight; the corrected refit removes the bias and reports
/// a covariance that matches its errors.
#[test]
fn the_angle_noise_correction_removes_the_vertical_bias() {
    let deg = f64::to_radians;
    let scan_cfg = SyntheticScanConfig {
        points: 300,
        dynamic_fraction: 0.3,
        ego_velocity: [10.0, 0.0, 0.0],
        // Most of a street scene lies above a radar mounted low.
        elevation_centre_rad: deg(5.0),
        elevation_half_fov_rad: deg(10.0),
        azimuth_noise_rad: deg(1.0),
        elevation_noise_rad: deg(2.0),
        ..Default::default()
    };
    let noise = AngleNoise {
        azimuth_rad: deg(1.0),
        elevation_rad: deg(2.0),
        snr: None,
        doppler_mps: 0.05,
    };
    let corrected = EgoVelocityEstimator::new(EgoVelocityConfig {
        angle_noise: Some(noise),
        ..Default::default()
    })
    .unwrap();
    // Mean vz error, mean normalised squared vz error, share within
    // 0.1 m/s in 3D.
    let run = |est: &EgoVelocityEstimator, compensated: bool| {
        let (mut dz, mut nse, mut good) = (0.0, 0.0, 0);
        let seeds = 200;
        for seed in 0..seeds {
            let truth = synthetic_scan(&scan_cfg, &mut scan_rng(seed, 7));
            let got = est.estimate(&truth.scan, &mut scan_rng(seed, 0)).unwrap();
            assert_eq!(got.angle_noise_compensated, compensated);
            assert_eq!(got.observability, Observability::Full);
            let d = got.velocity[2] - truth.ego_velocity[2];
            dz += d;
            nse += d * d / got.covariance[2][2];
            good += usize::from(norm_diff(got.velocity, truth.ego_velocity) < 0.1);
        }
        let n = seeds as f64;
        (dz / n, nse / n, good as f64 / n)
    };
    let (plain_dz, plain_nse, plain_good) = run(&estimator(), false);
    let (dz, nse, good) = run(&corrected, true);
    eprintln!(
        "vz bias {plain_dz:.4} -> {dz:.4} m/s, normalised squared error {plain_nse:.2} -> {nse:.2}, within 0.1 m/s {plain_good:.3} -> {good:.3}"
    );
    // Measured: bias 0.068 -> -0.013, NSE 5.80 -> 1.45, share 0.530 -> 0.675.
    assert!(plain_dz > 0.04, "the plain fit should show the bias");
    assert!(dz.abs() < 0.03, "corrected bias {dz}");
    assert!(plain_nse > 3.0);
    assert!((0.7..2.0).contains(&nse), "corrected NSE {nse}");
    assert!(good > plain_good + 0.1, "{plain_good} -> {good}");
}
