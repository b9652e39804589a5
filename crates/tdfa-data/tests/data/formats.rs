use std::path::{Path, PathBuf};

use tdfa_data::Error;
use tdfa_data::formats::ros::RadarTopic;
use tdfa_data::formats::{aimotive, poses, rosbag, vod};

/// `../shared/data/real/<sub>` (or `$TDFA_REAL_DATA/<sub>`), or `None` with a message.
pub(crate) fn real(sub: &str) -> Option<PathBuf> {
    let base = std::env::var_os("TDFA_REAL_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/real"));
    let dir = base.join(sub);
    if dir.exists() {
        Some(dir)
    } else {
        eprintln!("skipping: real radar sample {} not found", dir.display());
        None
    }
}

#[test]
fn vod_scans_calibration_and_poses() {
    let Some(dir) = real("vod-example/radar/training") else {
        return;
    };
    for (frame, points) in [("00549", 322), ("01047", 352), ("01201", 242)] {
        let s = vod::read_radar_bin(&dir.join(format!("velodyne/{frame}.bin")), 0.0).unwrap();
        assert_eq!(s.scan.len(), points);
        assert_eq!(s.v_r_compensated.len(), points);
        // 13-17 % of each scan moves (the folder's README).
        let moving =
            s.v_r_compensated.iter().filter(|v| v.abs() > 0.5).count() as f64 / points as f64;
        assert!((0.1..0.2).contains(&moving), "{frame}: {moving}");
        let calib = vod::read_kitti_calib(&dir.join(format!("calib/{frame}.txt"))).unwrap();
        let m = calib.radar_to_camera().unwrap();
        assert!((m[0][1] + 0.9997468).abs() < 1e-6 || frame != "00549");
        let pose = vod::read_pose_json(&dir.join(format!("pose/{frame}.json"))).unwrap();
        assert!(pose.contains_key("odomToCamera") && pose.contains_key("mapToCamera"));
    }
}

#[test]
fn aimotive_frames_and_calibration() {
    let Some(dir) = real("aimotive-highway-night") else {
        return;
    };
    let calib =
        aimotive::read_calibration(&dir.join("sensor/calibration/calibration.json")).unwrap();
    assert!((calib["F_LRR_C"][0][3] - 3.8125999).abs() < 1e-9);
    assert!(calib.contains_key("B_LRR_C"));
    for sensor in ["F_LRR_C", "B_LRR_C"] {
        let mut n = 0;
        for e in std::fs::read_dir(dir.join("sensor/radar").join(sensor)).unwrap() {
            let scan = aimotive::read_radar_frame(&e.unwrap().path(), 0.0).unwrap();
            assert!((20..=60).contains(&scan.len()), "{}", scan.len());
            n += 1;
        }
        assert_eq!(n, 50);
    }
    // No elevation field of view: the sequence reader ignores elevations,
    // keeping each target's range and azimuth.
    let fov =
        aimotive::read_fields_of_view(&dir.join("sensor/calibration/calibration.json")).unwrap();
    assert_eq!(fov["F_LRR_C"], (120.0, 0.0));
    let seq = aimotive::read_radar_sequence(&dir, "F_LRR_C", 15.0).unwrap();
    assert_eq!(seq.elevation, aimotive::Elevation::Ignored);
    assert_eq!((seq.scans.len(), seq.timed_by_boxes), (50, 50));
    let first = dir.join("sensor/radar/F_LRR_C/F_LRR_C_0033643.json");
    assert_eq!(
        aimotive::elevation_for_frame(&first).unwrap(),
        aimotive::Elevation::Ignored
    );
    let elsewhere = tempfile::tempdir().unwrap();
    let copy = elsewhere.path().join("frame.json");
    std::fs::copy(&first, &copy).unwrap();
    assert_eq!(
        aimotive::elevation_for_frame(&copy).unwrap(),
        aimotive::Elevation::Measured
    );
    let measured = aimotive::read_radar_frame(&first, 0.0).unwrap();
    let flat = &seq.scans[0];
    assert!(flat.z().iter().all(|&z| z == 0.0));
    assert!(measured.z().iter().any(|&z| z != 0.0));
    for i in 0..flat.len() {
        let r = |s: &tdfa_radar::RadarScan| {
            (s.x()[i].powi(2) + s.y()[i].powi(2) + s.z()[i].powi(2)).sqrt()
        };
        assert!((r(flat) - r(&measured)).abs() < 1e-3);
        let az = |s: &tdfa_radar::RadarScan| s.y()[i].atan2(s.x()[i]);
        assert!((az(flat) - az(&measured)).abs() < 1e-5);
    }
}

#[test]
fn real_samples_cut_or_flipped_never_panic() {
    let Some(dir) = real("") else { return };
    let tmp = tempfile::tempdir().unwrap();
    let files = [
        dir.join("vod-example/radar/training/velodyne/00549.bin"),
        dir.join("vod-example/radar/training/calib/00549.txt"),
        dir.join("vod-example/radar/training/pose/00549.json"),
        dir.join("aimotive-highway-night/sensor/calibration/calibration.json"),
        dir.join("aimotive-highway-night/sensor/radar/F_LRR_C/F_LRR_C_0033643.json"),
        dir.join("ti-iwr6843-handheld/ti_mmwave_rospkg_demo.bag"),
    ];
    for f in files {
        let Ok(good) = std::fs::read(&f) else {
            continue;
        };
        let path = tmp.path().join("x");
        let step = (good.len() / 97).max(1);
        for cut in (0..good.len()).step_by(step) {
            for flip in [None, Some(cut / 2)] {
                let mut b = good[..cut].to_vec();
                if let Some(i) = flip.filter(|&i| i < b.len()) {
                    b[i] ^= 0x5A;
                }
                std::fs::write(&path, &b).unwrap();
                // Ok or a typed error; a panic fails the test.
                let _ = vod::read_radar_bin(&path, 0.0);
                let _ = vod::read_kitti_calib(&path);
                let _ = vod::read_pose_json(&path);
                let _ = aimotive::read_radar_frame(&path, 0.0);
                let _ = aimotive::read_calibration(&path);
                let _ = aimotive::read_fields_of_view(&path);
                let mut topic = RadarTopic::new("/ti_mmwave/radar_scan_pcl");
                topic.time_topic = Some("/sensor_platform/radar_right/trigger".into());
                let bag = rosbag::read_radar_scans(&path, &topic);
                // A cut bag never reads: it always loses a record, or
                // the index that the bag header points at.
                assert!(bag.is_err(), "cut at {cut}");
            }
        }
    }
    // No cut or flip made a reader allocate what a broken length claimed.
    let largest = crate::largest_allocation::largest();
    eprintln!("largest single allocation so far: {largest} bytes");
    assert!(
        largest < crate::largest_allocation::BOUND,
        "{largest} bytes at once"
    );
    // A VoD file with a partial point names its offset.
    let path = tmp.path().join("part.bin");
    std::fs::write(&path, vec![0u8; 28 * 3 + 5]).unwrap();
    assert!(matches!(
        vod::read_radar_bin(&path, 0.0),
        Err(Error::Corrupt { offset: 84, .. })
    ));
}

#[test]
fn tum_kitti_and_gps_poses_from_fixtures() {
    let tmp = tempfile::tempdir().unwrap();
    let tum = tmp.path().join("traj.tum");
    std::fs::write(&tum, "# t x y z qx qy qz qw\n1.0 1 2 3 0 0 0 1\n1.1 2 2 3 0 0 0.7071067811865476 0.7071067811865476\n").unwrap();
    let p = poses::read_tum(&tum).unwrap();
    assert_eq!(p.len(), 2);
    assert!((p[1].yaw() - std::f64::consts::FRAC_PI_2).abs() < 1e-9);
    std::fs::write(&tum, "1.0 1 2 3 0 0 0\n").unwrap();
    assert!(matches!(
        poses::read_tum(&tum),
        Err(Error::Corrupt { offset: 0, .. })
    ));
    std::fs::write(&tum, "1.0 1 2 3 0 0 0 1\n2.0 1 2 NaN 0 0 0 1\n").unwrap();
    assert!(matches!(
        poses::read_tum(&tum),
        Err(Error::Corrupt { offset: 18, .. })
    ));

    let kitti = tmp.path().join("poses.txt");
    // A 90 deg yaw: x' = -y, y' = x.
    std::fs::write(
        &kitti,
        "1 0 0 0 0 1 0 0 0 0 1 0\n0 -1 0 5 1 0 0 6 0 0 1 0\n",
    )
    .unwrap();
    let k = poses::read_kitti(&kitti, None, 10.0).unwrap();
    assert_eq!(k[1].position, [5.0, 6.0, 0.0]);
    assert!((k[1].yaw() - std::f64::consts::FRAC_PI_2).abs() < 1e-9);
    assert!((k[1].timestamp_secs - 0.1).abs() < 1e-12);
    std::fs::write(&kitti, "2 0 0 0 0 1 0 0 0 0 1 0\n").unwrap();
    assert!(poses::read_kitti(&kitti, None, 10.0).is_err());

    let gps = tmp.path().join("gps.csv");
    // 0.001 deg of latitude is about 110.6 m north at 52 deg.
    std::fs::write(
        &gps,
        "timestamp,lat,lon,alt\n0,52.0,4.36,0\n1,52.001,4.36,0\n2,52.0,4.361,10\n",
    )
    .unwrap();
    let g = poses::read_gps_csv(&gps).unwrap();
    assert_eq!(g[0].1, [0.0, 0.0, 0.0]);
    assert!(
        (g[1].1[1] - 111.3).abs() < 1.0 && g[1].1[0].abs() < 0.01,
        "{:?}",
        g[1]
    );
    assert!(
        (g[2].1[0] - 68.6).abs() < 1.0 && (g[2].1[2] - 10.0).abs() < 0.05,
        "{:?}",
        g[2]
    );
    std::fs::write(&gps, "timestamp,lat,lon,alt\n0,95.0,4.36,0\n").unwrap();
    assert!(matches!(
        poses::read_gps_csv(&gps),
        Err(Error::Corrupt { .. })
    ));
}

#[test]
fn vod_folder_becomes_a_dataset_that_loads() {
    let Some(dir) = real("vod-example/radar/training") else {
        return;
    };
    let info = tdfa_data::SequenceInfo {
        name: "1-1".into(),
        scenario: 1,
        traversal: 1,
        scans: 0,
        ego_velocity: false,
        labels: false,
    };
    let seq = vod::read_sequence(&dir, info, 10.0).unwrap();
    assert_eq!(seq.scans.len(), 3);
    // The three frames (549, 1047, 1201) lie metres apart along the drive.
    let d = seq.poses[0].planar_distance(&seq.poses[2]);
    assert!(d > 5.0 && d < 500.0, "{d}");
    let out = tempfile::tempdir().unwrap();
    let mut m = crate::manifest("vod");
    m.train = vec!["1-1".into()];
    tdfa_data::Dataset::write(out.path(), m, std::slice::from_ref(&seq)).unwrap();
    let back = tdfa_data::Dataset::open(out.path())
        .unwrap()
        .read_sequence("1-1")
        .unwrap();
    assert_eq!(back.scans, seq.scans);
}

mod pcd_fixtures {
    use tdfa_data::Error;
    use tdfa_data::formats::pcd::{FieldMap, parse_pcd};

    const PTS: [[f32; 5]; 3] = [
        [3.0, 4.0, 0.5, -1.25, 7.0],
        [10.0, -2.0, 1.0, 0.5, -3.0],
        [1.0, 1.0, 0.0, 2.0, 0.0],
    ];

    fn header(data: &str, n: usize) -> String {
        format!(
            "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z velocity rcs\nSIZE 4 4 4 4 4\nTYPE F F F F F\nCOUNT 1 1 1 1 1\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n"
        )
    }

    fn ascii() -> Vec<u8> {
        let mut s = header("ascii", 3);
        for p in PTS {
            s.push_str(&format!("{} {} {} {} {}\n", p[0], p[1], p[2], p[3], p[4]));
        }
        s.into_bytes()
    }

    fn binary() -> Vec<u8> {
        let mut b = header("binary", 3).into_bytes();
        for p in PTS {
            for v in p {
                b.extend_from_slice(&v.to_le_bytes());
            }
        }
        b
    }

    /// binary_compressed with LZF literal runs (a valid, if unambitious, stream).
    fn compressed() -> Vec<u8> {
        let mut raw = Vec::new();
        for k in 0..5 {
            for p in PTS {
                raw.extend_from_slice(&p[k].to_le_bytes());
            }
        }
        let mut lzf = Vec::new();
        for chunk in raw.chunks(32) {
            lzf.push((chunk.len() - 1) as u8);
            lzf.extend_from_slice(chunk);
        }
        let mut b = header("binary_compressed", 3).into_bytes();
        b.extend_from_slice(&(lzf.len() as u32).to_le_bytes());
        b.extend_from_slice(&(raw.len() as u32).to_le_bytes());
        b.extend_from_slice(&lzf);
        b
    }

    #[test]
    fn every_encoding_gives_the_same_points() {
        let path = std::path::Path::new("fixture.pcd");
        for (what, bytes) in [
            ("ascii", ascii()),
            ("binary", binary()),
            ("binary_compressed", compressed()),
        ] {
            let scan = parse_pcd(path, &bytes, &FieldMap::default(), 1.5).unwrap();
            assert_eq!(scan.len(), 3, "{what}");
            for (i, p) in PTS.iter().enumerate() {
                let q = scan.point(i).unwrap();
                assert_eq!([q.x, q.y, q.z, q.v_r, q.rcs], *p, "{what}");
            }
            // Cut anywhere, or with a byte flipped: Ok or a typed error, never a panic.
            for cut in 0..bytes.len() {
                let _ = parse_pcd(path, &bytes[..cut], &FieldMap::default(), 0.0);
                let mut b = bytes.clone();
                b[cut] ^= 0xA5;
                let _ = parse_pcd(path, &b, &FieldMap::default(), 0.0);
            }
        }
    }

    #[test]
    fn lzf_back_references_decode() {
        // "abcdefgh" then a reference to all 8 bytes: (len 8 - 2) << 5 | offset-1 high, offset-1 low.
        let raw: Vec<u8> = b"abcdefghabcdefgh".to_vec();
        let lzf = [vec![7u8], b"abcdefgh".to_vec(), vec![(6 << 5) as u8, 7]].concat();
        let mut b = "VERSION 0.7\nFIELDS x y\nSIZE 4 4\nTYPE U U\nCOUNT 1 1\nPOINTS 2\nDATA binary_compressed\n".as_bytes().to_vec();
        b.extend_from_slice(&(lzf.len() as u32).to_le_bytes());
        b.extend_from_slice(&(raw.len() as u32).to_le_bytes());
        b.extend_from_slice(&lzf);
        let map = FieldMap::Named {
            doppler: vec!["y".into()],
            rcs: vec![],
        };
        let scan = parse_pcd(std::path::Path::new("lzf.pcd"), &b, &map, 0.0).unwrap();
        let word = |s: &[u8]| u32::from_le_bytes([s[0], s[1], s[2], s[3]]) as f32;
        // Column-major: x of both points, then y of both.
        assert_eq!(scan.x(), &[word(b"abcd"), word(b"efgh")]);
        assert_eq!(scan.v_r(), &[word(b"abcd"), word(b"efgh")]);
    }

    #[test]
    fn nuscenes_radial_velocity_and_bad_headers() {
        let text = "VERSION 0.7\nFIELDS x y z rcs vx vy vx_comp vy_comp\nSIZE 4 4 4 4 4 4 4 4\nTYPE F F F F F F F F\nCOUNT 1 1 1 1 1 1 1 1\nPOINTS 1\nDATA ascii\n3 4 0 5 30 40 3 4\n";
        let map = FieldMap::NuScenes {
            vx: "vx_comp".into(),
            vy: "vy_comp".into(),
        };
        let scan = parse_pcd(std::path::Path::new("nu.pcd"), text.as_bytes(), &map, 0.0).unwrap();
        // (3, 4) . (3, 4) / 5 = 5.
        assert_eq!(scan.v_r(), &[5.0]);
        assert_eq!(scan.rcs(), &[5.0]);
        // A header that claims a billion points over a few bytes: an error
        // that names the data offset, before any allocation.
        let mut huge = header("binary", 1_000_000_000).into_bytes();
        huge.extend_from_slice(&[0u8; 40]);
        match parse_pcd(
            std::path::Path::new("huge.pcd"),
            &huge,
            &FieldMap::default(),
            0.0,
        ) {
            Err(Error::Corrupt { what, .. }) => assert!(what.contains("bytes"), "{what}"),
            other => panic!("{other:?}"),
        }
        // Field names are compared without regard to case, as for ROS fields.
        let upper = String::from_utf8(ascii())
            .unwrap()
            .replace("velocity rcs", "Velocity RCS");
        let scan = parse_pcd(
            std::path::Path::new("u.pcd"),
            upper.as_bytes(),
            &FieldMap::default(),
            0.0,
        )
        .unwrap();
        assert_eq!(scan.v_r()[0], PTS[0][3]);
        assert_eq!(scan.rcs()[0], PTS[0][4]);
        let no_doppler = text.replace("vx vy", "ax ay");
        assert!(
            parse_pcd(
                std::path::Path::new("x.pcd"),
                no_doppler.as_bytes(),
                &FieldMap::default(),
                0.0
            )
            .is_err()
        );
    }
}

mod writers {
    use std::path::Path;

    use proptest::prelude::*;
    use tdfa_data::formats::pcd::{FieldMap, PcdData, encode_pcd, parse_pcd};
    use tdfa_data::formats::vod::{self, VodRadarScan};
    use tdfa_radar::{RadarPoint, RadarScan};

    fn scan_of(points: &[(f32, f32, f32, f32, f32)]) -> RadarScan {
        let pts: Vec<RadarPoint> = points
            .iter()
            .map(|&(x, y, z, v_r, rcs)| RadarPoint { x, y, z, v_r, rcs })
            .collect();
        RadarScan::from_points(&pts, 4.5)
    }

    fn same_points(a: &RadarScan, b: &RadarScan) -> bool {
        let bits = |s: &RadarScan| -> Vec<u32> {
            [s.x(), s.y(), s.z(), s.v_r(), s.rcs()]
                .iter()
                .flat_map(|c| c.iter().map(|v| v.to_bits()))
                .collect()
        };
        bits(a) == bits(b)
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(128))]

        /// Any finite scan survives each PCD encoding and the VoD `.bin`
        /// bit for bit; repeated values exercise LZF's back references.
        #[test]
        fn pcd_and_vod_round_trip(
            points in proptest::collection::vec(
                (-100f32..100.0, -100f32..100.0, -5f32..5.0, -30f32..30.0, -20f32..40.0),
                0..300,
            ),
            repeat in 0usize..4,
        ) {
            let mut points = points;
            let copy = points.clone();
            for _ in 0..repeat {
                points.extend_from_slice(&copy);
            }
            let scan = scan_of(&points);
            for data in [PcdData::Ascii, PcdData::Binary, PcdData::BinaryCompressed] {
                let bytes = encode_pcd(&scan, data);
                let back = parse_pcd(Path::new("w.pcd"), &bytes, &FieldMap::default(), 4.5).unwrap();
                prop_assert!(same_points(&scan, &back), "{data:?}");
            }
            let comp: Vec<f32> = (0..scan.len()).map(|i| i as f32 * 0.5).collect();
            let v = VodRadarScan { scan: scan.clone(), v_r_compensated: comp.clone(), time: vec![] };
            let bytes = vod::encode_radar_bin(&v).unwrap();
            let back = vod::parse_radar_bin(Path::new("w.bin"), &bytes, 4.5).unwrap();
            prop_assert!(same_points(&scan, &back.scan));
            prop_assert_eq!(back.v_r_compensated, comp);
        }
    }

    #[test]
    fn lzf_compresses_repetitive_scans_and_writers_are_atomic() {
        let pts: Vec<_> = (0..500)
            .map(|i| ((i % 10) as f32, 1.0, 0.0, -2.0, 5.0))
            .collect();
        let scan = scan_of(&pts);
        let raw = encode_pcd(&scan, PcdData::Binary).len();
        let packed = encode_pcd(&scan, PcdData::BinaryCompressed).len();
        assert!(packed * 5 < raw, "{packed} vs {raw}");
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.pcd");
        tdfa_data::formats::pcd::write_pcd(&p, &scan, PcdData::BinaryCompressed).unwrap();
        let back = tdfa_data::formats::pcd::read_pcd(&p, &FieldMap::default(), 4.5).unwrap();
        assert!(same_points(&scan, &back));
        let bad = VodRadarScan {
            scan,
            v_r_compensated: vec![1.0],
            time: vec![],
        };
        assert!(vod::write_radar_bin(&dir.path().join("b.bin"), &bad).is_err());
        assert!(!dir.path().join("b.bin").exists());
    }
}

#[test]
fn poses_interpolate_and_gps_fixes_get_a_heading() {
    use tdfa_data::Pose;
    let a = Pose::planar(1.0, 0.0, 0.0, 0.0, 0.0);
    let b = Pose::planar(3.0, 4.0, 2.0, 0.0, std::f64::consts::FRAC_PI_2);
    let traj = [a, b];
    let mid = poses::pose_at(&traj, 2.0).unwrap();
    assert_eq!(mid.position, [2.0, 1.0, 0.0]);
    assert!((mid.yaw() - std::f64::consts::FRAC_PI_4).abs() < 1e-12);
    assert!(mid.is_valid());
    assert_eq!(poses::pose_at(&traj, 3.0).unwrap().position, b.position);
    assert_eq!(poses::pose_at(&traj, 1.0).unwrap().position, a.position);
    assert!(poses::pose_at(&traj, 0.999).is_none());
    assert!(poses::pose_at(&traj, 3.001).is_none());
    assert!(poses::pose_at(&[], 1.0).is_none());
    // The short way round: from +170 deg to -170 deg passes 180.
    let c = Pose::planar(0.0, 0.0, 0.0, 0.0, 170f64.to_radians());
    let d = Pose::planar(1.0, 0.0, 0.0, 0.0, -170f64.to_radians());
    let yaw = poses::pose_at(&[c, d], 0.5)
        .unwrap()
        .yaw()
        .abs()
        .to_degrees();
    assert!((yaw - 180.0).abs() < 1e-9, "{yaw}");

    // Driving north-east, then standing still: the heading is kept.
    let fixes = [
        (0.0, [0.0, 0.0, 0.0]),
        (1.0, [1.0, 1.0, 0.0]),
        (2.0, [2.0, 2.0, 0.0]),
        (3.0, [2.0, 2.0, 0.0]),
    ];
    let p = poses::poses_from_gps(&fixes);
    for q in &p {
        assert!(
            (q.yaw() - std::f64::consts::FRAC_PI_4).abs() < 1e-12,
            "{q:?}"
        );
    }
}
