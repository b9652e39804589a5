//! Integration tests of tdfa-retrieval: the projected tree agrees exactly
//! with the flat scan, bad inputs are typed errors, evaluation on a
//! hand-made case.

// Helpers outside #[test] functions may unwrap too: a panic is a failed test.
#![allow(clippy::unwrap_used)]

#[path = "../../benches/data.rs"]
mod data;

use data::{DIM, clustered, structured};
use tdfa_retrieval::{Backend, DescriptorIndex, Error, Exclude, QueryResult, evaluate};

fn ids(v: &[tdfa_retrieval::Neighbour]) -> Vec<usize> {
    v.iter().map(|n| n.index).collect()
}

#[test]
fn projected_tree_returns_exactly_the_flat_neighbours_on_10000_clustered_queries() {
    // Database and queries from the same places (clusters).
    let all = structured(14_000, 80, 1);
    let (db, queries) = all.split_at(4000 * DIM);
    let flat = DescriptorIndex::from_batch(DIM, db, None, Backend::Flat).unwrap();
    for dims in [8, 16, 32] {
        let tree =
            DescriptorIndex::from_batch(DIM, db, None, Backend::ProjectedKdTree { dims }).unwrap();
        let (explained, uses_tree) = tree.projection().unwrap();
        assert_eq!(
            uses_tree,
            explained >= tdfa_retrieval::MIN_EXPLAINED_VARIANCE
        );
        if dims >= 16 {
            assert!(uses_tree, "{dims} dims keep {explained:.3} of the variance");
        }
        let n = if dims == 16 { 10_000 } else { 1000 };
        let q = &queries[..n * DIM];
        for exclude in [Exclude::None, Exclude::AfterIndex(2500)] {
            let a = flat.search_batch(q, 25, exclude).unwrap();
            let b = tree.search_batch(q, 25, exclude).unwrap();
            for (i, (x, y)) in a.iter().zip(&b).enumerate() {
                assert_eq!(ids(x), ids(y), "dims {dims}, query {i}, {exclude:?}");
                assert_eq!(x, y);
            }
        }
    }
}

#[test]
fn without_low_dimensional_structure_the_index_scans_and_stays_exact() {
    let all = clustered(3000, 30, 0.35, 7);
    let (db, queries) = all.split_at(2500 * DIM);
    let flat = DescriptorIndex::from_batch(DIM, db, None, Backend::Flat).unwrap();
    let tree = DescriptorIndex::from_batch(DIM, db, None, Backend::default()).unwrap();
    let (explained, uses_tree) = tree.projection().unwrap();
    assert!(
        !uses_tree && explained < tdfa_retrieval::MIN_EXPLAINED_VARIANCE,
        "{explained}"
    );
    assert_eq!(
        flat.search_batch(queries, 10, Exclude::None).unwrap(),
        tree.search_batch(queries, 10, Exclude::None).unwrap()
    );
}

#[test]
fn online_inserts_and_radius_queries_agree_with_the_flat_scan() {
    let db = structured(700, 20, 3);
    let mut flat = DescriptorIndex::new(DIM, Backend::Flat).unwrap();
    let mut tree = DescriptorIndex::new(DIM, Backend::default()).unwrap();
    for (i, d) in db.chunks(DIM).enumerate() {
        assert_eq!(flat.insert(d, 0.1 * i as f64).unwrap(), i);
        tree.insert(d, 0.1 * i as f64).unwrap();
        if i % 97 == 96 {
            let q = &db[(i / 2) * DIM..(i / 2 + 1) * DIM];
            // Exclude the last 5 s, as a robot excludes the frames it just saw.
            let ex = Exclude::AfterTime(0.1 * i as f64 - 5.0);
            assert_eq!(
                flat.search(q, 10, ex).unwrap(),
                tree.search(q, 10, ex).unwrap()
            );
            assert!(
                flat.search(q, 10, ex)
                    .unwrap()
                    .iter()
                    .all(|n| flat.time(n.index).unwrap() <= 0.1 * i as f64 - 5.0)
            );
            assert_eq!(
                flat.within(q, 0.6, Exclude::None).unwrap(),
                tree.within(q, 0.6, Exclude::None).unwrap()
            );
        }
    }
}

#[test]
fn adversarial_inputs_identical_descriptors_and_a_database_of_one() {
    let same = vec![0.25f32; 200 * DIM];
    for backend in [Backend::Flat, Backend::default()] {
        let idx = DescriptorIndex::from_batch(DIM, &same, None, backend).unwrap();
        let hits = idx.search(&same[..DIM], 5, Exclude::None).unwrap();
        // All tie at distance 0: the lowest indices win, in order.
        assert_eq!(ids(&hits), vec![0, 1, 2, 3, 4]);
        let one = DescriptorIndex::from_batch(DIM, &same[..DIM], None, backend).unwrap();
        assert_eq!(
            ids(&one.search(&same[..DIM], 25, Exclude::None).unwrap()),
            vec![0]
        );
        assert!(
            one.search(&same[..DIM], 25, Exclude::AfterIndex(0))
                .unwrap()
                .len()
                == 1
        );
    }
}

#[test]
fn bad_inputs_are_typed_errors() {
    let db = structured(100, 5, 4);
    let idx = DescriptorIndex::from_batch(DIM, &db, None, Backend::default()).unwrap();
    assert!(matches!(
        idx.search(&db[..DIM - 1], 3, Exclude::None),
        Err(Error::Dimension {
            expected: 256,
            got: 255
        })
    ));
    let mut nan = db[..DIM].to_vec();
    nan[7] = f32::NAN;
    assert!(matches!(
        idx.search(&nan, 3, Exclude::None),
        Err(Error::NonFinite { component: 7, .. })
    ));
    let mut bad = db.clone();
    bad[3 * DIM + 9] = f32::INFINITY;
    assert!(matches!(
        DescriptorIndex::from_batch(DIM, &bad, None, Backend::Flat),
        Err(Error::NonFinite {
            index: 3,
            component: 9
        })
    ));
    let empty = DescriptorIndex::new(DIM, Backend::default()).unwrap();
    assert!(matches!(
        empty.search(&db[..DIM], 3, Exclude::None),
        Err(Error::Empty)
    ));
    assert!(DescriptorIndex::new(DIM, Backend::ProjectedKdTree { dims: 12 }).is_err());
    assert!(DescriptorIndex::from_batch(DIM, &db[..DIM + 3], None, Backend::Flat).is_err());
}

#[test]
fn save_and_load_round_trip_and_reject_corrupt_files() {
    let db = structured(300, 10, 5);
    let times: Vec<f64> = (0..300).map(|i| 100.0 + i as f64).collect();
    let idx = DescriptorIndex::from_batch(DIM, &db, Some(&times), Backend::default()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("db.idx");
    idx.save(&path).unwrap();
    let back = DescriptorIndex::load(&path, Backend::Flat).unwrap();
    assert_eq!(back.len(), 300);
    assert_eq!(back.time(299), Some(399.0));
    let q = &db[17 * DIM..18 * DIM];
    assert_eq!(
        idx.search(q, 7, Exclude::None).unwrap(),
        back.search(q, 7, Exclude::None).unwrap()
    );
    let good = std::fs::read(&path).unwrap();
    let mut cases: Vec<(&str, Vec<u8>)> = vec![
        ("empty", vec![]),
        ("short", good[..20].to_vec()),
        ("truncated", good[..good.len() - 1].to_vec()),
    ];
    let mut magic = good.clone();
    magic[0] = b'X';
    cases.push(("magic", magic));
    let mut huge = good.clone();
    huge[16..24].copy_from_slice(&(u64::MAX / 3).to_le_bytes());
    cases.push(("huge count", huge));
    let mut nan = good.clone();
    nan[24..28].copy_from_slice(&f32::NAN.to_le_bytes());
    cases.push(("nan", nan));
    for (what, bytes) in cases {
        std::fs::write(&path, bytes).unwrap();
        assert!(
            matches!(
                DescriptorIndex::load(&path, Backend::default()),
                Err(Error::Corrupt { .. })
            ),
            "{what}"
        );
    }
}

#[test]
fn recall_and_f1_on_a_hand_made_case() {
    let q = |retrieved: &[(usize, f32)], positives: &[usize], same: bool| QueryResult {
        retrieved: retrieved.to_vec(),
        positives: positives.to_vec(),
        same_direction: same,
    };
    let results = vec![
        q(&[(3, 0.1), (4, 0.2)], &[3], true),           // hit at 1
        q(&[(9, 0.3), (5, 0.4), (6, 0.5)], &[6], true), // hit at 3
        q(&[(1, 0.2), (2, 0.9)], &[7], false),          // miss
        q(&[(8, 0.6)], &[8], false),                    // hit at 1
    ];
    let e = evaluate(&results, 2, 5);
    assert_eq!(e.queries, 4);
    assert_eq!(e.left_out, 2);
    assert_eq!(e.recall, vec![50.0, 50.0, 75.0, 75.0, 75.0]);
    assert_eq!(e.recall_same, (vec![50.0, 50.0, 100.0, 100.0, 100.0], 2));
    assert_eq!(e.recall_opposite, (vec![50.0, 50.0, 50.0, 50.0, 50.0], 2));
    // Top-1 distances sorted: 0.1 ok, 0.2 miss, 0.3 miss, 0.6 ok.
    let pts: Vec<(f64, f64)> = e.pr_curve.iter().map(|&(_, p, r)| (p, r)).collect();
    assert_eq!(
        pts,
        vec![(1.0, 0.25), (0.5, 0.25), (1.0 / 3.0, 0.25), (0.5, 0.5)]
    );
    assert!((e.max_f1 - 0.5).abs() < 1e-12);
    // Before the first wrong top-1 (0.2), one query of four is right.
    assert_eq!(e.recall_at_full_precision, 25.0);
    // A verifier's rejection (an infinite top-1) is no claim: with the
    // wrong 0.2 and 0.3 rejected, the curve is right up to 0.6.
    let mut verified = results.clone();
    verified[1].retrieved[0].1 = f32::INFINITY;
    verified[2].retrieved[0].1 = f32::INFINITY;
    let v = evaluate(&verified, 2, 5);
    assert_eq!(v.recall, e.recall);
    assert_eq!(v.pr_curve.len(), 2);
    assert_eq!(v.recall_at_full_precision, 50.0);
}

#[test]
fn report_states_the_protocol_and_every_set_in_markdown_and_json() {
    let r = QueryResult {
        retrieved: vec![(3, 0.1), (4, 0.2)],
        positives: vec![4],
        same_direction: false,
    };
    let e = evaluate(&[r], 3, 10);
    let report = tdfa_retrieval::Report {
        title: "ScanContext on a hand-made set".into(),
        positive_radius_m: 5.0,
        sets: vec![tdfa_retrieval::SetReport {
            name: "All".into(),
            evaluation: e,
        }],
    };
    let md = report.to_markdown();
    assert!(md.contains("within 5 m"), "{md}");
    assert!(
        md.contains(
            "| All | 1 | 3 | 0.0 | 100.0 | 100.0 | 0, 0.0, 0.0, 0.0 | 1, 0.0, 100.0, 100.0 |"
        ),
        "{md}"
    );
    let json: serde_json::Value = serde_json::from_str(&report.to_json()).unwrap();
    assert_eq!(json["sets"][0]["evaluation"]["left_out"], 3);
    assert_eq!(json["sets"][0]["evaluation"]["recall"][1], 100.0);
    let dir = tempfile::tempdir().unwrap();
    let png = dir.path().join("curves.png");
    report.write_png(&png, 900, 360).unwrap();
    assert_eq!(&std::fs::read(&png).unwrap()[..8], b"\x89PNG\r\n\x1a\n");
}
