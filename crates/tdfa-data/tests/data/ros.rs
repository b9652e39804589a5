//! ROS1 bags and ROS messages: the TI sample in `../shared/data/real`,
//! the same messages re-packed into bz2 and lz4 chunks by a small writer
//! here, hand-made messages (either endianness, padded points, channels),
//! and malformed bags.

use std::path::Path;

use tdfa_data::Error;
use tdfa_data::formats::FieldMap;
use tdfa_data::formats::ros::{self, Encoding, RadarTopic};
use tdfa_data::formats::rosbag::{self, Bag, BagLimits, Compression, RosTime};

const TI_BAG: &str = "ti-iwr6843-handheld/ti_mmwave_rospkg_demo.bag";
const TI_TOPIC: &str = "/ti_mmwave/radar_scan_pcl";
const TI_TRIGGER: &str = "/sensor_platform/radar_right/trigger";

fn ti_topic() -> RadarTopic {
    let mut t = RadarTopic::new(TI_TOPIC);
    t.time_topic = Some(TI_TRIGGER.into());
    t
}

/// A message as the writer takes it.
#[derive(Clone)]
pub(crate) struct Msg {
    conn: u32,
    topic: String,
    msg_type: String,
    time: RosTime,
    data: Vec<u8>,
}

fn field(out: &mut Vec<u8>, name: &str, value: &[u8]) {
    out.extend_from_slice(&((name.len() + 1 + value.len()) as u32).to_le_bytes());
    out.extend_from_slice(name.as_bytes());
    out.push(b'=');
    out.extend_from_slice(value);
}

fn record(out: &mut Vec<u8>, header: &[(&str, Vec<u8>)], data: &[u8]) {
    let mut h = Vec::new();
    for (n, v) in header {
        field(&mut h, n, v);
    }
    out.extend_from_slice(&(h.len() as u32).to_le_bytes());
    out.extend_from_slice(&h);
    out.extend_from_slice(&(data.len() as u32).to_le_bytes());
    out.extend_from_slice(data);
}

fn time_bytes(t: RosTime) -> Vec<u8> {
    let mut b = t.sec.to_le_bytes().to_vec();
    b.extend_from_slice(&t.nsec.to_le_bytes());
    b
}

fn connection_record(out: &mut Vec<u8>, m: &Msg) {
    let mut data = Vec::new();
    field(&mut data, "topic", m.topic.as_bytes());
    field(&mut data, "type", m.msg_type.as_bytes());
    field(&mut data, "md5sum", b"*");
    field(&mut data, "message_definition", b"");
    record(
        out,
        &[
            ("op", vec![0x07]),
            ("conn", m.conn.to_le_bytes().to_vec()),
            ("topic", m.topic.as_bytes().to_vec()),
        ],
        &data,
    );
}

/// A ROS1 bag v2.0 of `msgs` in chunks of about `chunk_bytes`, with the
/// index records after each chunk, the connections and chunk infos at the
/// end, and a bag header that points at them.
pub(crate) fn write_bag(msgs: &[Msg], compression: Compression, chunk_bytes: usize) -> Vec<u8> {
    use std::collections::BTreeMap;
    use std::io::Write;
    let mut out = b"#ROSBAG V2.0\n".to_vec();
    let header_at = out.len();
    let mut conns: BTreeMap<u32, Msg> = BTreeMap::new();
    let mut body = Vec::new();
    let mut chunk_positions = Vec::new();
    let mut k = 0;
    while k < msgs.len() {
        let mut raw = Vec::new();
        let mut index: BTreeMap<u32, Vec<(RosTime, u32)>> = BTreeMap::new();
        let mut seen = Vec::new();
        while k < msgs.len() && (raw.is_empty() || raw.len() < chunk_bytes) {
            let m = &msgs[k];
            if !seen.contains(&m.conn) {
                connection_record(&mut raw, m);
                seen.push(m.conn);
            }
            conns.entry(m.conn).or_insert_with(|| m.clone());
            index
                .entry(m.conn)
                .or_default()
                .push((m.time, raw.len() as u32));
            record(
                &mut raw,
                &[
                    ("op", vec![0x02]),
                    ("conn", m.conn.to_le_bytes().to_vec()),
                    ("time", time_bytes(m.time)),
                ],
                &m.data,
            );
            k += 1;
        }
        let packed = match compression {
            Compression::None => raw.clone(),
            Compression::Bz2 => {
                let mut e = bzip2::write::BzEncoder::new(Vec::new(), bzip2::Compression::default());
                e.write_all(&raw).unwrap();
                e.finish().unwrap()
            }
            Compression::Lz4 => {
                let mut e = lz4_flex::frame::FrameEncoder::new(Vec::new());
                e.write_all(&raw).unwrap();
                e.finish().unwrap()
            }
        };
        chunk_positions.push(body.len());
        record(
            &mut body,
            &[
                ("op", vec![0x05]),
                ("compression", compression.name().as_bytes().to_vec()),
                ("size", (raw.len() as u32).to_le_bytes().to_vec()),
            ],
            &packed,
        );
        for (conn, entries) in index {
            let mut data = Vec::new();
            for (t, o) in &entries {
                data.extend_from_slice(&time_bytes(*t));
                data.extend_from_slice(&o.to_le_bytes());
            }
            record(
                &mut body,
                &[
                    ("op", vec![0x04]),
                    ("ver", 1u32.to_le_bytes().to_vec()),
                    ("conn", conn.to_le_bytes().to_vec()),
                    ("count", (entries.len() as u32).to_le_bytes().to_vec()),
                ],
                &data,
            );
        }
    }
    // The bag header record is padded to 4096 bytes, as rosbag writes it.
    let header_len = 4096;
    let index_pos = (header_at + header_len + body.len()) as u64;
    let mut tail = Vec::new();
    for m in conns.values() {
        connection_record(&mut tail, m);
    }
    for &pos in &chunk_positions {
        let chunk_pos = (header_at + header_len + pos) as u64;
        record(
            &mut tail,
            &[
                ("op", vec![0x06]),
                ("ver", 1u32.to_le_bytes().to_vec()),
                ("chunk_pos", chunk_pos.to_le_bytes().to_vec()),
                ("start_time", vec![0; 8]),
                ("end_time", vec![0; 8]),
                ("count", 0u32.to_le_bytes().to_vec()),
            ],
            &[],
        );
    }
    let mut head = Vec::new();
    let fields = [
        ("op", vec![0x03]),
        ("index_pos", index_pos.to_le_bytes().to_vec()),
        ("conn_count", (conns.len() as u32).to_le_bytes().to_vec()),
        (
            "chunk_count",
            (chunk_positions.len() as u32).to_le_bytes().to_vec(),
        ),
    ];
    record(&mut head, &fields, &[]);
    let pad = header_len - head.len();
    head.clear();
    record(&mut head, &fields, &vec![b' '; pad]);
    assert_eq!(head.len(), header_len);
    out.extend_from_slice(&head);
    out.extend_from_slice(&body);
    out.extend_from_slice(&tail);
    out
}

/// Every message of a bag, in file order.
fn messages<R: std::io::Read + std::io::Seek>(bag: &mut Bag<R>) -> Vec<Msg> {
    let mut out = Vec::new();
    bag.for_each_message(None, |m| {
        out.push(Msg {
            conn: m.connection.id,
            topic: m.connection.topic.clone(),
            msg_type: m.connection.msg_type.clone(),
            time: m.time,
            data: m.data.to_vec(),
        });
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
    // Any one byte of the real bag flipped: Ok or a typed error.
    for at in (0..bytes.len()).step_by(bytes.len() / 211) {
        let mut b = bytes.clone();
        b[at] ^= 0x5A;
        if let Ok(mut bag) = Bag::from_bytes(Path::new("flip.bag"), &b, BagLimits::default()) {
            let _ = rosbag::radar_scans(&mut bag, &ti_topic());
        }
    }
    for compression in [Compression::None, Compression::Bz2, Compression::Lz4] {
        let packed = write_bag(&original, compression, 256 << 10);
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
    let msg = |conn: u32, topic: &str, sec: u32, data: Vec<u8>| Msg {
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
    let msgs: Vec<Msg> = (0..40)
        .map(|k| msg(k % 2, if k % 2 == 0 { "/a" } else { "/b" }, k, header(k, k)))
        .collect();
    let open = |b: &[u8]| -> Result<Vec<Msg>, Error> {
        let mut bag = Bag::from_bytes(Path::new("x.bag"), b, BagLimits::default())?;
        let mut out = Vec::new();
        bag.for_each_message(None, |m| {
            ros::decode_header(Path::new("x.bag"), 0, m.data, Encoding::Ros1)?;
            out.push(Msg {
                conn: m.connection.id,
                topic: m.connection.topic.clone(),
                msg_type: m.connection.msg_type.clone(),
                time: m.time,
                data: m.data.to_vec(),
            });
            Ok(())
        })?;
        Ok(out)
    };
    for compression in [Compression::None, Compression::Bz2, Compression::Lz4] {
        let good = write_bag(&msgs, compression, 300);
        assert_eq!(open(&good).unwrap().len(), 40);
        // Cut anywhere, flip any byte: Ok or a typed error, never a panic.
        for cut in (0..good.len()).step_by(7) {
            assert!(open(&good[..cut]).is_err(), "cut at {cut}");
            let mut b = good.clone();
            b[cut] ^= 0xA5;
            let _ = open(&b);
        }
    }

    let good = write_bag(&msgs, Compression::None, 300);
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
    let bz = write_bag(&bomb[..1], Compression::Bz2, 1 << 21);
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
