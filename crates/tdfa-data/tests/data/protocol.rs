use tdfa_data::{
    FrameRef, NegativeMiner, Radii, SequencePoses, TupleConfig, TupleSampler, WindowConfig,
    evaluation_sets, windows,
};
use tdfa_radar::scan_rng;

use crate::sequence;

/// Scenario 1: database 1-1 along x from 0 to 19 m; query 1-2 along the same
/// road shifted by 0.5 m; query 1-3 driven the other way. Scenario 2:
/// database 2-1 far away in its own frame; query 2-2 starting where 2-1 ends
/// (half its frames have no match). Scenario 9 is a training town.
fn hand_made() -> Vec<tdfa_data::Sequence> {
    vec![
        sequence("1-1", 1, 1, 20, 0.0, 0.0, false),
        sequence("1-2", 1, 2, 20, 0.5, 0.0, false),
        sequence("1-3", 1, 3, 20, 19.0, std::f64::consts::PI, false),
        sequence("2-1", 2, 1, 10, 0.0, 0.0, false),
        sequence("2-2", 2, 2, 10, 5.0, 0.0, false),
        sequence("9-1", 9, 1, 10, 0.0, 0.0, false),
    ]
}

fn views_of(seqs: &[tdfa_data::Sequence]) -> Vec<SequencePoses<'_>> {
    seqs.iter().map(tdfa_data::Sequence::poses_view).collect()
}

#[test]
fn evaluation_sets_follow_the_protocol() {
    let seqs = hand_made();
    let views = views_of(&seqs);
    let sets = evaluation_sets(&views, &[9], Radii::default());
    let names: Vec<&str> = sets.iter().map(|s| s.name.as_str()).collect();
    assert_eq!(names, ["1-2", "1-3", "2-2", "All"]);

    let s1 = &sets[0];
    assert_eq!(s1.database.len(), 20);
    assert!(s1.database.iter().all(|f| f.sequence == 0));
    assert_eq!(s1.queries.len(), 20);
    assert_eq!(s1.left_out, 0);
    // Query 1-2 scan 3 is at x = 3.5: database scans 0..=8 lie within 5 m,
    // the nearest (3 and 4, 0.5 m) first.
    let q = s1
        .queries
        .iter()
        .find(|q| {
            q.frame
                == FrameRef {
                    sequence: 1,
                    scan: 3,
                }
        })
        .unwrap();
    let mut got = q.positives.clone();
    got.sort_unstable();
    assert_eq!(got, (0..=8).collect::<Vec<_>>());
    assert!(q.same_direction);
    // 1-3 is its own set, and drives the other way.
    assert_eq!(sets[1].queries.len(), 20);
    assert!(
        sets[1]
            .queries
            .iter()
            .all(|q| q.frame.sequence == 2 && !q.same_direction)
    );

    // 2-2 spans x = 5..14 against a database at 0..9: x <= 14 is within 5 m of 9.
    let s2 = &sets[2];
    assert_eq!(s2.queries.len() + s2.left_out, 10);
    assert_eq!(s2.left_out, 0);
    let far = crate::sequence("2-2", 2, 2, 10, 12.0, 0.0, false);
    let mut seqs2 = seqs.clone();
    seqs2[4] = far;
    let views2 = views_of(&seqs2);
    let s2b = &evaluation_sets(&views2, &[9], Radii::default())[2];
    // x = 12, 13, 14 match (within 5 m of 9); 15..21 do not.
    assert_eq!((s2b.queries.len(), s2b.left_out), (3, 7));

    // "All" mixes the databases, but positives never cross scenarios even
    // where the coordinates coincide (both towns start at the origin).
    let all = &sets[3];
    assert_eq!(all.database.len(), 30);
    assert_eq!(
        all.queries.len(),
        s1.queries.len() + sets[1].queries.len() + s2.queries.len()
    );
    for q in &all.queries {
        assert!(
            q.positives
                .iter()
                .all(|&d| all.database_scenario[d] == q.scenario)
        );
    }
}

#[test]
fn windows_of_a_sequence() {
    let s = sequence("1-1", 1, 1, 6, 0.0, 0.0, false);
    let t: Vec<f64> = s.scans.iter().map(|s| s.timestamp_secs()).collect();
    assert_eq!(windows(&t, WindowConfig::default()), vec![2, 3, 4, 5]);
}

struct ByIndex;

impl NegativeMiner for ByIndex {
    fn hardness(&self, _query: FrameRef, candidate: FrameRef) -> f64 {
        -(candidate.scan as f64) - 100.0 * candidate.sequence as f64
    }
}

#[test]
fn tuples_respect_radii_headings_and_determinism() {
    // Long enough roads that every frame has negatives beyond 10 m.
    let seqs = [
        sequence("1-1", 1, 1, 60, 0.0, 0.0, false),
        sequence("1-2", 1, 2, 60, 0.5, 0.0, false),
        sequence("1-3", 1, 3, 60, 59.0, std::f64::consts::PI, false),
        sequence("2-1", 2, 1, 10, 0.0, 0.0, false),
        sequence("2-2", 2, 2, 10, 5.0, 0.0, false),
        sequence("9-1", 9, 1, 40, 0.0, 0.0, false),
    ];
    let views = views_of(&seqs);
    let train = [0, 1, 2, 5];
    let cfg = TupleConfig::tiny();
    let sampler = TupleSampler::new(&views, &train, cfg);
    assert_eq!(sampler.len(), 220);
    let pose = |f: FrameRef| &seqs[f.sequence].poses[f.scan];
    let mut rng = scan_rng(5, 0);
    let mut drawn = Vec::new();
    for i in 0..sampler.len() {
        let Some(t) = sampler.sample(i, &mut rng, None) else {
            continue;
        };
        let q = pose(t.query);
        assert_eq!(t.positives.len(), 2);
        assert_eq!(t.negatives.len(), 4);
        for &p in &t.positives {
            assert_ne!(p, t.query);
            assert!(pose(p).planar_distance(q) <= 5.0);
            assert!(tdfa_data::heading_difference(pose(p).yaw(), q.yaw()) < 60f64.to_radians());
            // Another traversal of the same place exists for every scenario-1
            // frame (1-1 and 1-2 overlap), so positives come from it.
            if t.query.sequence <= 1 {
                assert_ne!(p.sequence, t.query.sequence);
            }
        }
        for &n in &t.negatives {
            let same_town = seqs[n.sequence].info.scenario == seqs[t.query.sequence].info.scenario;
            assert!(!same_town || pose(n).planar_distance(q) > 10.0);
        }
        drawn.push(t);
    }
    // 1-3 drives the other way and has no same-direction partner: its frames
    // still get positives from their own traversal (nearby frames).
    assert!(drawn.iter().any(|t| t.query.sequence == 2));
    assert!(
        drawn.len() >= 215,
        "{} of 220 frames gave a tuple",
        drawn.len()
    );
    // Same seed, same tuples.
    let mut rng = scan_rng(5, 0);
    let again: Vec<_> = (0..sampler.len())
        .filter_map(|i| sampler.sample(i, &mut rng, None))
        .collect();
    assert_eq!(again, drawn);
    // A miner picks the hardest of its pool.
    let mined = sampler
        .sample(0, &mut scan_rng(1, 1), Some(&ByIndex))
        .unwrap();
    let hardness: Vec<f64> = mined
        .negatives
        .iter()
        .map(|&n| ByIndex.hardness(mined.query, n))
        .collect();
    assert!(hardness.windows(2).all(|w| w[0] >= w[1]), "{hardness:?}");
}

#[test]
fn pairs_for_in_batch_negatives_are_positives_and_every_other_pair_is_a_negative() {
    let seqs = [
        sequence("1-1", 1, 1, 200, 0.0, 0.0, false),
        sequence("1-2", 1, 2, 200, 0.5, 0.0, false),
        sequence("9-1", 9, 1, 100, 0.0, 0.0, false),
        sequence("9-2", 9, 2, 100, 0.3, 0.0, false),
    ];
    let views = views_of(&seqs);
    let sampler = TupleSampler::new(&views, &[0, 1, 2, 3], TupleConfig::tiny());
    let pose = |f: FrameRef| &seqs[f.sequence].poses[f.scan];
    let scenario = |f: FrameRef| seqs[f.sequence].info.scenario;
    let negative = |a: FrameRef, b: FrameRef| {
        scenario(a) != scenario(b) || pose(a).planar_distance(pose(b)) > 10.0
    };
    let mut rng = scan_rng(3, 0);
    for _ in 0..50 {
        let pairs = sampler
            .sample_pairs(6, &mut rng)
            .expect("room for 6 places");
        assert_eq!(pairs.len(), 6);
        for (k, &[q, p]) in pairs.iter().enumerate() {
            assert_eq!(scenario(q), scenario(p));
            assert!(pose(p).planar_distance(pose(q)) <= 5.0);
            // Another traversal of the place exists, so the positive is from it.
            assert_ne!(p.sequence, q.sequence);
            for &[a, b] in &pairs[k + 1..] {
                for (x, y) in [(q, a), (q, b), (p, a), (p, b)] {
                    assert!(negative(x, y), "{x:?} {y:?}");
                }
            }
        }
    }
    // Asking for many more finds no batch.
    assert!(sampler.sample_pairs(100, &mut rng).is_none());
    // Same seed, same batch.
    let a = sampler.sample_pairs(4, &mut scan_rng(9, 0));
    assert_eq!(a, sampler.sample_pairs(4, &mut scan_rng(9, 0)));
    // Without a miner the mined sampler is the plain one, draw for draw.
    assert_eq!(a, sampler.sample_pairs_mined(4, &mut scan_rng(9, 0), None));

    // A miner that calls nearer scans of 1-1 harder: a mined batch's
    // queries come from the miner's rows, still fit together, and each
    // after the first is the hardest of its pool, so the batch lies closer
    // together along 1-1 than random batches do.
    let rows: Vec<usize> = (0..200).collect();
    let spread = |pairs: &[[FrameRef; 2]]| {
        let scans: Vec<usize> = pairs.iter().map(|p| p[0].scan).collect();
        scans.iter().max().unwrap() - scans.iter().min().unwrap()
    };
    let (mut mined_spread, mut random_spread) = (0, 0);
    for seed in 0..20 {
        let mined = sampler
            .sample_pairs_mined(3, &mut scan_rng(seed, 1), Some((&Nearer, &rows)))
            .expect("room for 3 places");
        for (k, &[q, p]) in mined.iter().enumerate() {
            assert_eq!(q.sequence, 0, "a query from the rows");
            assert!(pose(p).planar_distance(pose(q)) <= 5.0);
            for &[a, b] in &mined[k + 1..] {
                for (x, y) in [(q, a), (q, b), (p, a), (p, b)] {
                    assert!(negative(x, y), "{x:?} {y:?}");
                }
            }
        }
        mined_spread += spread(&mined);
        let random = sampler
            .sample_pairs_mined(3, &mut scan_rng(seed, 1), Some((&Unmined, &rows)))
            .unwrap();
        random_spread += spread(&random);
    }
    assert!(
        mined_spread * 2 < random_spread,
        "mined {mined_spread}, random {random_spread}"
    );
    // No rows, no batch.
    assert!(
        sampler
            .sample_pairs_mined(2, &mut scan_rng(1, 1), Some((&Nearer, &[])))
            .is_none()
    );
}

/// Scans of one sequence nearer each other are harder negatives.
struct Nearer;

impl NegativeMiner for Nearer {
    fn hardness(&self, query: FrameRef, candidate: FrameRef) -> f64 {
        -(query.scan as f64 - candidate.scan as f64).abs()
    }
}

/// Every candidate alike: the pool's first that fits is taken.
struct Unmined;

impl NegativeMiner for Unmined {
    fn hardness(&self, _query: FrameRef, _candidate: FrameRef) -> f64 {
        0.0
    }
}
