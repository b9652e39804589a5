//! A ROS1 bag from arbitrary bytes: open, then read every message and a
//! radar topic. Ok or a typed error; never a panic or a huge allocation.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;
use tdfa_data::formats::ros::RadarTopic;
use tdfa_data::formats::rosbag::{self, Bag, BagLimits};

fuzz_target!(|data: &[u8]| {
    let limits = BagLimits {
        max_chunk_bytes: 16 << 20,
        ..BagLimits::default()
    };
    if let Ok(mut bag) = Bag::from_bytes(Path::new("fuzz.bag"), data, limits) {
        let _ = bag.for_each_message(None, |_| Ok(()));
        let topics: Vec<String> = bag.connections().map(|c| c.topic.clone()).collect();
        for t in topics {
            let _ = rosbag::radar_scans(&mut bag, &RadarTopic::new(t));
        }
    }
});
