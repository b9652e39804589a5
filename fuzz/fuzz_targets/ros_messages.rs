//! ROS message decoders (PointCloud2, PointCloud, Imu, Header) on
//! arbitrary bytes, in both encodings.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;
use tdfa_data::formats::FieldMap;
use tdfa_data::formats::ros::{self, Encoding};

fuzz_target!(|data: &[u8]| {
    let p = Path::new("fuzz.msg");
    let map = FieldMap::default();
    for enc in [Encoding::Ros1, Encoding::Cdr] {
        let _ = ros::decode_point_cloud2(p, 0, data, enc, &map);
        let _ = ros::decode_point_cloud(p, 0, data, enc, &map);
        let _ = ros::decode_imu(p, 0, data, enc);
        let _ = ros::decode_header(p, 0, data, enc);
    }
});
