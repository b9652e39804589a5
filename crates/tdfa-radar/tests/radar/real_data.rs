//! Real sensors: View-of-Delft (ZF FRGen21) and aiMotive (two Smartmicro
//! long-range radars), read by tdfa-data's readers (a dev-dependency).

use anyhow::{Context, Result};
use tdfa_radar::{
    DynamicSplit, EgoVelocity, EgoVelocityFilter, Observability, RigidTransform, TrackConfig,
    TrackedVelocity, body_velocity_from_radar, scan_rng, smooth_ego_velocities,
};

use tdfa_data::formats::{aimotive, vod};

use crate::truth::ego_velocity_truth;
use crate::{check_invariants, estimator, norm_diff};

#[test]
fn vod_ego_velocity_matches_compensated_doppler_and_dynamic_split_has_f1_above_0_9() -> Result<()> {
    let Some(dir) = crate::real_data_dir("vod-example/radar/training/velodyne") else {
        return Ok(());
    };
    // The folder's README: least squares on v_r - v_r_compensated gives these.
    let published = [
        ("00549", [1.919, 0.030, -0.021]),
        ("01047", [2.939, -0.536, -0.085]),
        ("01201", [2.606, 0.135, 0.089]),
    ];
    let est = estimator();
    for (frame, readme_v) in published {
        let vod = vod::read_radar_bin(&dir.join(format!("{frame}.bin")), 0.0)?;
        let truth = ego_velocity_truth(&vod).context("degenerate VoD scan")?;
        assert!(
            norm_diff(truth, readme_v) < 0.002,
            "{frame}: ground truth {truth:?}"
        );

        let got = est.estimate(&vod.scan, &mut scan_rng(0, 0))?;
        check_invariants(&vod.scan, &got, 0.15);
        let err = norm_diff(got.velocity, truth);
        eprintln!(
            "VoD {frame}: estimate {:?}, truth {truth:.3?}, error {err:.4} m/s, {} of {} inliers, condition {:.1}, {:?}",
            got.velocity.map(|v| (v * 1000.0).round() / 1000.0),
            got.inliers.len(),
            vod.scan.len(),
            got.condition_number,
            got.observability
        );
        assert!(err < 0.05, "{frame}: error {err} m/s");

        // The labels call a point moving above 0.5 m/s of compensated
        // Doppler; 8-10 % of each scan lies between 0.15 (the RANSAC inlier
        // threshold) and 0.5, so the split is scored at the labels' own
        // threshold, and reported at the estimator's.
        let f1_at = |threshold: f64| {
            let split = DynamicSplit::by_velocity(&vod.scan, got.velocity, threshold);
            let (mut tp, mut fp, mut fneg) = (0, 0, 0);
            for (i, c) in vod.v_r_compensated.iter().enumerate() {
                let moving = c.abs() > 0.5;
                let flagged = split.dynamic_indices.binary_search(&i).is_ok();
                match (moving, flagged) {
                    (true, true) => tp += 1,
                    (false, true) => fp += 1,
                    (true, false) => fneg += 1,
                    _ => {}
                }
            }
            2.0 * tp as f64 / (2 * tp + fp + fneg) as f64
        };
        let (f1, f1_inlier) = (f1_at(0.5), f1_at(est.config().inlier_threshold_mps));
        eprintln!(
            "VoD {frame}: dynamic split F1 {f1:.3} at 0.5 m/s, {f1_inlier:.3} at the inlier threshold"
        );
        assert!(f1 >= 0.9, "{frame}: F1 {f1}");
    }
    Ok(())
}

fn body_from_sensor(
    calib: &std::collections::BTreeMap<String, [[f64; 4]; 4]>,
    sensor: &str,
) -> Result<RigidTransform> {
    let m = calib
        .get(sensor)
        .with_context(|| format!("no RT_body_from_sensor for {sensor}"))?;
    Ok(RigidTransform::from_matrix4(m)?)
}

/// A frame's time with the front and the back radar's estimates.
type Timed = (f64, EgoVelocity, EgoVelocity);

#[test]
fn aimotive_front_and_back_radars_agree_in_the_body_frame() -> Result<()> {
    let Some(dir) = crate::real_data_dir("aimotive-highway-night") else {
        return Ok(());
    };
    let calib_path = dir.join("sensor/calibration/calibration.json");
    let calib = aimotive::read_calibration(&calib_path)?;
    let front_tf = body_from_sensor(&calib, "F_LRR_C")?;
    let back_tf = body_from_sensor(&calib, "B_LRR_C")?;
    // Neither radar has an elevation field of view: their elevations are
    // noise, and the frames are read in the horizontal plane.
    let fov = aimotive::read_fields_of_view(&calib_path)?;
    assert_eq!(fov.get("F_LRR_C"), Some(&(120.0, 0.0)));
    assert_eq!(fov.get("B_LRR_C"), Some(&(120.0, 0.0)));
    let flat = aimotive::Elevation::Ignored;
    let mut frames: Vec<_> = std::fs::read_dir(dir.join("sensor/radar/F_LRR_C"))?
        .filter_map(|e| e.ok().map(|e| e.file_name().to_string_lossy().into_owned()))
        .filter(|n| n.ends_with(".json"))
        .collect();
    frames.sort();
    assert_eq!(frames.len(), 50);
    let est = estimator();
    let mut diffs = Vec::new();
    let mut estimates: Vec<Timed> = Vec::new();
    for (k, name) in frames.iter().enumerate() {
        let id = name.trim_start_matches("F_LRR_C_");
        let id = id.trim_end_matches(".json");
        let t = aimotive::read_frame_timestamp(
            &dir.join(format!("dynamic/box/3d_body/frame_{id}.json")),
        )?;
        let front = aimotive::read_radar_frame_with(
            &dir.join("sensor/radar/F_LRR_C").join(name),
            0.0,
            flat,
        )?;
        let back = aimotive::read_radar_frame_with(
            &dir.join(format!("sensor/radar/B_LRR_C/B_LRR_C_{id}.json")),
            0.0,
            flat,
        )?;
        let f = est.estimate(&front, &mut scan_rng(k as u64, 0))?;
        let b = est.estimate(&back, &mut scan_rng(k as u64, 1))?;
        check_invariants(&front, &f, 0.15);
        check_invariants(&back, &b, 0.15);
        // No elevation field of view: vz is not observable from either radar.
        assert!(
            matches!(f.observability, Observability::Planar { .. }),
            "{name}: {f:?}"
        );
        assert!(
            matches!(b.observability, Observability::Planar { .. }),
            "{name}: {b:?}"
        );
        let fb = f.to_body(&front_tf, None).velocity;
        let bb = b.to_body(&back_tf, None).velocity;
        // Compare what both observe: the horizontal velocity. Forward speed
        // is well determined by both (points straight ahead and behind).
        assert!(
            (fb[0] - bb[0]).abs() < 0.1,
            "{name}: front {fb:?} vs back {bb:?}"
        );
        assert!(fb[0] > 25.0, "{name}: front {fb:?}");
        diffs.push([fb[0] - bb[0], fb[1] - bb[1]]);
        estimates.push((t, f, b));
    }
    let norm = |d: [f64; 2]| (d[0] * d[0] + d[1] * d[1]).sqrt();
    let mut sorted: Vec<f64> = diffs.iter().map(|&d| norm(d)).collect();
    sorted.sort_by(f64::total_cmp);
    let within = sorted.iter().filter(|&&d| d < 0.3).count();
    // The mean front-back difference is a constant offset, not per-frame
    // noise: in vy it is what a yaw rate of about 0.02 rad/s (the radars
    // are 4.9 m apart; the sample has no IMU) or a 0.2 deg azimuth
    // calibration error would give at 30 m/s. The other road users' boxes
    // put the road's radius at about 15 km (0.002 rad/s), which leaves the
    // calibration. Per scan, 2 of the 50 frames are off by more than 0.3;
    // over the sequence (below) none is.
    let mean = [0, 1].map(|c| diffs.iter().map(|d| d[c]).sum::<f64>() / diffs.len() as f64);
    let worst_centred = diffs
        .iter()
        .map(|d| norm([d[0] - mean[0], d[1] - mean[1]]))
        .fold(0.0, f64::max);
    eprintln!(
        "aiMotive, 50 frames: front vs back body-frame horizontal velocity differ by median {:.3}, max {:.3} m/s; {within} of 50 within 0.3; mean offset ({:.3}, {:.3}); max about that offset {worst_centred:.3}",
        sorted[25], sorted[49], mean[0], mean[1]
    );
    // Measured with elevations ignored: median 0.147, max 0.338, 48 of 50
    // within 0.3, mean offset (0.010, -0.092), 0.275 about it; with the
    // noisy elevations used, 0.122, 0.374, 45 of 50, (0.004, -0.108), 0.297.
    // The frame-to-frame differences are uncorrelated (lag-1 correlation
    // -0.07 in vy): noise, not a varying yaw rate.
    assert!(sorted[25] < 0.16, "median {}", sorted[25]);
    assert!(within >= 48, "only {within} of 50 frames within 0.3 m/s");
    assert!(sorted[49] < 0.4, "max {}", sorted[49]);
    assert!(worst_centred < 0.3, "per-frame spread {worst_centred}");

    // Over the sequence (15 Hz), each radar's estimates filtered (online)
    // and smoothed (offline) on their own, with the acceleration's spread
    // given in the body frame (TrackConfig's road-vehicle default): the
    // per-frame noise averages out, the constant offset stays.
    let config = |tf: &RigidTransform| TrackConfig {
        body_from_radar: *tf,
        ..Default::default()
    };
    fn front_of(e: &Timed) -> &EgoVelocity {
        &e.1
    }
    fn back_of(e: &Timed) -> &EgoVelocity {
        &e.2
    }
    let pick: [fn(&Timed) -> &EgoVelocity; 2] = [front_of, back_of];
    let mut filtered = Vec::new();
    for (k, tf) in [&front_tf, &back_tf].into_iter().enumerate() {
        let mut filter = EgoVelocityFilter::new(config(tf))?;
        let mut steps = Vec::new();
        for e in &estimates {
            steps.push(filter.update(e.0, Some(pick[k](e)))?);
        }
        filtered.push(steps);
    }
    let smoothed = [&front_tf, &back_tf]
        .into_iter()
        .enumerate()
        .map(|(k, tf)| {
            let track = smooth_ego_velocities(
                &config(tf),
                estimates.iter().map(|e| (e.0, Some(pick[k](e)))),
            )?;
            // One track, every later estimate fused: no gap, no jump.
            assert_eq!(track.counts.started, 1, "{:?}", track.counts);
            assert_eq!(track.counts.fused, 49, "{:?}", track.counts);
            Ok(track.steps)
        })
        .collect::<Result<Vec<_>>>()?;
    let agreement = |front: &[Option<TrackedVelocity>], back: &[Option<TrackedVelocity>]| {
        let mut d: Vec<f64> = front
            .iter()
            .zip(back)
            .map(|(f, b)| {
                let (f, b) = (f.expect("tracked"), b.expect("tracked"));
                let fb = body_velocity_from_radar(&front_tf, f.velocity, None);
                let bb = body_velocity_from_radar(&back_tf, b.velocity, None);
                (fb[0] - bb[0]).hypot(fb[1] - bb[1])
            })
            .collect();
        d.sort_by(f64::total_cmp);
        let within = d.iter().filter(|&&v| v < 0.3).count();
        (d[25], d[49], within)
    };
    let (f_median, f_max, f_within) = agreement(&filtered[0], &filtered[1]);
    let (s_median, s_max, s_within) = agreement(&smoothed[0], &smoothed[1]);
    eprintln!(
        "aiMotive over the sequence: filtered median {f_median:.3}, max {f_max:.3} m/s, {f_within} of 50 within 0.3; smoothed {s_median:.3}, {s_max:.3}, {s_within} of 50"
    );
    // Measured: filtered 0.103, 0.290, 50 of 50; smoothed 0.086, 0.266, 50
    // of 50. With 2 m/s^2 of lateral acceleration in the model instead of
    // 1, 48 and 49 of 50; with 0.5, 50 and 50 (max 0.257, 0.216).
    assert_eq!(s_within, 50, "smoothed: max {s_max}");
    assert!(f_within >= 49, "filtered: {f_within} of 50, max {f_max}");
    assert!(s_median < sorted[25], "smoothed median {s_median}");
    Ok(())
}
