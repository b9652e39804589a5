//! An MCAP file from arbitrary bytes, read through the radar scan path.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;
use tdfa_data::formats::mcap::{self, McapLimits};
use tdfa_data::formats::ros::RadarTopic;

fuzz_target!(|data: &[u8]| {
    let limits = McapLimits {
        record_length_limit: 16 << 20,
    };
    let p = Path::new("fuzz.mcap");
    if let Ok(summary) = mcap::for_each_message_in(p, data, None, limits, |_| Ok(())) {
        for c in summary.channels.values() {
            let _ = mcap::radar_scans_in(p, data, &RadarTopic::new(c.topic.clone()), limits);
        }
    }
});
