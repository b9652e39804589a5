//! `ego_velocity`: RANSAC ego-velocity on 500-point scans with 30 % dynamic
//! points (0.05 m/s Doppler noise, +-56 deg x +-15 deg field of view), one
//! scan on one thread, and the rayon batch API over 256 scans.
//!
//! Before timing it prints the median error over the benchmark's scans, so
//! that speed is never quoted without the accuracy it came with.
//!
//! `one_scan/angle_noise` is the refit corrected for angle noise, on
//! scans whose angles carry it (1 deg azimuth, 2 deg elevation, the scene
//! centred 5 deg above the boresight); the plain refit's accuracy on those
//! scans is printed beside it.
//!
//! `track/*` is the sequence filter on the corrected estimates of 256
//! noisy-angle scans 0.1 s apart (a smooth speed profile): one online
//! filter step, and the offline smoother over all 256. Their RMS error
//! against each scan's own is printed first.

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use std::hint::black_box;
use tdfa_radar::synthetic::{SyntheticScanConfig, synthetic_scan};
use tdfa_radar::{
    AngleNoise, EgoVelocity, EgoVelocityConfig, EgoVelocityEstimator, EgoVelocityFilter, RadarScan,
    RefitMethod, TrackConfig, scan_rng, smooth_ego_velocities,
};

const SCANS: usize = 256;

/// The angle noise of [`noisy_angles`] scans.
const AZIMUTH_NOISE_DEG: f64 = 1.0;
const ELEVATION_NOISE_DEG: f64 = 2.0;

fn scans() -> (Vec<RadarScan>, Vec<[f64; 3]>) {
    scans_with(|cfg| cfg)
}

fn noisy_angles(cfg: SyntheticScanConfig) -> SyntheticScanConfig {
    SyntheticScanConfig {
        elevation_centre_rad: 5f64.to_radians(),
        elevation_half_fov_rad: 10f64.to_radians(),
        azimuth_noise_rad: AZIMUTH_NOISE_DEG.to_radians(),
        elevation_noise_rad: ELEVATION_NOISE_DEG.to_radians(),
        ..cfg
    }
}

fn scans_with(
    adapt: impl Fn(SyntheticScanConfig) -> SyntheticScanConfig,
) -> (Vec<RadarScan>, Vec<[f64; 3]>) {
    (0..SCANS)
        .map(|i| {
            let t = i as f64;
            let cfg = adapt(SyntheticScanConfig {
                points: 500,
                dynamic_fraction: 0.3,
                ego_velocity: [
                    3.0 + 12.0 * (0.5 + 0.5 * (1.3 * t).sin()),
                    (0.7 * t).cos(),
                    0.2 * (t).sin(),
                ],
                ..Default::default()
            });
            let s = synthetic_scan(&cfg, &mut scan_rng(2024, i));
            (s.scan, s.ego_velocity)
        })
        .unzip()
}

fn report_accuracy(
    name: &str,
    est: &EgoVelocityEstimator,
    scans: &[RadarScan],
    truth: &[[f64; 3]],
) {
    let mut errors: Vec<f64> = est
        .estimate_batch(scans, 7)
        .iter()
        .zip(truth)
        .map(|(r, t)| match r {
            Ok(e) => (0..3)
                .map(|k| (e.velocity[k] - t[k]).powi(2))
                .sum::<f64>()
                .sqrt(),
            Err(_) => f64::INFINITY,
        })
        .collect();
    errors.sort_by(f64::total_cmp);
    let iterations: usize = est
        .estimate_batch(scans, 7)
        .iter()
        .filter_map(|r| r.as_ref().ok().map(|e| e.iterations))
        .sum();
    eprintln!(
        "{name}: median error {:.4} m/s, p95 {:.4} m/s, mean RANSAC iterations {:.1} over {} scans",
        errors[errors.len() / 2],
        errors[errors.len() * 95 / 100],
        iterations as f64 / scans.len() as f64,
        scans.len()
    );
}

fn bench(c: &mut Criterion) {
    let plain = || EgoVelocityEstimator::new(EgoVelocityConfig::default());
    let corrected = EgoVelocityEstimator::new(EgoVelocityConfig {
        angle_noise: Some(AngleNoise {
            azimuth_rad: AZIMUTH_NOISE_DEG.to_radians(),
            elevation_rad: ELEVATION_NOISE_DEG.to_radians(),
            snr: None,
            doppler_mps: 0.05,
        }),
        ..Default::default()
    });
    let normal = EgoVelocityEstimator::new(EgoVelocityConfig {
        refit: RefitMethod::NormalEquations,
        ..Default::default()
    });
    let (scans, truth) = scans();
    let (noisy, noisy_truth) = scans_with(noisy_angles);
    // Each variant with the scans it is timed on.
    let variants = [
        ("qr", plain(), &scans, &truth),
        ("normal_equations", normal, &scans, &truth),
        ("angle_noise", corrected, &noisy, &noisy_truth),
        ("qr_noisy_angles", plain(), &noisy, &noisy_truth),
    ];
    let mut group = c.benchmark_group("ego_velocity");
    for (name, est, scans, truth) in &variants {
        let est = est.as_ref().expect("valid config");
        report_accuracy(name, est, scans, truth);
        group.throughput(Throughput::Elements(1));
        group.bench_function(BenchmarkId::new("one_scan", name), |b| {
            let mut i = 0;
            b.iter(|| {
                i = (i + 1) % SCANS;
                black_box(est.estimate(black_box(&scans[i]), &mut scan_rng(7, i)))
            })
        });
    }
    let est = plain().expect("valid config");
    group.throughput(Throughput::Elements(SCANS as u64));
    for threads in [1, 2] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .expect("thread pool");
        group.bench_function(
            BenchmarkId::new("batch_256", format!("{threads}_threads")),
            |b| b.iter(|| pool.install(|| black_box(est.estimate_batch(black_box(&scans), 7)))),
        );
    }
    group.finish();
    bench_track(c, variants[2].1.as_ref().expect("valid config"));
}

/// The filter and the smoother over a sequence of corrected estimates.
fn bench_track(c: &mut Criterion, est: &EgoVelocityEstimator) {
    let (estimates, truth): (Vec<(f64, EgoVelocity)>, Vec<[f64; 3]>) = (0..SCANS)
        .map(|i| {
            let t = 0.1 * i as f64;
            let v = [8.0 + 3.0 * (0.3 * t).sin(), 0.3 * (0.2 * t).cos(), 0.0];
            let cfg = noisy_angles(SyntheticScanConfig {
                ego_velocity: v,
                timestamp_secs: t,
                ..Default::default()
            });
            let s = synthetic_scan(&cfg, &mut scan_rng(2025, i));
            let e = est
                .estimate(&s.scan, &mut scan_rng(7, i))
                .expect("an estimate");
            ((t, e), v)
        })
        .unzip();
    let config = TrackConfig::default();
    let smooth = || {
        smooth_ego_velocities(&config, estimates.iter().map(|(t, e)| (*t, Some(e))))
            .expect("increasing times")
    };
    let rms = |v: &mut dyn Iterator<Item = [f64; 3]>| {
        let s: f64 = v
            .zip(&truth)
            .map(|(a, b)| (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>())
            .sum();
        (s / SCANS as f64).sqrt()
    };
    let mut filter = EgoVelocityFilter::new(config).expect("valid config");
    let filtered = rms(&mut estimates.iter().map(|(t, e)| {
        filter
            .update(*t, Some(e))
            .expect("increasing times")
            .expect("tracked")
            .velocity
    }));
    let track = smooth();
    eprintln!(
        "track: RMS 3D error per scan {:.4}, filtered {filtered:.4}, smoothed {:.4} m/s over {SCANS} scans; {:?}",
        rms(&mut estimates.iter().map(|(_, e)| e.velocity)),
        rms(&mut track.steps.iter().map(|s| s.expect("tracked").velocity)),
        track.counts
    );
    let mut group = c.benchmark_group("track");
    group.throughput(Throughput::Elements(1));
    group.bench_function("filter_step", |b| {
        let mut filter = EgoVelocityFilter::new(config).expect("valid config");
        let (mut i, mut t0) = (0, 0.0);
        b.iter(|| {
            // Times must increase: each pass over the sequence goes on
            // from where the last ended.
            if i == SCANS {
                i = 0;
                t0 += 0.1 * SCANS as f64;
            }
            let (t, e) = &estimates[i];
            i += 1;
            black_box(filter.update(t0 + t, Some(black_box(e))))
        })
    });
    group.throughput(Throughput::Elements(SCANS as u64));
    group.bench_function("smooth_256", |b| b.iter(|| black_box(smooth())));
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
