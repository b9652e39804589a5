//! The RCS-histogram re-ranking.

use tdfa_peers::Error;
use tdfa_peers::rcs::{RcsHistogram, RcsRerankConfig, rerank};

use crate::{scan_of, scene};

#[test]
fn the_divergence_is_zero_for_one_scan_and_reorders_candidates() {
    let cfg = RcsRerankConfig::default();
    assert_eq!(cfg.bins(), 60);
    let place = scene(300, 1);
    let other = scene(300, 2);
    let q = RcsHistogram::of(&scan_of(&place, 0.0, 1.0, 0.0, 1), &cfg);
    assert_eq!(q.points, 300);
    assert!((q.shares.iter().sum::<f64>() - 1.0).abs() < 1e-12);
    assert!(q.kl(&q).unwrap().abs() < 1e-12);
    // The same place with a few points missing diverges less than another.
    let same = RcsHistogram::of(&scan_of(&place, 0.0, 0.9, 0.0, 2), &cfg);
    let far = RcsHistogram::of(&scan_of(&other, 0.0, 1.0, 0.0, 3), &cfg);
    let (near_kl, far_kl) = (q.kl(&same).unwrap(), q.kl(&far).unwrap());
    assert!(0.0 < near_kl && near_kl < far_kl, "{near_kl} {far_kl}");
    let hists = [far.clone(), same.clone()];
    // Candidate 0 (the other place) is nearer in descriptor distance.
    let candidates = [(0, 0.50), (1, 0.52)];
    let keep = RcsRerankConfig {
        alpha: 0.0,
        ..cfg.clone()
    };
    let order = rerank(&q, &candidates, |i| hists.get(i), &keep).unwrap();
    assert_eq!(order, vec![(0, 0.50), (1, 0.52)]);
    let by_rcs = RcsRerankConfig {
        alpha: 1.0,
        ..cfg.clone()
    };
    let order = rerank(&q, &candidates, |i| hists.get(i), &by_rcs).unwrap();
    assert_eq!(order.iter().map(|c| c.0).collect::<Vec<_>>(), vec![1, 0]);
    // A candidate without a histogram, a bad alpha, other bins: errors.
    let err = rerank(&q, &[(5, 0.1)], |i| hists.get(i), &cfg).unwrap_err();
    assert!(err.to_string().contains("candidate 5"), "{err}");
    let bad = RcsRerankConfig {
        alpha: 1.5,
        ..cfg.clone()
    };
    assert!(matches!(
        rerank(&q, &candidates, |i| hists.get(i), &bad),
        Err(Error::InvalidConfig { key: "alpha", .. })
    ));
    let coarse = RcsRerankConfig {
        bin_dbsm: 5.0,
        ..cfg
    };
    let c = RcsHistogram::of(&scan_of(&place, 0.0, 1.0, 0.0, 1), &coarse);
    assert!(matches!(q.kl(&c), Err(Error::Mismatch(_))));
}
