//! The online recogniser on two simulated traversals of one town.

#![allow(clippy::unwrap_used)]

use candle::{DType, Device};
use candle_nn::VarMap;
use tdfa::{ModelConfig, PlaceRecognizer, RecognizerConfig, TdfaNet, seeded_var_builder};

#[test]
fn the_recogniser_streams_windows_and_skips_recent_entries() {
    let sim = tdfa::sim::SimConfig::tiny();
    let seqs = tdfa::sim::simulate(&sim).unwrap();
    // `tiny` on half the range, freshly initialised (seeded).
    let mut cfg = ModelConfig::tiny();
    cfg.bev.x_range_m = [0.0, 34.56];
    cfg.bev.y_range_m = [-19.84, 19.84];
    let vars = VarMap::new();
    let net = TdfaNet::new(cfg, seeded_var_builder(&vars, 3, DType::F32, &Device::Cpu)).unwrap();
    let rc = RecognizerConfig {
        top_k: 3,
        exclude_recent_secs: 5.0,
        ..Default::default()
    };
    let mut rec = PlaceRecognizer::new(net, rc, tdfa::radar::scan_rng(5, 0)).unwrap();
    // The first 60 scans of traversal 1, then 20 of traversal 2.
    let stream: Vec<(usize, usize)> = (0..60)
        .map(|k| (0, k))
        .chain((0..20).map(|k| (1, k)))
        .collect();
    for (n, &(s, k)) in stream.iter().enumerate() {
        let seq = &seqs[s];
        let p = seq.poses[k];
        let out = rec.push(&seq.scans[k], Some([p.x, p.y, 0.0])).unwrap();
        // The first K - 1 scans of the stream make no window.
        if n < 2 {
            assert!(out.is_none(), "scan {n}");
            continue;
        }
        let out = out.unwrap();
        assert_eq!(out.entry, n - 2);
        let now = seq.scans[k].timestamp_secs();
        assert!(out.candidates.len() <= 3);
        for w in out.candidates.windows(2) {
            assert!(w[0].distance_sq <= w[1].distance_sq);
        }
        for c in &out.candidates {
            assert!(c.timestamp_secs <= now - 5.0, "a recent entry came back");
            assert!(c.position.is_some());
            // The distance is the stored descriptors'.
            let a = rec.descriptor(c.entry).unwrap();
            let b = rec.descriptor(out.entry).unwrap();
            let d: f32 = a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum();
            assert!((d - c.distance_sq).abs() < 1e-4, "{d} vs {}", c.distance_sq);
        }
        // Traversal 2 runs on a later clock: all of traversal 1 is old.
        if s == 1 && k >= 2 {
            assert_eq!(
                out.candidates.len(),
                3,
                "traversal 1's entries are all candidates"
            );
        }
    }
    assert_eq!(rec.len(), stream.len() - 2);
}

#[test]
fn bad_recogniser_settings_are_errors() {
    let vars = VarMap::new();
    let net = TdfaNet::new(
        ModelConfig::tiny(),
        seeded_var_builder(&vars, 0, DType::F32, &Device::Cpu),
    )
    .unwrap();
    let bad = RecognizerConfig {
        top_k: 0,
        ..Default::default()
    };
    assert!(PlaceRecognizer::new(net, bad, tdfa::radar::scan_rng(0, 0)).is_err());
}
