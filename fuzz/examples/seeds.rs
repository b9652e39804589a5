//! Writes small valid inputs for each target to `corpus/<target>/`, so
//! that fuzzing starts past the magic numbers: `cargo run --example seeds`
//! (from `fuzz/`), then `cargo +nightly fuzz run rosbag`.

use std::collections::BTreeMap;
use std::io::Cursor;
use std::path::Path;

use tdfa_data::formats::pcd::{PcdData, encode_pcd};
use tdfa_data::formats::rosbag::{BagMessage, Compression, RosTime, encode_bag};
use tdfa_data::formats::vod::{VodRadarScan, encode_radar_bin};
use tdfa_radar::{RadarPoint, RadarScan};

fn scan() -> RadarScan {
    let pts: Vec<RadarPoint> = (0..6)
        .map(|i| RadarPoint {
            x: 2.0 + i as f32,
            y: 0.5 * i as f32,
            z: 0.1,
            v_r: -1.0,
            rcs: 3.0,
        })
        .collect();
    RadarScan::from_points(&pts, 1.0)
}

fn write(dir: &Path, name: &str, bytes: &[u8]) -> std::io::Result<()> {
    std::fs::create_dir_all(dir)?;
    std::fs::write(dir.join(name), bytes)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("corpus");
    let s = scan();
    let msgs: Vec<BagMessage> = (0..3)
        .map(|k| BagMessage {
            conn: 0,
            topic: "/radar".into(),
            msg_type: "sensor_msgs/PointCloud2".into(),
            time: RosTime { sec: 10 + k, nsec: 0 },
            data: tdfa_data::formats::ros::encode_point_cloud2(&s, k, RosTime { sec: 10 + k, nsec: 0 }, "radar"),
        })
        .collect();
    for c in [Compression::None, Compression::Bz2, Compression::Lz4] {
        write(&root.join("rosbag"), c.name(), &encode_bag(&msgs, c, 64)?)?;
    }
    write(&root.join("ros_messages"), "pc2", &msgs[0].data)?;
    for d in [PcdData::Ascii, PcdData::Binary, PcdData::BinaryCompressed] {
        write(&root.join("pcd"), &format!("{d:?}"), &encode_pcd(&s, d))?;
    }
    let vod = VodRadarScan {
        scan: s.clone(),
        v_r_compensated: vec![],
        time: vec![],
    };
    write(&root.join("vod_bin"), "six", &encode_radar_bin(&vod)?)?;
    let tmp = std::env::temp_dir().join(format!("tdfa-seed-{}.bin", std::process::id()));
    tdfa_data::scanfile::write_scan_file(&tmp, &[s.clone(), s], None)?;
    write(&root.join("scan_file"), "two", &std::fs::read(&tmp)?)?;
    std::fs::remove_file(&tmp)?;
    for c in [None, Some(mcap::Compression::Zstd), Some(mcap::Compression::Lz4)] {
        let mut out = Cursor::new(Vec::new());
        let mut w = mcap::WriteOptions::new()
            .compression(c)
            .chunk_size(Some(256))
            .create(&mut out)?;
        let schema = w.add_schema("sensor_msgs/PointCloud2", "ros1msg", b"")?;
        let ch = w.add_channel(schema, "/radar", "ros1", &BTreeMap::new())?;
        for (k, m) in msgs.iter().enumerate() {
            let h = mcap::records::MessageHeader {
                channel_id: ch,
                sequence: k as u32,
                log_time: 10_000_000_000 + k as u64,
                publish_time: 0,
            };
            w.write_to_known_channel(&h, &m.data)?;
        }
        w.finish()?;
        drop(w);
        write(&root.join("mcap"), &format!("{c:?}"), &out.into_inner())?;
    }
    println!("seeds written under {}", root.display());
    Ok(())
}
