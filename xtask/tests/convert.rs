//! `cargo xtask convert` end to end: the real samples in
//! `../shared/data/real` (skipped with a message when absent) and PCD
//! fixtures written here, each converted, re-opened with tdfa-data and
//! run through the ego-velocity estimator.

#![allow(clippy::unwrap_used)]

mod common;

use std::path::{Path, PathBuf};

use common::convert;

use tdfa_data::Dataset;
use tdfa_data::formats::pcd::{PcdData, write_pcd};
use tdfa_radar::{EgoVelocityEstimator, RadarPoint, RadarScan, scan_rng};

fn real(sub: &str) -> Option<PathBuf> {
    let base = std::env::var_os("TDFA_REAL_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/real"));
    let p = base.join(sub);
    if p.exists() {
        Some(p)
    } else {
        eprintln!("skipping: real radar sample {} not found", p.display());
        None
    }
}

/// Opens the dataset and estimates every scan's ego-velocity; returns
/// (scans, estimates that succeeded, the sequence's scans).
fn estimate_all(root: &Path) -> (usize, usize, Vec<RadarScan>) {
    let ds = Dataset::open(root).unwrap();
    let name = ds.manifest().sequences[0].name.clone();
    let seq = ds.read_sequence(&name).unwrap();
    let est = EgoVelocityEstimator::new(Default::default()).unwrap();
    let ok = seq
        .scans
        .iter()
        .enumerate()
        .filter(|(k, s)| est.estimate(s, &mut scan_rng(0, *k)).is_ok())
        .count();
    (seq.scans.len(), ok, seq.scans)
}

#[test]
fn ti_bag_vod_and_aimotive_samples_convert_to_datasets_that_load() {
    let Some(dir) = real("") else { return };
    let tmp = tempfile::tempdir().unwrap();
    let bag = dir.join("ti-iwr6843-handheld/ti_mmwave_rospkg_demo.bag");
    let bag = bag.to_str().unwrap();

    // A dry run lists the topics and writes nothing.
    let (ok, text) = convert(&["--from", "rosbag", "--input", bag, "--dry-run"]);
    assert!(ok, "{text}");
    assert!(
        text.contains("/ti_mmwave/radar_scan_pcl: sensor_msgs/PointCloud2, 412 messages"),
        "{text}"
    );
    assert!(
        text.contains("--time-topic /sensor_platform/radar_right/trigger"),
        "{text}"
    );

    let out = tmp.path().join("ti");
    let (ok, text) = convert(&[
        "--from",
        "rosbag",
        "--input",
        bag,
        "--time-topic",
        "/sensor_platform/radar_right/trigger",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(ok, "{text}");
    assert!(text.contains("times from the trigger topic 412"), "{text}");
    let (n, estimated, scans) = estimate_all(&out);
    assert_eq!(n, 412);
    assert_eq!(estimated, 412, "every TI scan has an estimate");
    let points: Vec<usize> = scans.iter().map(|s| s.len()).collect();
    assert_eq!(
        (points.iter().min(), points.iter().max()),
        (Some(&19), Some(&87))
    );

    let out = tmp.path().join("vod");
    let input = dir.join("vod-example/radar/training");
    let (ok, text) = convert(&[
        "--from",
        "vod",
        "--input",
        input.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(ok, "{text}");
    assert_eq!(estimate_all(&out).0, 3);
    assert_eq!(estimate_all(&out).1, 3);

    let out = tmp.path().join("aim");
    let input = dir.join("aimotive-highway-night");
    let (ok, text) = convert(&[
        "--from",
        "aimotive",
        "--input",
        input.to_str().unwrap(),
        "--topic",
        "F_LRR_C",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(ok, "{text}");
    assert!(text.contains("timed by box files 50"), "{text}");
    let (n, estimated, scans) = estimate_all(&out);
    assert_eq!((n, estimated), (50, 50));
    // Box timestamps: about 15 Hz.
    let span = scans[49].timestamp_secs() - scans[0].timestamp_secs();
    assert!((3.0..3.6).contains(&span), "{span}");

    // Bad input: one line naming the problem, a failure exit.
    let (ok, text) = convert(&[
        "--from",
        "rosbag",
        "--input",
        bag,
        "--topic",
        "/nope",
        "--dry-run",
    ]);
    assert!(!ok && text.contains("no topic /nope"), "{text}");
    let cut = tmp.path().join("cut.bag");
    std::fs::write(&cut, &std::fs::read(bag).unwrap()[..100_000]).unwrap();
    let (ok, text) = convert(&[
        "--from",
        "rosbag",
        "--input",
        cut.to_str().unwrap(),
        "--dry-run",
    ]);
    assert!(
        !ok && text.contains("cut.bag") && text.contains("byte"),
        "{text}"
    );
}

/// A radar driving along x at 5 m/s past static points: Doppler
/// `-(p . v) / |p|`.
fn drive(k: usize) -> RadarScan {
    let v = [5.0f32, 0.0, 0.0];
    let pts: Vec<RadarPoint> = (0..60)
        .map(|i| {
            let az = -0.8 + 1.6 * i as f32 / 59.0;
            let el = 0.2 * ((i % 7) as f32 / 6.0 - 0.5);
            let r = 10.0 + (i % 5) as f32;
            let (x, y, z) = (
                r * el.cos() * az.cos(),
                r * el.cos() * az.sin(),
                r * el.sin(),
            );
            let v_r = -(x * v[0] + y * v[1] + z * v[2]) / r;
            RadarPoint {
                x,
                y,
                z,
                v_r,
                rcs: k as f32,
            }
        })
        .collect();
    RadarScan::from_points(&pts, 0.0)
}

#[test]
fn pcd_folders_with_tum_poses_and_nuscenes_fields_convert() {
    let tmp = tempfile::tempdir().unwrap();
    let pcds = tmp.path().join("pcd");
    std::fs::create_dir_all(&pcds).unwrap();
    // Names carry microseconds (16 digits), as nuScenes' do: 10 Hz from t = 1000 s.
    for k in 0..20 {
        let us = 1_000_000_000 + 100_000 * k as u64;
        let data = [PcdData::Ascii, PcdData::Binary, PcdData::BinaryCompressed][k % 3];
        write_pcd(&pcds.join(format!("radar__{us:016}.pcd")), &drive(k), data).unwrap();
    }
    // A TUM trajectory from 1000.15 s to 1001.75 s (scans 2..=17), x = 5 (t - 1000).
    let tum = tmp.path().join("poses.tum");
    let text: String = (0..17)
        .map(|k| {
            let t = 1000.15 + 0.1 * k as f64;
            format!("{t} {} 0 0 0 0 0 1\n", 5.0 * (t - 1000.0))
        })
        .collect();
    std::fs::write(&tum, text).unwrap();
    let out = tmp.path().join("ds");
    let (ok, text) = convert(&[
        "--from",
        "pcd-dir",
        "--input",
        pcds.to_str().unwrap(),
        "--poses",
        tum.to_str().unwrap(),
        "--sequence",
        "2-1",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(ok, "{text}");
    assert!(text.contains("16 scans posed, 4 outside"), "{text}");
    let ds = Dataset::open(&out).unwrap();
    assert!((ds.manifest().frame_rate_hz - 10.0).abs() < 1e-6);
    let seq = ds.read_sequence("2-1").unwrap();
    assert_eq!(seq.scans.len(), 16);
    // Scan 5, at 1000.5 s, interpolated between two poses.
    assert!((seq.poses[3].position[0] - 2.5).abs() < 1e-6);
    assert!((seq.scans[0].timestamp_secs() - 1000.2).abs() < 1e-9);
    let (_, ok_count, _) = estimate_all(&out);
    assert_eq!(ok_count, 16);
    let est = EgoVelocityEstimator::new(Default::default()).unwrap();
    let v = est
        .estimate(&seq.scans[0], &mut scan_rng(0, 0))
        .unwrap()
        .velocity;
    assert!((v[0] - 5.0).abs() < 1e-3 && v[1].abs() < 1e-3, "{v:?}");

    // nuScenes: the range rate from (vx, vy) along the point's direction.
    let nu = tmp.path().join("nu");
    std::fs::create_dir_all(&nu).unwrap();
    let head = "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z dyn_prop id rcs vx vy vx_comp vy_comp\nSIZE 4 4 4 1 2 4 4 4 4 4\nTYPE F F F I I F F F F F\nCOUNT 1 1 1 1 1 1 1 1 1 1\nWIDTH 2\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\nDATA ascii\n";
    for k in 0..3 {
        let body = "3 4 0 1 7 5.5 -3 -4 0 0\n6 -8 0 1 8 2.5 -6 8 0 0\n";
        std::fs::write(
            nu.join(format!(
                "n008__RADAR_FRONT__{:016}.pcd",
                1_533_151_603_555_991u64 + 75_000 * k
            )),
            format!("{head}{body}"),
        )
        .unwrap();
    }
    let out = tmp.path().join("nu-ds");
    let (ok, text) = convert(&[
        "--from",
        "nuscenes",
        "--input",
        nu.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(ok, "{text}");
    assert!(text.contains("identity pose"), "{text}");
    let seq = Dataset::open(&out).unwrap().read_sequence("1-1").unwrap();
    assert_eq!(seq.scans.len(), 3);
    // (3, 4) . (-3, -4) / 5 = -5; (6, -8) . (-6, 8) / 10 = -10.
    assert_eq!(seq.scans[0].v_r(), [-5.0, -10.0]);
    assert_eq!(seq.scans[0].rcs(), [5.5, 2.5]);

    // A folder with no PCD file, a name with no number.
    let empty = tmp.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let (ok, text) = convert(&[
        "--from",
        "pcd-dir",
        "--input",
        empty.to_str().unwrap(),
        "--dry-run",
    ]);
    assert!(!ok && text.contains("no scans"), "{text}");
    write_pcd(&empty.join("radar.pcd"), &drive(0), PcdData::Binary).unwrap();
    let (ok, text) = convert(&[
        "--from",
        "pcd-dir",
        "--input",
        empty.to_str().unwrap(),
        "--dry-run",
    ]);
    assert!(!ok && text.contains("no number"), "{text}");
}

#[test]
fn a_bag_with_a_pose_topic_converts_with_its_trajectory() {
    use tdfa_data::Pose;
    use tdfa_data::formats::ros::{encode_odometry, encode_point_cloud2};
    use tdfa_data::formats::rosbag::{BagMessage, Compression, RosTime, encode_bag};

    let tmp = tempfile::tempdir().unwrap();
    let mut msgs = Vec::new();
    // Scans at 10 Hz from t = 50.05 s, odometry at 20 Hz from 50.0 s to 52.0 s:
    // the last scans (after 52.0 s) have no pose.
    for k in 0..25u32 {
        let t = RosTime {
            sec: 50,
            nsec: 50_000_000,
        };
        let t = RosTime {
            sec: t.sec + (t.nsec + k * 100_000_000) / 1_000_000_000,
            nsec: (t.nsec + k * 100_000_000) % 1_000_000_000,
        };
        msgs.push(BagMessage {
            conn: 0,
            topic: "/radar".into(),
            msg_type: "sensor_msgs/PointCloud2".into(),
            time: t,
            data: encode_point_cloud2(&drive(k as usize), k, t, "radar"),
        });
    }
    for k in 0..=40u32 {
        let t = 50.0 + 0.05 * f64::from(k);
        let pose = Pose::planar(t, 5.0 * (t - 50.0), 1.0, 0.0, 0.0);
        msgs.push(BagMessage {
            conn: 1,
            topic: "/odom".into(),
            msg_type: "nav_msgs/Odometry".into(),
            time: RosTime {
                sec: t as u32,
                nsec: ((t.fract()) * 1e9).round() as u32,
            },
            data: encode_odometry(&pose, k, "odom", "base_link"),
        });
    }
    msgs.sort_by_key(|m| m.time);
    let bag = tmp.path().join("odom.bag");
    std::fs::write(&bag, encode_bag(&msgs, Compression::Bz2, 4096).unwrap()).unwrap();
    let out = tmp.path().join("ds");
    let (ok, text) = convert(&[
        "--from",
        "rosbag",
        "--input",
        bag.to_str().unwrap(),
        "--pose-topic",
        "/odom",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(ok, "{text}");
    assert!(text.contains("41 poses on /odom"), "{text}");
    assert!(text.contains("20 scans posed, 5 outside"), "{text}");
    let seq = Dataset::open(&out).unwrap().read_sequence("1-1").unwrap();
    assert_eq!(seq.scans.len(), 20);
    // Scan 3 at 50.35 s: x = 5 * 0.35 between two odometry poses.
    assert!(
        (seq.poses[3].position[0] - 1.75).abs() < 1e-6,
        "{:?}",
        seq.poses[3]
    );
    assert_eq!(seq.poses[3].position[1], 1.0);
    assert_eq!(seq.scans[3].v_r(), drive(3).v_r());
    let (_, ok_count, _) = estimate_all(&out);
    assert_eq!(ok_count, 20);
}
