//! One verification at the demo's point counts: a three-scan window of
//! static points (the simulator's `demo` streets, about 200 points a scan)
//! against the window of the nearest database scan of another traversal.

use criterion::{Criterion, criterion_group, criterion_main};
use std::hint::black_box;
use tdfa_radar::{EgoVelocityEstimator, RadarScan, remove_dynamic_points, scan_rng};
use tdfa_sim::SimConfig;
use tdfa_verify::{Points, VerifyConfig, verify};

fn window(seq: &tdfa_sim::SimSequence, k: usize) -> Points {
    let est = EgoVelocityEstimator::new(Default::default()).expect("estimator");
    let mut scans: Vec<RadarScan> = Vec::new();
    let mut v = Vec::new();
    for j in k - 2..=k {
        let dpr = remove_dynamic_points(&seq.scans[j], &est, &mut scan_rng(9, j)).expect("dpr");
        scans.push(dpr.static_scan);
        v.push(dpr.ego_velocity.velocity);
    }
    let refs: Vec<&RadarScan> = scans.iter().collect();
    Points::from_window(&refs, &v).expect("window")
}

fn bench(c: &mut Criterion) {
    let mut cfg = SimConfig::demo();
    cfg.scenarios.truncate(1);
    cfg.train.clear();
    let seqs = tdfa_sim::simulate(&cfg).expect("simulate");
    let (db, q) = (&seqs[0], &seqs[1]);
    let k = q.scans.len() / 2;
    let p = q.poses[k];
    let near = (2..db.scans.len())
        .min_by(|&a, &b| {
            let d = |j: usize| (db.poses[j].x - p.x).hypot(db.poses[j].y - p.y);
            d(a).total_cmp(&d(b))
        })
        .expect("a database scan");
    let (qw, cw) = (window(q, k), window(db, near));
    let v = verify(&qw, &cw, &VerifyConfig::default()).expect("verify");
    eprintln!(
        "query {} points, candidate {} points: accepted {}, inliers {:.2}, rmse {:.3} m, {} ICP iterations",
        qw.len(),
        cw.len(),
        v.accepted,
        v.inlier_ratio,
        v.rmse_m,
        v.iterations
    );
    c.bench_function("verify/one_candidate", |b| {
        b.iter(|| verify(black_box(&qw), black_box(&cw), &VerifyConfig::default()))
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
