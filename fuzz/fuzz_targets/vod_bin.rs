//! A View-of-Delft radar `.bin` from arbitrary bytes.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;
use tdfa_data::formats::vod::parse_radar_bin;

fuzz_target!(|data: &[u8]| {
    let _ = parse_radar_bin(Path::new("fuzz.bin"), data, 0.0);
});
