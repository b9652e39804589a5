//! A converted public recording loads, and the ego-velocity estimator runs on it.

use std::path::Path;

use anyhow::Result;
use tdfa::data::formats::vod;
use tdfa::data::{Dataset, MANIFEST_VERSION, Manifest, SensorInfo, SequenceInfo};
use tdfa::radar::{EgoVelocityEstimator, scan_rng};

#[test]
fn converted_vod_sample_loads_and_gives_ego_velocities() -> Result<()> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/data/real/vod-example/radar/training");
    if !dir.is_dir() {
        eprintln!("skipping: {} not found", dir.display());
        return Ok(());
    }
    let info = SequenceInfo {
        name: "1-1".into(),
        scenario: 1,
        traversal: 1,
        scans: 0,
        ego_velocity: false,
        labels: false,
    };
    let seq = vod::read_sequence(&dir, info, 10.0)?;
    let out = tempfile::tempdir()?;
    let manifest = Manifest {
        format_version: MANIFEST_VERSION,
        name: "vod".into(),
        frame_rate_hz: 10.0,
        train: vec![],
        train_only_scenarios: vec![],
        validation: vec![],
        reverse: vec![],
        sensor: SensorInfo {
            name: "ZF FRGen21".into(),
            azimuth_fov_deg: 100.0,
            elevation_fov_deg: 20.0,
            max_range_m: 64.0,
        },
        sequences: vec![],
    };
    Dataset::write(out.path(), manifest, &[seq])?;
    let back = Dataset::open(out.path())?.read_sequence("1-1")?;
    let est = EgoVelocityEstimator::new(Default::default())?;
    for (i, scan) in back.scans.iter().enumerate() {
        let e = est.estimate(scan, &mut scan_rng(0, i))?;
        // VoD drives at 2-3 m/s forward (the folder's README).
        assert!((1.5..3.5).contains(&e.velocity[0]), "{:?}", e.velocity);
    }
    Ok(())
}
