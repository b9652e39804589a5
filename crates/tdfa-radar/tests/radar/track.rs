//! The ego-velocity over a sequence: the Kalman filter and the RTS smoother.

use proptest::prelude::*;
use tdfa_radar::synthetic::{SyntheticScanConfig, synthetic_scan};
use tdfa_radar::{
    AngleNoise, EgoVelocity, EgoVelocityConfig, EgoVelocityEstimator, EgoVelocityFilter, Error,
    Observability, RigidTransform, StartReason, TrackConfig, TrackEvent, scan_rng,
    smooth_ego_velocities,
};

use crate::norm_diff;

/// An estimate with the given velocity and a diagonal covariance.
fn estimate(v: [f64; 3], std: [f64; 3], observability: Observability) -> EgoVelocity {
    let mut covariance = [[0.0; 3]; 3];
    for k in 0..3 {
        covariance[k][k] = std[k] * std[k];
    }
    EgoVelocity {
        velocity: v,
        covariance,
        inliers: vec![],
        inlier_ratio: 1.0,
        residual_rms_mps: 0.05,
        iterations: 1,
        rejected_samples: 0,
        condition_number: 10.0,
        observability,
        angle_noise_compensated: false,
        valid_points: 100,
        ignored_points: 0,
    }
}

fn full(v: [f64; 3]) -> EgoVelocity {
    estimate(v, [0.05; 3], Observability::Full)
}

fn filter() -> EgoVelocityFilter {
    EgoVelocityFilter::new(TrackConfig::default()).expect("default config is valid")
}

#[test]
fn smoothing_a_sequence_beats_each_scan_alone() {
    // 10 s at 10 Hz of a radar speeding up and slowing down (at most 0.75
    // m/s^2) on level ground, its scene mostly above it, its elevations 2
    // deg noisy: each scan's vz is poorly determined.
    let angle_noise = AngleNoise {
        azimuth_rad: 1f64.to_radians(),
        elevation_rad: 2f64.to_radians(),
        snr: None,
        doppler_mps: 0.05,
    };
    let est = EgoVelocityEstimator::new(EgoVelocityConfig {
        angle_noise: Some(angle_noise),
        ..Default::default()
    })
    .unwrap();
    let mut truth = Vec::new();
    let mut estimates = Vec::new();
    for k in 0..100 {
        let t = 0.1 * k as f64;
        let v = [8.0 + 1.5 * (0.5 * t).sin(), 0.2, 0.0];
        let cfg = SyntheticScanConfig {
            points: 300,
            ego_velocity: v,
            elevation_half_fov_rad: 10f64.to_radians(),
            elevation_centre_rad: 5f64.to_radians(),
            azimuth_noise_rad: angle_noise.azimuth_rad,
            elevation_noise_rad: angle_noise.elevation_rad,
            timestamp_secs: t,
            ..Default::default()
        };
        let scan = synthetic_scan(&cfg, &mut scan_rng(11, k));
        estimates.push((t, est.estimate(&scan.scan, &mut scan_rng(12, k)).ok()));
        truth.push(v);
    }
    let mut f = filter();
    let filtered: Vec<_> = estimates
        .iter()
        .map(|(t, e)| f.update(*t, e.as_ref()).unwrap().expect("tracked"))
        .collect();
    let smoothed = smooth_ego_velocities(
        &TrackConfig::default(),
        estimates.iter().map(|(t, e)| (*t, e.as_ref())),
    )
    .unwrap();
    let rms = |v: &[[f64; 3]]| {
        let s: f64 = v
            .iter()
            .zip(&truth)
            .map(|(a, b)| norm_diff(*a, *b).powi(2))
            .sum();
        (s / v.len() as f64).sqrt()
    };
    let per_scan: Vec<[f64; 3]> = estimates
        .iter()
        .map(|(_, e)| e.as_ref().expect("every scan estimates").velocity)
        .collect();
    let filtered_v: Vec<[f64; 3]> = filtered.iter().map(|s| s.velocity).collect();
    let smoothed_v: Vec<[f64; 3]> = smoothed
        .steps
        .iter()
        .map(|s| s.expect("tracked").velocity)
        .collect();
    let (e_scan, e_filter, e_smooth) = (rms(&per_scan), rms(&filtered_v), rms(&smoothed_v));
    // The smoothed covariance is honest: mean squared error over its
    // reported variance, per axis.
    let nse: f64 = smoothed
        .steps
        .iter()
        .zip(&truth)
        .map(|(s, t)| {
            let s = s.expect("tracked");
            (0..3)
                .map(|k| (s.velocity[k] - t[k]).powi(2) / s.covariance[k][k])
                .sum::<f64>()
                / 3.0
        })
        .sum::<f64>()
        / truth.len() as f64;
    eprintln!(
        "RMS 3D error over 100 scans: per scan {e_scan:.4}, filtered {e_filter:.4}, smoothed {e_smooth:.4} m/s; smoothed NSE {nse:.2}; {:?}",
        smoothed.counts
    );
    // Measured: 0.0823 per scan, 0.0411 filtered, 0.0319 smoothed; NSE 1.28.
    assert_eq!(smoothed.counts.started, 1);
    assert_eq!(smoothed.counts.fused, 99);
    assert!(e_filter < 0.8 * e_scan, "{e_filter} vs {e_scan}");
    assert!(e_smooth < 0.6 * e_scan, "{e_smooth} vs {e_scan}");
    assert!(e_smooth < e_filter);
    assert!((0.3..3.0).contains(&nse), "smoothed NSE {nse}");
}

#[test]
fn the_smoother_ends_where_the_filter_ends_and_is_never_less_sure() {
    let seq: Vec<(f64, EgoVelocity)> = (0..30)
        .map(|k| {
            let w = (k as f64 * 1.7).sin() * 0.05;
            (0.05 * k as f64, full([10.0 + w, -w, 0.5 * w]))
        })
        .collect();
    let mut f = filter();
    let filtered: Vec<_> = seq
        .iter()
        .map(|(t, e)| f.update(*t, Some(e)).unwrap().expect("tracked"))
        .collect();
    let smoothed = smooth_ego_velocities(
        &TrackConfig::default(),
        seq.iter().map(|(t, e)| (*t, Some(e))),
    )
    .unwrap();
    let last = smoothed.steps[29].expect("tracked");
    assert_eq!(last, filtered[29]);
    for (s, f) in smoothed.steps.iter().zip(&filtered) {
        let s = s.expect("tracked");
        assert_eq!(s.event, f.event);
        for k in 0..3 {
            assert!(s.covariance[k][k] <= f.covariance[k][k] * (1.0 + 1e-9));
            assert!(s.covariance[k][k] > 0.0);
            for j in 0..3 {
                assert_eq!(s.covariance[k][j], s.covariance[j][k]);
            }
        }
    }
    assert_eq!(f.counts(), smoothed.counts);
}

#[test]
fn an_outlier_is_rejected_and_counted() {
    let mut f = filter();
    let mut last = None;
    for k in 0..20 {
        let v = if k == 10 {
            [14.0, 2.0, 0.0]
        } else {
            [10.0, 0.0, 0.0]
        };
        let out = f.update(0.1 * k as f64, Some(&full(v))).unwrap().unwrap();
        if k == 10 {
            assert!(
                matches!(out.event, TrackEvent::Rejected { chi2 } if chi2 > 16.27),
                "{out:?}"
            );
            // The output is the prediction: the outlier is not in it.
            assert!(norm_diff(out.velocity, [10.0, 0.0, 0.0]) < 0.05, "{out:?}");
        }
        last = Some(out);
    }
    let c = f.counts();
    assert_eq!((c.started, c.fused, c.rejected), (1, 18, 1), "{c:?}");
    assert!(matches!(last.unwrap().event, TrackEvent::Fused { .. }));
}

#[test]
fn a_lasting_jump_restarts_the_track() {
    let mut f = filter();
    let mut events = Vec::new();
    for k in 0..12 {
        let v = if k < 6 {
            [10.0, 0.0, 0.0]
        } else {
            [20.0, 0.0, 0.0]
        };
        let out = f.update(0.1 * k as f64, Some(&full(v))).unwrap().unwrap();
        events.push(out.event);
        if k >= 8 {
            assert!(norm_diff(out.velocity, v) < 0.1, "{k}: {out:?}");
        }
    }
    assert!(matches!(events[6], TrackEvent::Rejected { .. }));
    assert!(matches!(events[7], TrackEvent::Rejected { .. }));
    assert_eq!(
        events[8],
        TrackEvent::Started(StartReason::Rejections { count: 3 })
    );
    assert!(matches!(events[9], TrackEvent::Fused { .. }));
    let c = f.counts();
    assert_eq!((c.started, c.rejected, c.fused), (2, 2, 8), "{c:?}");
}

#[test]
fn a_gap_ends_the_track_and_missing_estimates_are_predicted() {
    let e = full([5.0, 0.0, 0.0]);
    let steps = [
        (0.0, None),
        (0.1, Some(&e)),
        (0.2, None),
        (0.3, Some(&e)),
        (2.0, None),
        (2.1, Some(&e)),
    ];
    let track = smooth_ego_velocities(&TrackConfig::default(), steps).unwrap();
    let events: Vec<Option<TrackEvent>> = track.steps.iter().map(|s| s.map(|s| s.event)).collect();
    assert_eq!(events[0], None, "nothing to predict from yet");
    assert_eq!(events[1], Some(TrackEvent::Started(StartReason::First)));
    assert_eq!(events[2], Some(TrackEvent::Predicted));
    assert!(matches!(events[3], Some(TrackEvent::Fused { .. })));
    assert_eq!(
        events[4], None,
        "1.7 s is past max_gap_secs: the track ended"
    );
    assert!(
        matches!(events[5], Some(TrackEvent::Started(StartReason::Gap { secs })) if (secs - 1.8).abs() < 1e-9),
        "{events:?}"
    );
    let c = track.counts;
    assert_eq!(
        (c.started, c.fused, c.predicted, c.untracked),
        (2, 1, 1, 2),
        "{c:?}"
    );
    // A predicted step is less certain than the fused one before it.
    let (p1, p2) = (track.steps[1].unwrap(), track.steps[2].unwrap());
    assert!(norm_diff(p2.velocity, [5.0, 0.0, 0.0]) < 1e-9);
    let mut f = filter();
    f.update(0.1, Some(&e)).unwrap();
    let predicted = f.update(0.2, None).unwrap().unwrap();
    assert!(predicted.covariance[0][0] > p1.covariance[0][0] * 0.99);
}

#[test]
fn a_track_does_not_coast_past_the_gap() {
    // One estimate, then scans without one: predicted for max_gap_secs,
    // then the track ends.
    let e = full([5.0, 0.0, 0.0]);
    let mut f = filter();
    assert!(f.update(0.0, Some(&e)).unwrap().is_some());
    let outputs: Vec<bool> = (1..=15)
        .map(|k| f.update(0.1 * k as f64 + 1e-9, None).unwrap().is_some())
        .collect();
    assert_eq!(outputs.iter().filter(|&&o| o).count(), 9, "{outputs:?}");
    assert!(outputs[..9].iter().all(|&o| o) && outputs[9..].iter().all(|&o| !o));
    let c = f.counts();
    assert_eq!((c.predicted, c.untracked), (9, 6), "{c:?}");
}

#[test]
fn times_must_be_finite_and_increasing() {
    let e = full([5.0, 0.0, 0.0]);
    let mut f = filter();
    f.update(1.0, Some(&e)).unwrap();
    for bad in [1.0, 0.5, f64::NAN, f64::INFINITY] {
        let err = f.update(bad, Some(&e)).unwrap_err();
        assert!(
            matches!(err, Error::Timestamp { previous_secs: Some(p), .. } if p == 1.0),
            "{err}"
        );
        assert!(
            err.to_string().ends_with("(the previous step was at 1 s)"),
            "{err}"
        );
    }
    // The bad steps changed nothing.
    assert_eq!(f.counts().started, 1);
    assert!(f.update(1.1, Some(&e)).unwrap().is_some());
    let err = smooth_ego_velocities(
        &TrackConfig::default(),
        [(0.0, Some(&e)), (f64::NAN, Some(&e))],
    )
    .unwrap_err();
    assert!(matches!(err, Error::Timestamp { .. }), "{err}");
}

#[test]
fn a_planar_estimate_updates_only_its_plane() {
    let planar = |v: [f64; 3]| {
        let mut e = estimate(
            v,
            [0.05, 0.05, 0.0],
            Observability::Planar {
                unobservable_axis: [0.0, 0.0, 1.0],
            },
        );
        e.velocity[2] = 0.0;
        e
    };
    let mut f = filter();
    let first = f
        .update(0.0, Some(&planar([10.0, 1.0, 0.0])))
        .unwrap()
        .unwrap();
    // vz is what the prior says: zero, at initial_std_mps.
    assert!((first.covariance[2][2] - 100.0).abs() < 1e-6, "{first:?}");
    assert!((first.velocity[0] - 10.0).abs() < 1e-6);
    // A full estimate's vz then takes over; a planar one leaves vz alone.
    let full_step = f
        .update(0.1, Some(&full([10.0, 1.0, 0.4])))
        .unwrap()
        .unwrap();
    assert!((full_step.velocity[2] - 0.4).abs() < 0.01, "{full_step:?}");
    let next = f
        .update(0.2, Some(&planar([10.0, 1.0, 0.0])))
        .unwrap()
        .unwrap();
    assert!(
        (next.velocity[2] - full_step.velocity[2]).abs() < 1e-9,
        "{next:?}"
    );
    assert!(matches!(next.event, TrackEvent::Fused { .. }));
}

#[test]
fn track_config_validation_names_each_key() {
    let cases: [(&str, TrackConfig); 7] = [
        (
            "accel_std_mps2",
            TrackConfig {
                accel_std_mps2: [1.0, 0.0, 1.0],
                ..Default::default()
            },
        ),
        (
            "gate_chi2",
            TrackConfig {
                gate_chi2: f64::NAN,
                ..Default::default()
            },
        ),
        (
            "restart_after_rejections",
            TrackConfig {
                restart_after_rejections: 0,
                ..Default::default()
            },
        ),
        (
            "max_gap_secs",
            TrackConfig {
                max_gap_secs: -1.0,
                ..Default::default()
            },
        ),
        (
            "initial_std_mps",
            TrackConfig {
                initial_std_mps: 0.0,
                ..Default::default()
            },
        ),
        (
            "measurement_floor_mps",
            TrackConfig {
                measurement_floor_mps: f64::INFINITY,
                ..Default::default()
            },
        ),
        (
            "body_from_radar",
            TrackConfig {
                body_from_radar: RigidTransform {
                    rotation: [[2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
                    translation: [0.0; 3],
                },
                ..Default::default()
            },
        ),
    ];
    for (key, cfg) in cases {
        match EgoVelocityFilter::new(cfg) {
            Err(Error::InvalidConfig { key: k, .. }) => assert_eq!(k, key),
            other => panic!("{key}: {other:?}"),
        }
        assert!(smooth_ego_velocities(&cfg, []).is_err());
    }
}

fn any_estimate() -> impl Strategy<Value = Option<EgoVelocity>> {
    (
        prop::array::uniform3(-1e3f64..1e3),
        prop::array::uniform3(0f64..10.0),
        any::<bool>(),
        any::<bool>(),
    )
        .prop_map(|(v, std, planar, present)| {
            let obs = if planar {
                Observability::Planar {
                    unobservable_axis: [0.0, 0.0, 1.0],
                }
            } else {
                Observability::Full
            };
            present.then(|| estimate(v, std, obs))
        })
}

proptest! {
    #[test]
    fn tracking_never_panics_and_stays_finite(
        steps in prop::collection::vec((1e-4f64..3.0, any_estimate()), 0..40),
    ) {
        let mut t = 0.0;
        let timed: Vec<(f64, Option<EgoVelocity>)> = steps
            .into_iter()
            .map(|(dt, e)| {
                t += dt;
                (t, e)
            })
            .collect();
        let track = smooth_ego_velocities(
            &TrackConfig::default(),
            timed.iter().map(|(t, e)| (*t, e.as_ref())),
        )
        .unwrap();
        prop_assert_eq!(track.steps.len(), timed.len());
        let c = track.counts;
        prop_assert_eq!(c.fused + c.started + c.rejected + c.predicted + c.untracked, timed.len());
        for s in track.steps.iter().flatten() {
            prop_assert!(s.velocity.iter().all(|v| v.is_finite()), "{:?}", s);
            for k in 0..3 {
                prop_assert!(s.covariance[k][k] >= 0.0 && s.covariance[k][k].is_finite(), "{:?}", s);
            }
        }
    }
}
