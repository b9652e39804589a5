//! A PCD file (any DATA encoding) from arbitrary bytes, with both field maps.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;
use tdfa_data::formats::pcd::{FieldMap, parse_pcd};

fuzz_target!(|data: &[u8]| {
    let p = Path::new("fuzz.pcd");
    let _ = parse_pcd(p, data, &FieldMap::default(), 0.0);
    let nu = FieldMap::NuScenes {
        vx: "vx".into(),
        vy: "vy".into(),
    };
    let _ = parse_pcd(p, data, &nu, 0.0);
});
