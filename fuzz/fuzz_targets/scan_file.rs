//! tdfa's own packed scan file (`scans.bin`) from arbitrary bytes.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;
use tdfa_data::scanfile::parse_scan_file;

fuzz_target!(|data: &[u8]| {
    let _ = parse_scan_file(Path::new("fuzz/scans.bin"), data);
});
