//! MCAP (ROS2 bags): fixtures written with the mcap crate's writer in each
//! chunk compression, CDR point clouds of either byte order, the TI
//! sample's ROS1 messages carried in MCAP, and malformed files.

use std::collections::BTreeMap;
use std::io::Cursor;
use std::path::Path;

use tdfa_data::Error;
use tdfa_data::formats::mcap::{self, McapLimits};
use tdfa_data::formats::ros::{self, Encoding, RadarTopic};
use tdfa_data::formats::rosbag::{self, Bag, BagLimits};

/// A little CDR writer: primitives aligned to their size after the
/// 4-byte encapsulation header.
struct Cdr {
    b: Vec<u8>,
    little: bool,
}

impl Cdr {
    fn new(little: bool) -> Self {
        Self {
            b: vec![0, u8::from(little), 0, 0],
            little,
        }
    }
    fn align(&mut self, n: usize) {
        while !(self.b.len() - 4).is_multiple_of(n) {
            self.b.push(0);
        }
    }
    fn u8(&mut self, v: u8) {
        self.b.push(v);
    }
    fn u32(&mut self, v: u32) {
        self.align(4);
        let x = if self.little {
            v.to_le_bytes()
        } else {
            v.to_be_bytes()
        };
        self.b.extend_from_slice(&x);
    }
    fn string(&mut self, s: &str) {
        self.u32(s.len() as u32 + 1);
        self.b.extend_from_slice(s.as_bytes());
        self.b.push(0);
    }
}

/// A ROS2 sensor_msgs/msg/PointCloud2 of (x, y, z, velocity) f32 points
/// in CDR; the point data is little-endian whatever the CDR byte order.
fn cdr_cloud(little: bool, stamp: (u32, u32), points: &[[f32; 4]]) -> Vec<u8> {
    let mut w = Cdr::new(little);
    w.u32(stamp.0);
    w.u32(stamp.1);
    w.string("radar_front");
    w.u32(1);
    w.u32(points.len() as u32);
    w.u32(4);
    for (k, name) in ["x", "y", "z", "velocity"].iter().enumerate() {
        w.string(name);
        w.u32(4 * k as u32);
        w.u8(7);
        w.u32(1);
    }
    w.u8(0);
    w.u32(16);
    w.u32(16 * points.len() as u32);
    w.u32(16 * points.len() as u32);
    for p in points {
        for v in p {
            w.b.extend_from_slice(&v.to_le_bytes());
        }
    }
    w.u8(1);
    w.b
}

fn points(k: usize) -> Vec<[f32; 4]> {
    (0..=k % 5)
        .map(|i| [1.0 + i as f32, -0.5 * k as f32, 0.25, -2.0 + 0.1 * i as f32])
        .collect()
}

/// An MCAP of 30 CDR clouds on /radar and a /chatter channel.
fn fixture(compression: Option<::mcap::Compression>, little: bool) -> Vec<u8> {
    fixture_with(compression, little, true)
}

/// [`fixture`], with or without chunk CRCs.
fn fixture_with(compression: Option<::mcap::Compression>, little: bool, crcs: bool) -> Vec<u8> {
    let mut out = Cursor::new(Vec::new());
    let mut w = ::mcap::WriteOptions::new()
        .calculate_chunk_crcs(crcs)
        .compression(compression)
        .chunk_size(Some(2048))
        .create(&mut out)
        .unwrap();
    let schema = w
        .add_schema("sensor_msgs/msg/PointCloud2", "ros2msg", b"")
        .unwrap();
    let radar = w
        .add_channel(schema, "/radar", "cdr", &BTreeMap::new())
        .unwrap();
    let chatter = w
        .add_channel(0, "/chatter", "json", &BTreeMap::new())
        .unwrap();
    for k in 0..30u32 {
        let t = 1_700_000_000_000_000_000u64 + u64::from(k) * 100_000_000;
        let header = |channel_id| ::mcap::records::MessageHeader {
            channel_id,
            sequence: k,
            log_time: t + 1_000,
            publish_time: t,
        };
        // Scan 3 has a zero stamp: timed by its log time instead.
        let stamp = if k == 3 {
            (0, 0)
        } else {
            (1_700_000_000 + k / 10, (k % 10) * 100_000_000)
        };
        w.write_to_known_channel(
            &header(radar),
            &cdr_cloud(little, stamp, &points(k as usize)),
        )
        .unwrap();
        w.write_to_known_channel(&header(chatter), b"{}").unwrap();
    }
    w.finish().unwrap();
    drop(w);
    out.into_inner()
}

#[test]
fn cdr_clouds_in_every_chunk_compression_and_byte_order() {
    let compressions = [
        None,
        Some(::mcap::Compression::Zstd),
        Some(::mcap::Compression::Lz4),
    ];
    for compression in compressions {
        for little in [true, false] {
            let bytes = fixture(compression, little);
            let got = mcap::radar_scans_in(
                Path::new("f.mcap"),
                bytes.as_slice(),
                &RadarTopic::new("/radar"),
                McapLimits::default(),
            )
            .unwrap();
            assert_eq!(got.scans.len(), 30, "{compression:?}");
            assert_eq!(got.msg_type, "sensor_msgs/PointCloud2");
            assert_eq!(got.fields, ["x", "y", "z", "velocity"]);
            assert_eq!((got.times.stamp, got.times.record), (29, 1));
            for (k, s) in got.scans.iter().enumerate() {
                let p = points(k);
                assert_eq!(s.len(), p.len());
                assert_eq!(s.y()[0], p[0][1]);
                assert_eq!(s.v_r(), p.iter().map(|q| q[3]).collect::<Vec<_>>());
                assert_eq!(s.sensor(), Some("radar_front"));
            }
            let t: Vec<f64> = got.scans.iter().map(|s| s.timestamp_secs()).collect();
            assert!((t[1] - t[0] - 0.1).abs() < 1e-6, "{t:?}");
            assert!(t.windows(2).all(|w| w[1] > w[0]));

            // The summary lists both channels; the JSON one is not decoded.
            let summary = mcap::for_each_message_in(
                Path::new("f.mcap"),
                bytes.as_slice(),
                None,
                McapLimits::default(),
                |_| Ok(()),
            )
            .unwrap();
            assert_eq!(summary.channels.len(), 2);
            assert_eq!(summary.messages.values().sum::<u64>(), 60);
            let err = mcap::radar_scans_in(
                Path::new("f.mcap"),
                bytes.as_slice(),
                &RadarTopic::new("/chatter"),
                McapLimits::default(),
            )
            .unwrap_err();
            assert!(err.to_string().contains("json"), "{err}");
        }
    }
}

#[test]
fn ti_sample_in_mcap_with_ros1_encoding_reads_as_from_the_bag() {
    let Some(dir) = crate::formats::real("ti-iwr6843-handheld/ti_mmwave_rospkg_demo.bag") else {
        return;
    };
    let bytes = std::fs::read(&dir).unwrap();
    let mut bag = Bag::from_bytes(Path::new("ti.bag"), &bytes, BagLimits::default()).unwrap();
    let mut topic = RadarTopic::new("/ti_mmwave/radar_scan_pcl");
    topic.time_topic = Some("/sensor_platform/radar_right/trigger".into());
    let want = rosbag::radar_scans(&mut bag, &topic).unwrap();

    let mut out = Cursor::new(Vec::new());
    let mut w = ::mcap::WriteOptions::new()
        .compression(Some(::mcap::Compression::Zstd))
        .create(&mut out)
        .unwrap();
    let mut channels = BTreeMap::new();
    let mut seq = 0;
    bag.for_each_message(None, |m| {
        let id = *channels.entry(m.connection.id).or_insert_with(|| {
            let schema = w
                .add_schema(&m.connection.msg_type, "ros1msg", b"")
                .unwrap();
            w.add_channel(schema, &m.connection.topic, "ros1", &BTreeMap::new())
                .unwrap()
        });
        let t = u64::from(m.time.sec) * 1_000_000_000 + u64::from(m.time.nsec);
        seq += 1;
        let header = ::mcap::records::MessageHeader {
            channel_id: id,
            sequence: seq,
            log_time: t,
            publish_time: t,
        };
        w.write_to_known_channel(&header, m.data).unwrap();
        Ok(())
    })
    .unwrap();
    w.finish().unwrap();
    drop(w);
    let packed = out.into_inner();
    assert!(packed.len() < bytes.len(), "zstd made it smaller");
    let got = mcap::radar_scans_in(
        Path::new("ti.mcap"),
        packed.as_slice(),
        &topic,
        McapLimits::default(),
    )
    .unwrap();
    // ROS1 encoding keeps `seq`, so the trigger topic times every scan.
    assert_eq!(got, want);
    assert_eq!(got.times.trigger, 412);
}

#[test]
fn malformed_mcap_files_are_typed_errors() {
    let good = fixture(Some(::mcap::Compression::Zstd), true);
    let plain = fixture(None, true);
    let read = |b: &[u8], limits: McapLimits| {
        mcap::radar_scans_in(Path::new("x.mcap"), b, &RadarTopic::new("/radar"), limits)
    };
    assert!(read(&good, McapLimits::default()).is_ok());
    for bytes in [&good, &plain] {
        for cut in (0..bytes.len()).step_by(3) {
            // A cut file is an error (the end magic is missing).
            assert!(
                read(&bytes[..cut], McapLimits::default()).is_err(),
                "cut {cut}"
            );
            let mut b = bytes.to_vec();
            b[cut] ^= 0x5A;
            let _ = read(&b, McapLimits::default());
        }
    }
    let largest = crate::largest_allocation::largest();
    assert!(
        largest < crate::largest_allocation::BOUND,
        "{largest} bytes at once"
    );
    // A record over the length limit.
    let small = McapLimits {
        record_length_limit: 64,
    };
    assert!(matches!(read(&plain, small), Err(Error::Corrupt { .. })));
    // A channel whose topic length runs past its record: our parser,
    // not an allocation of what the length claims.
    let at = plain
        .windows(6)
        .position(|w| w == b"/radar")
        .expect("the channel record")
        - 4;
    let corrupt = |b: &[u8]| match read(b, McapLimits::default()) {
        Err(Error::Corrupt { what, .. }) => what,
        other => panic!("{other:?}"),
    };
    let mut b = plain.clone();
    b[at..at + 4].copy_from_slice(&u32::MAX.to_le_bytes());
    // The chunk's CRC catches it first...
    assert!(corrupt(&b).contains("CRC"));
    // ... and without a CRC the string's bound does.
    let no_crc = fixture_with(None, true, false);
    let at = no_crc.windows(6).position(|w| w == b"/radar").unwrap() - 4;
    let mut b = no_crc.clone();
    b[at..at + 4].copy_from_slice(&u32::MAX.to_le_bytes());
    let what = corrupt(&b);
    assert!(what.contains("ends inside"), "{what}");
    // An inner record longer than its chunk (the mcap crate's own chunk
    // walk underflows on this one; found by fuzz/ mcap).
    let len_at = at - 2 - 2 - 8;
    let mut b = no_crc.clone();
    b[len_at..len_at + 8].copy_from_slice(&(1u64 << 40).to_le_bytes());
    let what = corrupt(&b);
    assert!(what.contains("in a chunk with"), "{what}");
    // A CDR message cut anywhere.
    let msg = cdr_cloud(false, (1, 2), &points(4));
    for cut in 0..msg.len() {
        assert!(
            ros::decode_point_cloud2(
                Path::new("m"),
                0,
                &msg[..cut],
                Encoding::Cdr,
                &Default::default()
            )
            .is_err()
        );
    }
}
