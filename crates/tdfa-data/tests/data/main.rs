//! Integration tests of tdfa-data: round trips, every malformed-file case,
//! the protocol on a hand-made dataset, windows and tuples.

// Helpers outside #[test] functions may unwrap too: a panic is a failed test.
#![allow(clippy::unwrap_used)]

mod formats;
mod largest_allocation;
mod malformed;
mod mcap;
mod protocol;
mod ros;
mod sets;

use tdfa_data::{MANIFEST_VERSION, Manifest, Pose, SensorInfo, Sequence, SequenceInfo};
use tdfa_radar::{RadarPoint, RadarScan};

/// An empty manifest.
pub fn manifest(name: &str) -> Manifest {
    Manifest {
        format_version: MANIFEST_VERSION,
        name: name.into(),
        frame_rate_hz: 10.0,
        train: vec![],
        train_only_scenarios: vec![],
        validation: vec![],
        reverse: vec![],
        sensor: SensorInfo {
            name: "test".into(),
            azimuth_fov_deg: 112.0,
            elevation_fov_deg: 30.0,
            max_range_m: 70.0,
        },
        sequences: vec![],
    }
}

/// A sequence of `n` scans with `points(i)` points each, driving along x at
/// 1 m a scan from `x0`, heading `yaw`.
pub fn sequence(
    name: &str,
    scenario: u32,
    traversal: u32,
    n: usize,
    x0: f64,
    yaw: f64,
    labels: bool,
) -> Sequence {
    let scans: Vec<RadarScan> = (0..n)
        .map(|i| {
            let pts: Vec<RadarPoint> = (0..(i % 7) * 3)
                .map(|k| RadarPoint {
                    x: 1.0 + k as f32,
                    y: -(k as f32) * 0.5,
                    z: 0.25 * k as f32,
                    v_r: -1.5 + 0.1 * k as f32,
                    rcs: k as f32 - 3.0,
                })
                .collect();
            RadarScan::from_points(&pts, 100.0 + 0.1 * i as f64)
        })
        .collect();
    let poses = (0..n)
        .map(|i| {
            Pose::planar(
                100.0 + 0.1 * i as f64,
                x0 + yaw.cos() * i as f64,
                yaw.sin() * i as f64,
                0.0,
                yaw,
            )
        })
        .collect();
    let label_arrays = labels.then(|| {
        scans
            .iter()
            .map(|s| (0..s.len()).map(|k| (k % 4) as u8).collect())
            .collect()
    });
    Sequence {
        info: SequenceInfo {
            name: name.into(),
            scenario,
            traversal,
            scans: n,
            ego_velocity: false,
            labels,
        },
        ego_velocity: Some((0..n).map(|i| [10.0, 0.0, 0.01 * i as f64]).collect()),
        scans,
        poses,
        labels: label_arrays,
    }
}
