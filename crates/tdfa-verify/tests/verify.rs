//! Verification on simulated streets: a known lane offset and yaw
//! recovered, revisits registered to their ground-truth relative pose,
//! wrong places and degenerate inputs rejected, bad inputs typed errors.

#![allow(clippy::unwrap_used)]

use proptest::prelude::*;
use tdfa_radar::{EgoVelocityEstimator, RadarScan, remove_dynamic_points, scan_rng};
use tdfa_sim::{SimConfig, SimPose, SimSequence};
use tdfa_verify::{Error, Points, Rejection, Se2, VerifyConfig, verify};

/// Two towns of the demo's streets, two forward traversals each; another
/// seed than the one the acceptance defaults were chosen on.
fn world() -> Vec<SimSequence> {
    let mut cfg = SimConfig::demo();
    cfg.seed = 77;
    cfg.scenarios.truncate(2);
    for s in &mut cfg.scenarios {
        s.traversals.truncate(2);
    }
    cfg.train.clear();
    tdfa_sim::simulate(&cfg).unwrap()
}

/// The static points (DPR) of the window of three scans ending at `k`, in
/// scan k's frame, by the estimated ego-velocities.
fn window(seq: &SimSequence, k: usize) -> Points {
    let est = EgoVelocityEstimator::new(Default::default()).unwrap();
    let (mut scans, mut v): (Vec<RadarScan>, Vec<[f64; 3]>) = (Vec::new(), Vec::new());
    for j in k - 2..=k {
        let dpr = remove_dynamic_points(&seq.scans[j], &est, &mut scan_rng(9, j)).unwrap();
        scans.push(dpr.static_scan);
        v.push(dpr.ego_velocity.velocity);
    }
    let refs: Vec<&RadarScan> = scans.iter().collect();
    Points::from_window(&refs, &v).unwrap()
}

fn pose(p: &SimPose) -> Se2 {
    Se2 {
        x: p.x,
        y: p.y,
        yaw: p.yaw,
    }
}

fn yaw_diff(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(std::f64::consts::TAU);
    d.min(std::f64::consts::TAU - d)
}

#[test]
fn a_known_lane_offset_and_yaw_are_recovered() {
    let seqs = world();
    let candidate = window(&seqs[0], 60);
    // The same place seen from 3.5 m to the left and 1.5 m on, turned
    // 7 deg: every third point dropped, 3 cm of noise on the rest.
    let truth = Se2 {
        x: 1.5,
        y: 3.5,
        yaw: 7f64.to_radians(),
    };
    let back = truth.inverse();
    let query: Vec<[f64; 2]> = candidate
        .xy()
        .iter()
        .enumerate()
        .filter(|(i, _)| i % 3 != 0)
        .map(|(i, p)| {
            let [x, y] = back.apply(*p);
            let e = 0.03 * ((i as f64 * 12.9898).sin() * 43_758.545).fract();
            [x + e, y - e]
        })
        .collect();
    let v = verify(&Points::new(query), &candidate, &VerifyConfig::default()).unwrap();
    assert!(v.accepted, "{v:?}");
    let p = v.relative_pose;
    assert!(
        (p.x - truth.x).abs() < 0.05 && (p.y - truth.y).abs() < 0.05,
        "{p:?}"
    );
    assert!(yaw_diff(p.yaw, truth.yaw) < 0.2f64.to_radians(), "{p:?}");
    assert!(v.inlier_ratio > 0.9 && v.rmse_m < 0.05, "{v:?}");
    // The information is symmetric and positive on the diagonal.
    for a in 0..3 {
        assert!(v.information[a][a] > 0.0);
        for b in 0..3 {
            assert!((v.information[a][b] - v.information[b][a]).abs() < 1e-6);
        }
    }
}

#[test]
fn revisits_register_to_their_true_relative_pose_and_wrong_places_are_rejected() {
    let seqs = world();
    let (db, q, other) = (&seqs[0], &seqs[1], &seqs[2]);
    let cfg = VerifyConfig::default();
    let (mut dt, mut dyaw, mut accepted, mut tried) = (Vec::new(), Vec::new(), 0, 0);
    let mut wrong_rejected = 0;
    let mut wrong_tried = 0;
    for k in (10..q.scans.len()).step_by(12) {
        let qp = q.poses[k];
        // The database scan nearest the query's place.
        let (c, d) = (2..db.scans.len())
            .map(|j| (j, (db.poses[j].x - qp.x).hypot(db.poses[j].y - qp.y)))
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .unwrap();
        if d > 5.0 || yaw_diff(db.poses[c].yaw, qp.yaw) > 0.5 {
            continue;
        }
        tried += 1;
        let v = verify(&window(q, k), &window(db, c), &cfg).unwrap();
        let truth = pose(&db.poses[c]).inverse().compose(&pose(&qp));
        if v.accepted {
            accepted += 1;
            let p = v.relative_pose;
            dt.push((p.x - truth.x).hypot(p.y - truth.y));
            dyaw.push(yaw_diff(p.yaw, truth.yaw).to_degrees());
        }
        // The same moment of the other town's first traversal: another place.
        let far = k.min(other.scans.len() - 1).max(2);
        {
            wrong_tried += 1;
            let v = verify(&window(q, k), &window(other, far), &cfg).unwrap();
            wrong_rejected += usize::from(!v.accepted);
        }
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    eprintln!(
        "revisits: {accepted} of {tried} accepted, median error {:.3} m {:.3} deg; wrong places: {wrong_rejected} of {wrong_tried} rejected",
        median(&mut dt.clone()),
        median(&mut dyaw.clone())
    );
    assert!(tried >= 10, "{tried}");
    // Measured at the defaults: 15 of 32 accepted (all within 5 m and
    // 0.5 rad of heading), median error 0.120 m and 0.49 deg; 32 of 32
    // wrong places rejected. The floor below keeps that shape.
    assert!(accepted * 3 >= tried, "{accepted} of {tried}");
    assert!(
        median(&mut dt) <= 0.3 && median(&mut dyaw) <= 1.0,
        "{dt:?} {dyaw:?}"
    );
    assert!(
        wrong_rejected * 10 >= wrong_tried * 9,
        "{wrong_rejected} of {wrong_tried}"
    );
}

#[test]
fn empty_one_point_and_degenerate_inputs_are_errors_or_rejections() {
    let cfg = VerifyConfig::default();
    let some = Points::new((0..50).map(|i| [i as f64, (i * i % 7) as f64]).collect());
    let e = verify(&Points::default(), &some, &cfg).unwrap_err();
    assert_eq!(
        e,
        Error::TooFewPoints {
            which: "query",
            points: 0,
            needed: 10
        }
    );
    let one = Points::new(vec![[1.0, 2.0]]);
    assert!(matches!(
        verify(&some, &one, &cfg),
        Err(Error::TooFewPoints {
            which: "candidate",
            ..
        })
    ));
    // NaN points are dropped before counting.
    let nan = Points::new(vec![[f64::NAN, 0.0]; 40]);
    assert!(nan.is_empty());
    // A single straight wall fixes the offset across it only.
    let wall: Vec<[f64; 2]> = (0..80).map(|i| [5.0 + 0.4 * i as f64, 4.0]).collect();
    let shifted: Vec<[f64; 2]> = wall.iter().map(|p| [p[0] - 2.0, p[1]]).collect();
    let v = verify(&Points::new(shifted), &Points::new(wall), &cfg).unwrap();
    assert_eq!(v.rejection, Some(Rejection::Degenerate), "{v:?}");
    assert!(!v.accepted && v.constraint_ratio < 0.05);
    // Bad settings are typed errors naming the key.
    let bad = VerifyConfig { cell_m: 0.0, ..cfg };
    assert!(matches!(
        verify(&some, &some, &bad),
        Err(Error::InvalidConfig { key: "cell_m", .. })
    ));
    // A window whose arrays disagree.
    let s = RadarScan::empty(0.0);
    assert!(matches!(
        Points::from_window(&[&s, &s], &[[0.0; 3]]),
        Err(Error::Window { .. })
    ));
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]
    #[test]
    fn any_points_give_a_verification_or_an_error_never_a_panic(
        q in prop::collection::vec((-1e3f64..1e3, -1e3f64..1e3), 0..60),
        c in prop::collection::vec((-1e3f64..1e3, -1e3f64..1e3), 0..60),
    ) {
        let q = Points::new(q.into_iter().map(|(x, y)| [x, y]).collect());
        let c = Points::new(c.into_iter().map(|(x, y)| [x, y]).collect());
        if let Ok(v) = verify(&q, &c, &VerifyConfig::default()) {
            prop_assert!(v.relative_pose.x.is_finite() && v.relative_pose.yaw.is_finite());
            prop_assert!((0.0..=1.0).contains(&v.inlier_ratio));
        }
    }
}
