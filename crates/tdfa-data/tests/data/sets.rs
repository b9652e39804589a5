//! Recording sets: the validation split in the manifest and the protocol,
//! `times.txt`, numbered PCD folders, `check` and `merge`.

use std::path::Path;

use tdfa_data::formats::FieldMap;
use tdfa_data::formats::pcd::{PcdData, read_dir_with_times, write_pcd};
use tdfa_data::formats::times::read_times;
use tdfa_data::{
    CheckOptions, Dataset, Error, MergeOptions, Radii, Split, check, merge, split_sets,
};

use crate::{manifest, sequence};

/// Scenario 1 (1-1 database, 1-2 and 1-3 queries), scenario 2 (2-1, 2-2),
/// scenario 9 a training town (9-1, 9-2).
fn roles_dataset(root: &Path, validation: &[&str]) -> Dataset {
    let seqs = vec![
        sequence("1-1", 1, 1, 20, 0.0, 0.0, false),
        sequence("1-2", 1, 2, 20, 0.5, 0.0, false),
        sequence("1-3", 1, 3, 20, 1.0, 0.0, false),
        sequence("2-1", 2, 1, 10, 0.0, 0.0, false),
        sequence("2-2", 2, 2, 10, 0.5, 0.0, false),
        sequence("9-1", 9, 1, 10, 0.0, 0.0, false),
        sequence("9-2", 9, 2, 10, 0.5, 0.0, false),
    ];
    let mut m = manifest("roles");
    m.train = vec!["9-1".into()];
    m.train_only_scenarios = vec![9];
    m.validation = validation.iter().map(|s| s.to_string()).collect();
    Dataset::write(root, m, &seqs).unwrap()
}

fn set_names(ds: &Dataset, split: Split<'_>) -> Vec<String> {
    let seqs: Vec<_> = ds
        .manifest()
        .sequences
        .iter()
        .map(|s| ds.read_sequence(&s.name).unwrap())
        .collect();
    let views: Vec<_> = seqs.iter().map(tdfa_data::Sequence::poses_view).collect();
    split_sets(
        &views,
        &ds.manifest().train_only_scenarios,
        split,
        Radii::default(),
    )
    .into_iter()
    .map(|s| format!("{}:{}:{}", s.name, s.database.len(), s.queries.len()))
    .collect()
}

#[test]
fn the_validation_split_is_scored_apart_and_never_in_the_test_sets() {
    let tmp = tempfile::tempdir().unwrap();
    // A held-out traversal of a test town and of the training town.
    let ds = roles_dataset(tmp.path(), &["1-3", "9-2"]);
    let v = &ds.manifest().validation;
    // Test: 1-2 and 2-2 against their databases; All over both towns.
    assert_eq!(
        set_names(
            &ds,
            Split::Test {
                validation: v,
                reverse: &[]
            }
        ),
        ["1-2:20:20", "2-2:10:10", "All:30:30"]
    );
    // Validation: 1-3 against 1-1, 9-2 against 9-1 (a train-only town).
    assert_eq!(
        set_names(&ds, Split::Validation(v)),
        ["1-3:20:20", "9-2:10:10", "All:30:30"]
    );
    // A whole validation town (2-2) takes its database out of the test "All".
    let tmp2 = tempfile::tempdir().unwrap();
    let ds = roles_dataset(tmp2.path(), &["2-2"]);
    let v = &ds.manifest().validation;
    assert_eq!(
        set_names(
            &ds,
            Split::Test {
                validation: v,
                reverse: &[]
            }
        ),
        ["1-2:20:20", "1-3:20:20", "All:20:40"]
    );
    // No split: every query sequence is a test set, as before.
    assert_eq!(
        set_names(&ds, Split::ALL_TESTS),
        ["1-2:20:20", "1-3:20:20", "2-2:10:10", "All:30:50"]
    );
}

#[test]
fn reversed_traversals_are_pooled_in_their_own_set_and_never_in_all() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = roles_dataset(tmp.path(), &[]);
    let mut m = ds.manifest().clone();
    m.reverse = vec!["1-3".into()];
    // 1-2 and 2-2 are the forward test sets and make "All"; 1-3's queries
    // are scored against All's database in "reverse" alone.
    assert_eq!(
        set_names(&ds, m.test_split()),
        ["1-2:20:20", "2-2:10:10", "All:30:30", "reverse:30:20"]
    );
    // The validation split knows no reverse set.
    assert_eq!(
        set_names(&ds, Split::Validation(&["1-3".to_string()])),
        ["1-3:20:20", "All:20:20"]
    );
    let path = tmp.path().join("manifest.toml");
    m.reverse = vec!["8-1".into()];
    let e = m.validate(&path).unwrap_err().to_string();
    assert!(e.contains("reverse lists `8-1`"), "{e}");
    m.reverse = vec!["1-3".into(), "1-3".into()];
    let e = m.validate(&path).unwrap_err().to_string();
    assert!(e.contains("twice"), "{e}");
}

#[test]
fn check_notes_a_query_sequence_that_faces_the_other_way_unlisted() {
    let tmp = tempfile::tempdir().unwrap();
    let seqs = vec![
        sequence("1-1", 1, 1, 20, 0.0, 0.0, false),
        sequence("1-2", 1, 2, 20, 0.5, 0.0, false),
        sequence("1-3", 1, 3, 20, 19.5, std::f64::consts::PI, false),
    ];
    let mut m = manifest("reversed");
    m.train = vec!["1-1".into()];
    let ds = Dataset::write(tmp.path(), m.clone(), &seqs).unwrap();
    let report = check(&ds, CheckOptions::default());
    let note = report.notes.iter().find(|n| n.contains("1-3"));
    assert!(
        note.is_some_and(|n| n.contains("list it in `reverse`")),
        "{:?}",
        report.notes
    );
    assert!(!report.notes.iter().any(|n| n.contains("sequence 1-2")));
    // Listed, it is a reverse query and the note goes.
    let tmp2 = tempfile::tempdir().unwrap();
    m.reverse = vec!["1-3".into()];
    let ds = Dataset::write(tmp2.path(), m, &seqs).unwrap();
    let report = check(&ds, CheckOptions::default());
    assert!(
        !report.notes.iter().any(|n| n.contains("`reverse`")),
        "{:?}",
        report.notes
    );
    let role = |name: &str| {
        report
            .sequences
            .iter()
            .find(|s| s.name == name)
            .map(|s| s.role.clone())
    };
    assert_eq!(role("1-3").as_deref(), Some("reverse query"));
    assert_eq!(role("1-2").as_deref(), Some("test query"));
}

#[test]
fn manifest_roles_must_name_sequences_and_be_disjoint() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = roles_dataset(tmp.path(), &["1-3"]);
    let mut m = ds.manifest().clone();
    let path = tmp.path().join("manifest.toml");
    m.validation = vec!["7-7".into()];
    let e = m.validate(&path).unwrap_err().to_string();
    assert!(e.contains("validation lists `7-7`"), "{e}");
    m.validation = vec!["9-1".into()];
    let e = m.validate(&path).unwrap_err().to_string();
    assert!(e.contains("both train and validation"), "{e}");
    m.validation = vec!["1-3".into(), "1-3".into()];
    let e = m.validate(&path).unwrap_err().to_string();
    assert!(e.contains("twice"), "{e}");
    // An old manifest without the key reads, with no split.
    let text = std::fs::read_to_string(&path).unwrap();
    let old: String = text
        .lines()
        .filter(|l| !l.starts_with("validation"))
        .map(|l| format!("{l}\n"))
        .collect();
    std::fs::write(&path, old).unwrap();
    assert!(
        Dataset::open(tmp.path())
            .unwrap()
            .manifest()
            .validation
            .is_empty()
    );
}

#[test]
fn times_files_are_strict_and_name_the_line() {
    let tmp = tempfile::tempdir().unwrap();
    let p = tmp.path().join("times.txt");
    std::fs::write(&p, "# KITTI\n0.000000e+00\n1.036e-01 extra\n\n0.2072\n").unwrap();
    assert_eq!(read_times(&p).unwrap(), [0.0, 0.1036, 0.2072]);
    for (text, want) in [
        ("0.1\n0.1\n", "line 2: time 0.1 s is not after"),
        ("0.1\n0.3\n0.2\n", "line 3"),
        ("0.1\nabc\n", "line 2: `abc` is not a time"),
        ("0.1\nNaN\n", "line 2"),
        ("\n# nothing\n", "no times"),
    ] {
        std::fs::write(&p, text).unwrap();
        let e = read_times(&p).unwrap_err();
        assert!(matches!(e, Error::Corrupt { .. }), "{e}");
        let e = e.to_string();
        assert!(e.contains("times.txt") && e.contains(want), "{want}: {e}");
    }
}

#[test]
fn numbered_pcds_are_ordered_by_number_and_timed_by_the_times_file() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("radar");
    std::fs::create_dir_all(&dir).unwrap();
    let s = sequence("1-1", 1, 1, 12, 0.0, 0.0, false);
    // 1.pcd .. 12.pcd: name order would put 10, 11, 12 before 2.
    for (k, scan) in s.scans.iter().enumerate() {
        write_pcd(&dir.join(format!("{}.pcd", k + 1)), scan, PcdData::Binary).unwrap();
    }
    let times = tmp.path().join("times.txt");
    let t: Vec<f64> = (0..12).map(|k| 5.0 + 0.25 * f64::from(k)).collect();
    let text: String = t.iter().map(|v| format!("{v}\n")).collect();
    std::fs::write(&times, &text).unwrap();
    let got = read_dir_with_times(&dir, &FieldMap::default(), &times).unwrap();
    assert_eq!(got.len(), 12);
    for (k, g) in got.iter().enumerate() {
        assert_eq!(g.timestamp_secs(), t[k]);
        assert_eq!(g.x(), s.scans[k].x(), "scan {k} out of order");
    }
    // One line too few: the error names the times file and both counts.
    std::fs::write(&times, text.lines().take(11).collect::<Vec<_>>().join("\n")).unwrap();
    let e = read_dir_with_times(&dir, &FieldMap::default(), &times)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("times.txt") && e.contains("11 times for 12 PCD files"),
        "{e}"
    );
    // Two files of one number.
    std::fs::write(&times, &text).unwrap();
    std::fs::copy(dir.join("3.pcd"), dir.join("scan_03.pcd")).unwrap();
    let e = read_dir_with_times(&dir, &FieldMap::default(), &times)
        .unwrap_err()
        .to_string();
    assert!(e.contains("the same number 3"), "{e}");
}

#[test]
fn check_reports_roles_counts_and_every_protocol_problem() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = roles_dataset(tmp.path(), &["1-3"]);
    let r = check(&ds, CheckOptions::default());
    assert!(r.ok(), "{:?}", r.problems);
    let row = |n: &str| r.sequences.iter().find(|s| s.name == n).unwrap().clone();
    assert_eq!(row("1-1").role, "database");
    assert_eq!(row("1-2").role, "test query");
    assert_eq!(row("1-3").role, "validation query");
    assert_eq!(row("9-1").role, "train, train-only");
    // 2-2 runs x = 0.5..9.5 against 2-1's 0..9: every scan has a match.
    assert_eq!(row("2-2").queries, Some((10, 10)));
    assert_eq!(row("1-1").path_m, 19.0);
    assert_eq!(row("1-1").time_span_secs, [100.0, 100.0 + 0.1 * 19.0]);
    assert_eq!(row("1-1").windows, 18);
    assert!(
        r.table().contains("| 1-3 | validation query | 20 |"),
        "{}",
        r.table()
    );

    // A query sequence without a database (its scenario's one traversal),
    // a query that never comes near its database, a pose jump, and a
    // validation sequence that is a database.
    let tmp = tempfile::tempdir().unwrap();
    let mut far = sequence("2-2", 2, 2, 10, 500.0, 0.0, false);
    far.poses[5].position[1] = 300.0;
    let seqs = vec![
        sequence("1-1", 1, 1, 20, 0.0, 0.0, false),
        sequence("1-2", 1, 2, 20, 0.5, 0.0, false),
        sequence("2-1", 2, 1, 10, 0.0, 0.0, false),
        far,
        sequence("5-2", 5, 2, 10, 0.0, 0.0, false),
    ];
    let mut m = manifest("broken");
    m.validation = vec!["2-1".into()];
    let ds = Dataset::write(tmp.path(), m, &seqs).unwrap();
    let r = check(&ds, CheckOptions::default());
    let all = r.problems.join("\n");
    assert!(!r.ok());
    assert!(all.contains("scenario 5 has one traversal (5-2)"), "{all}");
    assert!(
        all.contains("sequence 2-2: none of its 10 scans has a database scan (2-1) within 5 m"),
        "{all}"
    );
    assert!(all.contains("sequence 2-2: the pose jumps"), "{all}");
    assert!(all.contains("validation lists 2-1, the database"), "{all}");

    // A corrupt scan file is a problem naming the file; the rest is checked.
    let scans = tmp.path().join("sequences/1-2/scans.bin");
    let mut bytes = std::fs::read(&scans).unwrap();
    bytes[0] = b'X';
    std::fs::write(&scans, bytes).unwrap();
    let r = check(&ds, CheckOptions::default());
    assert!(
        r.problems.iter().any(|p| p.contains("1-2/scans.bin")),
        "{:?}",
        r.problems
    );
    assert!(r.sequences.iter().any(|s| s.name == "1-1"));
}

#[test]
fn merge_copies_sequences_keeps_roles_and_renumbers_only_when_told() {
    let tmp = tempfile::tempdir().unwrap();
    let write = |dir: &str, seqs: Vec<tdfa_data::Sequence>, train: &[&str]| {
        let mut m = manifest(dir);
        m.train = train.iter().map(|s| s.to_string()).collect();
        Dataset::write(tmp.path().join(dir), m, &seqs).unwrap()
    };
    let a = write(
        "a",
        vec![
            sequence("1-1", 1, 1, 8, 0.0, 0.0, true),
            sequence("1-2", 1, 2, 8, 0.5, 0.0, false),
        ],
        &["1-1"],
    );
    // b: another traversal of place 1, converted apart.
    let b = write("b", vec![sequence("1-3", 1, 3, 8, 1.0, 0.0, false)], &[]);
    // c: another place that was also called 1.
    let c = write(
        "c",
        vec![
            sequence("1-1", 1, 1, 5, 0.0, 0.0, false),
            sequence("1-2", 1, 2, 5, 0.5, 0.0, false),
        ],
        &["1-1"],
    );

    let out = tmp.path().join("ab");
    let merged = merge(&out, &[a.clone(), b], &MergeOptions::default()).unwrap();
    assert_eq!(merged.shared_scenarios, [1]);
    let m = merged.dataset.manifest();
    let names: Vec<&str> = m.sequences.iter().map(|s| s.name.as_str()).collect();
    assert_eq!(names, ["1-1", "1-2", "1-3"]);
    assert_eq!(m.train, ["1-1"]);
    let back = Dataset::open(&out).unwrap();
    assert_eq!(
        back.read_sequence("1-1").unwrap(),
        a.read_sequence("1-1").unwrap()
    );

    // A clashing name is an error unless scenarios are renumbered.
    let out = tmp.path().join("ac");
    let e = merge(&out, &[a.clone(), c.clone()], &MergeOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("sequence `1-1` is in both") && e.contains("--renumber-scenarios"),
        "{e}"
    );
    assert!(!out.join("manifest.toml").exists());
    let opts = MergeOptions {
        renumber_scenarios: true,
        name: Some("a and c".into()),
    };
    let merged = merge(&out, &[a.clone(), c.clone()], &opts).unwrap();
    assert_eq!(merged.renumbered, [(c.root().to_path_buf(), 1, 2)]);
    let m = merged.dataset.manifest();
    let names: Vec<(&str, u32)> = m
        .sequences
        .iter()
        .map(|s| (s.name.as_str(), s.scenario))
        .collect();
    assert_eq!(names, [("1-1", 1), ("1-2", 1), ("2-1", 2), ("2-2", 2)]);
    assert_eq!(m.train, ["1-1", "2-1"]);
    assert_eq!(m.name, "a and c");
    let mut want = c.read_sequence("1-2").unwrap();
    want.info.name = "2-2".into();
    want.info.scenario = 2;
    assert_eq!(
        Dataset::open(&out).unwrap().read_sequence("2-2").unwrap(),
        want
    );

    // Into a folder that holds something, or with another sensor: refused.
    let e = merge(&out, &[a.clone(), c.clone()], &opts)
        .unwrap_err()
        .to_string();
    assert!(e.contains("not empty"), "{e}");
    let mut m = manifest("d");
    m.sensor.max_range_m = 200.0;
    let d = Dataset::write(
        tmp.path().join("d"),
        m,
        &[sequence("4-1", 4, 1, 5, 0.0, 0.0, false)],
    )
    .unwrap();
    let e = merge(&tmp.path().join("ad"), &[a, d], &opts)
        .unwrap_err()
        .to_string();
    assert!(e.contains("a dataset has one sensor"), "{e}");
}

#[test]
fn a_file_or_an_empty_folder_is_not_a_dataset_and_says_so() {
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("scan.bin");
    std::fs::write(&file, b"x").unwrap();
    let e = Dataset::open(&file).unwrap_err().to_string();
    assert!(e.contains("is a file, not a dataset folder"), "{e}");
    let e = Dataset::open(tmp.path()).unwrap_err().to_string();
    assert!(e.contains("has no manifest.toml"), "{e}");
}
