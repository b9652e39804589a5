//! ROS1 bags and ROS messages: the TI sample in `../shared/data/real`,
//! the same messages re-packed into bz2 and lz4 chunks by a small writer
//! here, hand-made messages (either endianness, padded points, channels),
//! and malformed bags.

use std::path::Path;

use tdfa_data::Error;
use tdfa_data::formats::FieldMap;
use tdfa_data::formats::ros::{self, Encoding, RadarTopic};
use tdfa_data::formats::rosbag::{
    self, Bag, BagLimits, BagMessage, Compression, RosTime, encode_bag,
};

const TI_BAG: &str = "ti-iwr6843-handheld/ti_mmwave_rospkg_demo.bag";
const TI_TOPIC: &str = "/ti_mmwave/radar_scan_pcl";
const TI_TRIGGER: &str = "/sensor_platform/radar_right/trigger";

fn ti_topic() -> RadarTopic {
    let mut t = RadarTopic::new(TI_TOPIC);
    t.time_topic = Some(TI_TRIGGER.into());
    t
}

/// Every message of a bag, in file order.
fn messages<R: std::io::Read + std::io::Seek>(bag: &mut Bag<R>) -> Vec<BagMessage> {
    let mut out = Vec::new();
    bag.for_each_message(None, |m| {
        out.push(m.to_owned());
        Ok(())
    })
    .unwrap();
    out
}

#[test]
fn ti_bag_gives_412_scans_timed_by_the_trigger_and_imu_at_205_hz() {
    let Some(dir) = crate::formats::real("") else {
        return;
    };
    let path = dir.join(TI_BAG);
    let mut bag = Bag::open(&path).unwrap();
    let topics: Vec<(String, String)> = bag
        .connections()
        .map(|c| (c.topic.clone(), c.msg_type.clone()))
        .collect();
    assert!(topics.contains(&(TI_TOPIC.into(), "sensor_msgs/PointCloud2".into())));
    assert!(topics.contains(&(TI_TRIGGER.into(), "std_msgs/Header".into())));
    assert!(bag.summary().indexed);

    let got = rosbag::radar_scans(&mut bag, &ti_topic()).unwrap();
    assert_eq!(got.scans.len(), 412);
    let points: Vec<usize> = got.scans.iter().map(|s| s.len()).collect();
    assert_eq!(points.iter().min(), Some(&19));
    assert_eq!(points.iter().max(), Some(&87));
    assert_eq!(got.fields, ["x", "y", "z", "intensity", "velocity"]);
    // Every scan's stamp is zero; the trigger times all of them.
    assert_eq!(got.times.trigger, 412);
    assert_eq!(
        (got.times.stamp, got.times.record, got.reordered),
        (0, 0, 0)
    );
    let t: Vec<f64> = got.scans.iter().map(|s| s.timestamp_secs()).collect();
    let span = t[411] - t[0];
    let rate = 411.0 / span;
    assert!((9.0..11.0).contains(&rate), "{rate} Hz over {span} s");
    assert!(t.windows(2).all(|w| w[1] > w[0]));
    // Points are finite, and the RCS column is the intensity.
    let s = &got.scans[0];
    assert!(s.x().iter().chain(s.v_r()).all(|v| v.is_finite()));
    assert!(s.rcs().iter().any(|&r| r > 0.0));

    // Without the trigger the zero stamps fall back to the record times,
    // counted as such.
    let plain = rosbag::radar_scans(&mut bag, &RadarTopic::new(TI_TOPIC)).unwrap();
    assert_eq!(plain.times.record, 412);

    let mut imu = Vec::new();
    bag.for_each_message(Some(&["/sensor_platform/imu"]), |m| {
        let i = ros::decode_imu(&path, m.chunk_offset, m.data, Encoding::Ros1)?;
        imu.push((i.header.stamp.secs(), i.linear_acceleration));
        Ok(())
    })
    .unwrap();
    let rate = (imu.len() - 1) as f64 / (imu[imu.len() - 1].0 - imu[0].0);
    assert!((195.0..215.0).contains(&rate), "IMU at {rate} Hz");
    // Gravity: about 9.8 m/s^2 on a handheld rig.
    let g = imu[0].1.iter().map(|a| a * a).sum::<f64>().sqrt();
    assert!((9.0..10.6).contains(&g), "|a| = {g}");

    // The estimator runs on every scan: an estimate or a typed error.
    let est = tdfa_radar::EgoVelocityEstimator::new(Default::default()).unwrap();
    let ok = got
        .scans
        .iter()
        .enumerate()
        .filter(|(k, s)| est.estimate(s, &mut tdfa_radar::scan_rng(0, *k)).is_ok())
        .count();
    eprintln!("TI bag: 412 scans, {ok} with an ego-velocity estimate");
    assert!(ok >= 400, "{ok}");
}

#[test]
fn bz2_and_lz4_chunks_give_the_same_messages_as_the_original() {
    let Some(dir) = crate::formats::real("") else {
        return;
    };
    let bytes = std::fs::read(dir.join(TI_BAG)).unwrap();
    let mut bag = Bag::from_bytes(Path::new("ti.bag"), &bytes, BagLimits::default()).unwrap();
    let original = messages(&mut bag);
    let scans = rosbag::radar_scans(&mut bag, &ti_topic()).unwrap();
    // The recording allocator sees real allocations (the bag's bytes).
    assert!(crate::largest_allocation::largest() >= bytes.len());
    // Any one byte of the real bag flipped: Ok or a typed error.
    for at in (0..bytes.len()).step_by(bytes.len() / 211) {
        let mut b = bytes.clone();
        b[at] ^= 0x5A;
        if let Ok(mut bag) = Bag::from_bytes(Path::new("flip.bag"), &b, BagLimits::default()) {
            let _ = rosbag::radar_scans(&mut bag, &ti_topic());
        }
    }
    for compression in [Compression::None, Compression::Bz2, Compression::Lz4] {
        let packed = encode_bag(&original, compression, 256 << 10).unwrap();
        let mut re = Bag::from_bytes(Path::new("re.bag"), &packed, BagLimits::default()).unwrap();
        assert_eq!(
            re.summary().compression.keys().collect::<Vec<_>>(),
            [&compression.name()]
        );
        assert!(re.summary().chunks > 3);
        let got = messages(&mut re);
        assert_eq!(got.len(), original.len());
        assert!(
            got.iter()
                .zip(&original)
                .all(|(a, b)| a.data == b.data && a.time == b.time && a.topic == b.topic)
        );
        let again = rosbag::radar_scans(&mut re, &ti_topic()).unwrap();
        assert_eq!(again, scans, "{compression:?}");
    }
}

#[test]
fn malformed_bags_are_typed_errors() {
    let msg = |conn: u32, topic: &str, sec: u32, data: Vec<u8>| BagMessage {
        conn,
        topic: topic.into(),
        msg_type: "std_msgs/Header".into(),
        time: RosTime { sec, nsec: 0 },
        data,
    };
    let header = |seq: u32, sec: u32| {
        let mut b = seq.to_le_bytes().to_vec();
        b.extend_from_slice(&sec.to_le_bytes());
        b.extend_from_slice(&0u32.to_le_bytes());
        b.extend_from_slice(&4u32.to_le_bytes());
        b.extend_from_slice(b"base");
        b
    };
    let msgs: Vec<BagMessage> = (0..40)
        .map(|k| msg(k % 2, if k % 2 == 0 { "/a" } else { "/b" }, k, header(k, k)))
        .collect();
    let open = |b: &[u8]| -> Result<Vec<BagMessage>, Error> {
        let mut bag = Bag::from_bytes(Path::new("x.bag"), b, BagLimits::default())?;
        let mut out = Vec::new();
        bag.for_each_message(None, |m| {
            ros::decode_header(Path::new("x.bag"), 0, m.data, Encoding::Ros1)?;
            out.push(m.to_owned());
            Ok(())
        })?;
        Ok(out)
    };
    for compression in [Compression::None, Compression::Bz2, Compression::Lz4] {
        let good = encode_bag(&msgs, compression, 300).unwrap();
        assert_eq!(open(&good).unwrap().len(), 40);
        // Cut anywhere, flip any byte: Ok or a typed error, never a panic.
        for cut in (0..good.len()).step_by(7) {
            assert!(open(&good[..cut]).is_err(), "cut at {cut}");
            let mut b = good.clone();
            b[cut] ^= 0xA5;
            let _ = open(&b);
        }
    }

    let largest = crate::largest_allocation::largest();
    assert!(
        largest < crate::largest_allocation::BOUND,
        "{largest} bytes at once"
    );
    let good = encode_bag(&msgs, Compression::None, 300).unwrap();
    let corrupt_at = |b: &[u8]| match open(b) {
        Err(Error::Corrupt { offset, what, .. }) => (offset, what),
        other => panic!("expected a Corrupt error, got {:?}", other.map(|m| m.len())),
    };
    // Bad magic.
    let mut b = good.clone();
    b[1] = b'X';
    assert_eq!(corrupt_at(&b).0, 0);
    // An index entry moved off its message: named at the index entry.
    let index_at = good
        .windows(8)
        .position(|w| w == b"op=\x04\x08\x00\x00\x00")
        .map(|p| p - 8)
        .expect("an index record's header");
    // The first index record's first entry: its data follows its header.
    let hlen = u32::from_le_bytes(good[index_at..index_at + 4].try_into().unwrap()) as usize;
    let entry = index_at + 4 + hlen + 4;
    let mut b = good.clone();
    b[entry + 8] = b[entry + 8].wrapping_add(1);
    let (offset, what) = corrupt_at(&b);
    assert!(what.contains("index"), "{what}");
    assert_eq!(offset, entry as u64, "{what}");
    // A chunk that claims more than the limit allows.
    let limits = BagLimits {
        max_chunk_bytes: 100,
        ..BagLimits::default()
    };
    match Bag::from_bytes(Path::new("x.bag"), &good, limits) {
        Err(Error::Corrupt { what, .. }) => assert!(what.contains("limit"), "{what}"),
        other => panic!("{other:?}"),
    }
    // A bz2 chunk that decompresses to more than it says: refused once
    // past the declared size, whatever it would expand to.
    let mut bomb = msgs.clone();
    bomb[0].data = vec![0; 1 << 20];
    let bz = encode_bag(&bomb[..1], Compression::Bz2, 1 << 21).unwrap();
    let size_at = bz.windows(5).position(|w| w == b"size=").unwrap() + 5;
    let mut b = bz.clone();
    b[size_at..size_at + 4].copy_from_slice(&1000u32.to_le_bytes());
    let (_, what) = corrupt_at(&b);
    assert!(what.contains("more than 1000"), "{what}");
}

fn pc2(
    big_endian: bool,
    point_step: usize,
    fields: &[(&str, u32, u8)],
    points: &[Vec<f64>],
) -> Vec<u8> {
    let mut b = Vec::new();
    let u32b = |v: u32| {
        if big_endian {
            v.to_be_bytes()
        } else {
            v.to_le_bytes()
        }
    };
    // ROS1 header: seq, stamp, frame_id (the message itself is always LE).
    b.extend_from_slice(&7u32.to_le_bytes());
    b.extend_from_slice(&12u32.to_le_bytes());
    b.extend_from_slice(&500_000_000u32.to_le_bytes());
    b.extend_from_slice(&5u32.to_le_bytes());
    b.extend_from_slice(b"radar");
    b.extend_from_slice(&1u32.to_le_bytes()); // height
    b.extend_from_slice(&(points.len() as u32).to_le_bytes()); // width
    b.extend_from_slice(&(fields.len() as u32).to_le_bytes());
    for (name, offset, datatype) in fields {
        b.extend_from_slice(&(name.len() as u32).to_le_bytes());
        b.extend_from_slice(name.as_bytes());
        b.extend_from_slice(&offset.to_le_bytes());
        b.push(*datatype);
        b.extend_from_slice(&1u32.to_le_bytes());
    }
    b.push(u8::from(big_endian));
    b.extend_from_slice(&(point_step as u32).to_le_bytes());
    b.extend_from_slice(&((point_step * points.len()) as u32).to_le_bytes());
    let mut data = vec![0xEEu8; point_step * points.len()];
    for (p, vals) in points.iter().enumerate() {
        for ((_, offset, datatype), v) in fields.iter().zip(vals) {
            let at = p * point_step + *offset as usize;
            let bytes: Vec<u8> = match datatype {
                7 => {
                    let x = *v as f32;
                    if big_endian {
                        x.to_be_bytes().to_vec()
                    } else {
                        x.to_le_bytes().to_vec()
                    }
                }
                8 => {
                    if big_endian {
                        v.to_be_bytes().to_vec()
                    } else {
                        v.to_le_bytes().to_vec()
                    }
                }
                3 => {
                    let x = *v as i16;
                    if big_endian {
                        x.to_be_bytes().to_vec()
                    } else {
                        x.to_le_bytes().to_vec()
                    }
                }
                6 => u32b(*v as u32).to_vec(),
                _ => vec![*v as u8],
            };
            // A field placed past the point (a malformed layout) is left out.
            if let Some(dst) = data.get_mut(at..at + bytes.len()) {
                dst.copy_from_slice(&bytes);
            }
        }
    }
    b.extend_from_slice(&(data.len() as u32).to_le_bytes());
    b.extend_from_slice(&data);
    b.push(1);
    b
}

#[test]
fn point_cloud2_of_any_layout_and_point_cloud_with_channels() {
    let fields = [
        ("snr", 0, 3u8),
        ("x", 4, 7),
        ("y", 8, 7),
        ("z", 12, 7),
        ("doppler", 16, 8),
        ("flags", 24, 2),
    ];
    let points = vec![
        vec![-12.0, 3.0, 4.0, 0.5, -1.25, 1.0],
        vec![7.0, 10.0, -2.0, 1.0, 0.5, 0.0],
    ];
    let p = Path::new("m");
    for big in [false, true] {
        // A 32-byte point with 7 bytes of padding.
        let bytes = pc2(big, 32, &fields, &points);
        let c =
            ros::decode_point_cloud2(p, 0, &bytes, Encoding::Ros1, &FieldMap::default()).unwrap();
        assert_eq!(c.header.seq, Some(7));
        assert_eq!(c.header.frame_id, "radar");
        assert_eq!(c.scan.timestamp_secs(), 12.5);
        assert_eq!(c.scan.x(), [3.0, 10.0]);
        assert_eq!(c.scan.z(), [0.5, 1.0]);
        assert_eq!(c.scan.v_r(), [-1.25, 0.5]);
        // `snr` is an RCS-like field (int16 here).
        assert_eq!(c.scan.rcs(), [-12.0, 7.0]);
        // Every cut is a typed error naming an offset.
        for cut in 0..bytes.len() {
            assert!(matches!(
                ros::decode_point_cloud2(p, 100, &bytes[..cut], Encoding::Ros1, &FieldMap::default()),
                Err(Error::Corrupt { offset, .. }) if offset >= 100
            ));
        }
    }
    // A field past the point, a point count past the data, no Doppler.
    let mut bad = fields;
    bad[4].1 = 30;
    assert!(
        ros::decode_point_cloud2(
            p,
            0,
            &pc2(false, 32, &bad, &points),
            Encoding::Ros1,
            &FieldMap::default()
        )
        .is_err()
    );
    let mut short = pc2(false, 32, &fields, &points);
    // Width 3 for two points' data (the width follows a 21-byte header and the height).
    short[25..29].copy_from_slice(&3u32.to_le_bytes());
    assert!(ros::decode_point_cloud2(p, 0, &short, Encoding::Ros1, &FieldMap::default()).is_err());
    let none = FieldMap::Named {
        doppler: vec!["range_rate".into()],
        rcs: vec![],
    };
    let err = ros::decode_point_cloud2(
        p,
        0,
        &pc2(false, 32, &fields, &points),
        Encoding::Ros1,
        &none,
    )
    .unwrap_err();
    assert!(err.to_string().contains("range_rate"), "{err}");

    // sensor_msgs/PointCloud with NTU4DRadLM-style channels.
    let mut b = Vec::new();
    b.extend_from_slice(&3u32.to_le_bytes());
    b.extend_from_slice(&1u32.to_le_bytes());
    b.extend_from_slice(&0u32.to_le_bytes());
    b.extend_from_slice(&0u32.to_le_bytes());
    b.extend_from_slice(&2u32.to_le_bytes());
    for v in [1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0] {
        b.extend_from_slice(&v.to_le_bytes());
    }
    b.extend_from_slice(&2u32.to_le_bytes());
    for (name, vals) in [("Doppler", [0.25f32, -0.5]), ("Power", [30.0, 40.0])] {
        b.extend_from_slice(&(name.len() as u32).to_le_bytes());
        b.extend_from_slice(name.as_bytes());
        b.extend_from_slice(&2u32.to_le_bytes());
        for v in vals {
            b.extend_from_slice(&v.to_le_bytes());
        }
    }
    let c = ros::decode_point_cloud(p, 0, &b, Encoding::Ros1, &FieldMap::default()).unwrap();
    assert_eq!(c.fields, ["x", "y", "z", "Doppler", "Power"]);
    assert_eq!(c.scan.y(), [2.0, 5.0]);
    assert_eq!(c.scan.v_r(), [0.25, -0.5]);
    assert_eq!(c.scan.rcs(), [30.0, 40.0]);
    // A channel count that the message cannot hold.
    let mut huge = b.clone();
    let at = 16 + 4 + 24 + 4 + 4 + 7;
    huge[at..at + 4].copy_from_slice(&u32::MAX.to_le_bytes());
    assert!(matches!(
        ros::decode_point_cloud(p, 0, &huge, Encoding::Ros1, &FieldMap::default()),
        Err(Error::Corrupt { .. })
    ));
}

/// A ROS1 nav_msgs/Odometry at `t` (the TI trigger clock), at x = `x`,
/// with the given quaternion.
fn odometry(seq: u32, t: RosTime, x: f64, q: [f64; 4]) -> Vec<u8> {
    let pose = tdfa_data::Pose {
        timestamp_secs: t.secs(),
        position: [x, 0.0, 0.0],
        orientation: q,
    };
    ros::encode_odometry(&pose, seq, "odom", "base_link")
}

#[test]
fn a_pose_topic_in_the_same_bag_gives_the_trajectory() {
    let Some(dir) = crate::formats::real("") else {
        return;
    };
    let bytes = std::fs::read(dir.join(TI_BAG)).unwrap();
    let mut bag = Bag::from_bytes(Path::new("ti.bag"), &bytes, BagLimits::default()).unwrap();
    let scans = rosbag::radar_scans(&mut bag, &ti_topic()).unwrap();
    let mut msgs = messages(&mut bag);
    // Odometry at 20 Hz on the trigger's clock, over the scans' span.
    let t0 = scans.scans[0].timestamp_secs().floor() as u32;
    for k in 0..900u32 {
        let t = RosTime {
            sec: t0 + k / 20,
            nsec: (k % 20) * 50_000_000,
        };
        msgs.push(BagMessage {
            conn: 99,
            topic: "/odom".into(),
            msg_type: "nav_msgs/Odometry".into(),
            time: t,
            data: odometry(k, t, 0.1 * f64::from(k), [0.0, 0.0, 0.0, 1.0]),
        });
    }
    let packed = encode_bag(&msgs, Compression::Lz4, 1 << 20).unwrap();
    let mut re = Bag::from_bytes(Path::new("odom.bag"), &packed, BagLimits::default()).unwrap();
    let mut topic = ti_topic();
    topic.pose_topic = Some("/odom".into());
    let got = rosbag::radar_scans(&mut re, &topic).unwrap();
    assert_eq!(got.scans, scans.scans);
    assert_eq!(got.poses.len(), 900);
    assert!(
        got.poses
            .windows(2)
            .all(|w| w[1].timestamp_secs > w[0].timestamp_secs)
    );
    // x = 2 m/s * (t - t0).
    let p = &got.poses[450];
    assert!((p.position[0] - 2.0 * (p.timestamp_secs - f64::from(t0))).abs() < 1e-6);

    // A quaternion that is not a rotation, and a message of another type.
    let bad = odometry(0, RosTime::default(), 0.0, [0.0, 0.0, 0.0, 2.0]);
    let err = ros::decode_pose(
        Path::new("o"),
        0,
        &bad,
        Encoding::Ros1,
        "nav_msgs/Odometry",
        RosTime::default(),
    )
    .unwrap_err();
    assert!(matches!(err, Error::Corrupt { .. }), "{err}");
    assert!(
        ros::decode_pose(
            Path::new("o"),
            0,
            &bad,
            Encoding::Ros1,
            "std_msgs/Header",
            RosTime::default()
        )
        .is_err()
    );
    // A zero stamp takes the record time.
    let zero = odometry(0, RosTime::default(), 1.0, [0.0, 0.0, 0.0, 1.0]);
    let rec = RosTime { sec: 7, nsec: 0 };
    let p = ros::decode_pose(
        Path::new("o"),
        0,
        &zero,
        Encoding::Ros1,
        "nav_msgs/msg/Odometry",
        rec,
    )
    .unwrap();
    assert_eq!(p.timestamp_secs, 7.0);
}
