use std::path::Path;

use tdfa_data::scanfile::{
    HEADER_LEN, INDEX_ENTRY_LEN, ScanFile, parse_scan_file, read_scan_file, write_scan_file,
};
use tdfa_data::{Dataset, Error, Pose, read_poses, write_poses};

use crate::{manifest, sequence};

#[test]
fn dataset_round_trips_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let seqs = vec![
        sequence("1-1", 1, 1, 12, 0.0, 0.0, true),
        sequence("1-2", 1, 2, 9, 0.3, 0.0, false),
    ];
    let mut m = manifest("rt");
    m.train = vec!["1-1".into()];
    Dataset::write(dir.path(), m, &seqs).unwrap();
    let ds = Dataset::open(dir.path()).unwrap();
    assert_eq!(ds.manifest().sequences.len(), 2);
    for s in &seqs {
        let back = ds.read_sequence(&s.info.name).unwrap();
        assert_eq!(back.scans, s.scans);
        assert_eq!(back.poses, s.poses);
        assert_eq!(back.ego_velocity, s.ego_velocity);
        assert_eq!(back.labels, s.labels);
        // Random access gives the same scans.
        let mut f = ds.scan_file(&s.info.name).unwrap();
        assert_eq!(f.len(), s.scans.len());
        for i in [0, s.scans.len() / 2, s.scans.len() - 1] {
            assert_eq!(f.read_scan(i).unwrap().scan, s.scans[i]);
        }
        assert!(f.read_scan(s.scans.len()).is_err());
    }
    // Writing is atomic: no temporary files are left behind.
    let leftovers: Vec<_> = walk(dir.path())
        .into_iter()
        .filter(|p| p.contains(".tmp-"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
}

fn walk(dir: &Path) -> Vec<String> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p.display().to_string());
        }
    }
    out
}

fn good_file() -> Vec<u8> {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("scans.bin");
    let s = sequence("x", 1, 1, 6, 0.0, 0.0, true);
    write_scan_file(&path, &s.scans, s.labels.as_deref()).unwrap();
    std::fs::read(path).unwrap()
}

/// Checks that `bytes` gives a Corrupt error at `offset` (or a Version
/// error), from both the whole-file and the random-access readers.
fn check_corrupt(name: &str, bytes: &[u8], offset: Option<u64>) {
    let path = Path::new("test.bin");
    match parse_scan_file(path, bytes) {
        Err(Error::Corrupt {
            offset: got,
            path: p,
            ..
        }) => {
            assert_eq!(p, path);
            if let Some(want) = offset {
                assert_eq!(got, want, "{name}");
            }
        }
        Err(Error::Version { found, .. }) if offset.is_none() => assert_eq!(found, 2),
        other => panic!("{name}: {other:?}"),
    }
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("f.bin");
    std::fs::write(&file, bytes).unwrap();
    let opened = ScanFile::open(&file)
        .and_then(|mut f| (0..f.len()).try_for_each(|i| f.read_scan(i).map(drop)));
    assert!(opened.is_err(), "{name}: random access accepted it");
    assert!(read_scan_file(&file).is_err(), "{name}");
}

fn put_u64(b: &mut [u8], at: usize, v: u64) {
    b[at..at + 8].copy_from_slice(&v.to_le_bytes());
}

#[test]
fn each_malformed_scan_file_gives_its_typed_error() {
    let good = good_file();
    assert!(parse_scan_file(Path::new("ok"), &good).is_ok());
    let len = good.len() as u64;
    let index_offset = u64::from_le_bytes(good[24..32].try_into().unwrap());

    check_corrupt("empty", &[], Some(0));
    check_corrupt("short header", &good[..40], Some(0));
    let mut bad = good.clone();
    bad[0] = b'X';
    check_corrupt("magic", &bad, Some(0));
    let mut bad = good.clone();
    bad[8..12].copy_from_slice(&2u32.to_le_bytes());
    check_corrupt("version", &bad, None);
    let mut bad = good.clone();
    bad[12] = 0x80;
    check_corrupt("flags", &bad, Some(12));
    // A header claiming far more scans than the file holds: no allocation
    // from the claim, an error at the count's offset.
    let mut bad = good.clone();
    put_u64(&mut bad, 16, u64::MAX / 2);
    check_corrupt("huge count", &bad, Some(16));
    let mut bad = good.clone();
    put_u64(&mut bad, 24, len + 100);
    check_corrupt("index past the end", &bad, Some(24));
    // Truncation anywhere breaks the count/index relation.
    for cut in [len - 1, len - INDEX_ENTRY_LEN, index_offset, HEADER_LEN + 3] {
        // Before the index, the index offset is past the end; after it, the
        // scan count no longer matches the index's length.
        let at = if cut >= index_offset {
            16
        } else if cut >= HEADER_LEN {
            24
        } else {
            0
        };
        check_corrupt("truncated", &good[..cut as usize], Some(at));
    }
    // An index entry claiming a huge point count.
    let mut bad = good.clone();
    let entry = index_offset as usize + 2 * INDEX_ENTRY_LEN as usize;
    bad[entry + 8..entry + 12].copy_from_slice(&u32::MAX.to_le_bytes());
    check_corrupt("huge points", &bad, Some(entry as u64));
    // An index entry pointing elsewhere.
    let mut bad = good.clone();
    let first = u64::from_le_bytes(bad[entry..entry + 8].try_into().unwrap());
    put_u64(&mut bad, entry, first + 4);
    check_corrupt("moved record", &bad, Some(entry as u64));
    // A record whose own count disagrees with the index.
    let mut bad = good.clone();
    let rec = first as usize;
    let n = u32::from_le_bytes(bad[rec + 8..rec + 12].try_into().unwrap());
    bad[rec + 8..rec + 12].copy_from_slice(&(n + 1).to_le_bytes());
    check_corrupt("record count", &bad, Some(first + 8));
    // A NaN timestamp.
    let mut bad = good.clone();
    bad[rec..rec + 8].copy_from_slice(&f64::NAN.to_le_bytes());
    check_corrupt("nan timestamp", &bad, Some(first));
}

#[test]
fn poses_with_nan_or_bad_rows_are_errors_with_offsets() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("poses.csv");
    write_poses(
        &path,
        &[
            Pose::planar(0.0, 1.0, 2.0, 0.0, 0.3),
            Pose::planar(0.1, 1.5, 2.0, 0.0, 0.3),
        ],
    )
    .unwrap();
    assert_eq!(read_poses(&path).unwrap().len(), 2);
    let header_len = tdfa_data::POSES_HEADER.len() as u64 + 1;
    for (what, text, offset) in [
        (
            "nan",
            format!("{}\n0,NaN,0,0,0,0,0,1\n", tdfa_data::POSES_HEADER),
            header_len,
        ),
        (
            "short",
            format!("{}\n0,1,2\n", tdfa_data::POSES_HEADER),
            header_len,
        ),
        (
            "long",
            format!("{}\n0,1,2,3,0,0,0,1,9\n", tdfa_data::POSES_HEADER),
            header_len,
        ),
        (
            "word",
            format!("{}\n0,x,2,3,0,0,0,1\n", tdfa_data::POSES_HEADER),
            header_len,
        ),
        (
            "quaternion",
            format!("{}\n0,1,2,3,0,0,0,2\n", tdfa_data::POSES_HEADER),
            header_len,
        ),
        ("header", "t,x\n0,1,2,3,0,0,0,1\n".to_string(), 0),
    ] {
        std::fs::write(&path, text).unwrap();
        match read_poses(&path) {
            Err(Error::Corrupt { offset: got, .. }) => assert_eq!(got, offset, "{what}"),
            other => panic!("{what}: {other:?}"),
        }
    }
    // NaN poses are refused when writing, too.
    assert!(write_poses(&path, &[Pose::planar(0.0, f64::NAN, 0.0, 0.0, 0.0)]).is_err());
}

#[test]
fn poses_and_scans_of_different_counts_are_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let s = sequence("1-1", 1, 1, 8, 0.0, 0.0, false);
    Dataset::write(dir.path(), manifest("m"), std::slice::from_ref(&s)).unwrap();
    let poses_path = dir.path().join("sequences/1-1/poses.csv");
    write_poses(&poses_path, &s.poses[..5]).unwrap();
    let ds = Dataset::open(dir.path()).unwrap();
    match ds.read_sequence("1-1") {
        Err(Error::Corrupt { path, .. }) => assert_eq!(path, poses_path),
        other => panic!("{other:?}"),
    }
    // And in memory, before anything is written.
    let mut bad = s.clone();
    bad.poses.pop();
    assert!(matches!(
        Dataset::write(dir.path().join("x"), manifest("m"), &[bad]),
        Err(Error::Invalid { .. })
    ));
    assert!(matches!(
        ds.read_sequence("9-9"),
        Err(Error::UnknownSequence { .. })
    ));
}

#[test]
fn manifest_errors_name_the_key() {
    let dir = tempfile::tempdir().unwrap();
    let s = sequence("1-1", 1, 1, 3, 0.0, 0.0, false);
    Dataset::write(dir.path(), manifest("m"), &[s]).unwrap();
    let path = dir.path().join("manifest.toml");
    let good = std::fs::read_to_string(&path).unwrap();
    for (what, text, needle) in [
        ("unknown key", format!("colour = 3\n{good}"), "colour"),
        (
            "wrong type",
            good.replace("frame_rate_hz = 10.0", "frame_rate_hz = \"fast\""),
            "frame_rate_hz",
        ),
        (
            "version",
            good.replace("format_version = 1", "format_version = 7"),
            "version 7",
        ),
        (
            "bad train",
            good.replace("train = []", "train = [\"4-4\"]"),
            "4-4",
        ),
    ] {
        std::fs::write(&path, text).unwrap();
        let err = Dataset::open(dir.path()).unwrap_err().to_string();
        assert!(err.contains(needle), "{what}: {err}");
    }
}

mod fuzz {
    use proptest::prelude::*;

    use super::{good_file, parse_scan_file};

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(512))]

        #[test]
        fn mutated_scan_files_never_panic(edits in prop::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..6), cut in any::<prop::sample::Index>()) {
            let mut bytes = good_file();
            for (at, v) in edits {
                let i = at.index(bytes.len());
                bytes[i] = v;
            }
            let keep = cut.index(bytes.len() + 1);
            let _ = parse_scan_file(std::path::Path::new("fuzz"), &bytes[..keep]);
        }

        #[test]
        fn random_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..300)) {
            let _ = parse_scan_file(std::path::Path::new("fuzz"), &bytes);
        }
    }
}
