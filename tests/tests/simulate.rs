//! From the simulator to the dataset on disk and back.

use anyhow::Result;
use tdfa::data::Dataset;
use tdfa::sim::{SimConfig, simulate};

fn files(dir: &std::path::Path) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).expect("read_dir") {
            let p = e.expect("entry").path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let rel = p.strip_prefix(dir).expect("prefix").display().to_string();
                out.push((rel, std::fs::read(&p).expect("read")));
            }
        }
    }
    out.sort();
    out
}

#[test]
fn simulated_dataset_is_byte_identical_on_1_and_2_threads() -> Result<()> {
    let cfg = SimConfig::tiny();
    let (a, b) = (tempfile::tempdir()?, tempfile::tempdir()?);
    tdfa::write_simulated_dataset(&cfg, a.path())?;
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    one.install(|| tdfa::write_simulated_dataset(&cfg, b.path()))?;
    let (fa, fb) = (files(a.path()), files(b.path()));
    assert!(
        fa.len() >= 7,
        "{:?}",
        fa.iter().map(|f| &f.0).collect::<Vec<_>>()
    );
    assert_eq!(fa, fb);
    Ok(())
}

#[test]
fn dataset_read_back_equals_the_simulation() -> Result<()> {
    let cfg = SimConfig::tiny();
    let dir = tempfile::tempdir()?;
    tdfa::write_simulated_dataset(&cfg, dir.path())?;
    let ds = Dataset::open(dir.path())?;
    assert_eq!(ds.manifest().train, vec!["1-1".to_string()]);
    for s in simulate(&cfg)? {
        let back = ds.read_sequence(&s.name)?;
        assert_eq!(back.scans, s.scans);
        assert_eq!(back.labels.as_ref(), Some(&s.labels));
        assert_eq!(back.ego_velocity.as_ref(), Some(&s.ego_velocity));
        for (p, q) in back.poses.iter().zip(&s.poses) {
            assert_eq!(p.timestamp_secs, q.timestamp_secs);
            assert!((p.yaw() - q.yaw).abs() < 1e-9);
            assert_eq!([p.position[0], p.position[1]], [q.x, q.y]);
        }
    }
    Ok(())
}
