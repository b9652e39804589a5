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
    let mut entries = 0;
    for (n, &(s, k)) in stream.iter().enumerate() {
        let seq = &seqs[s];
        let p = seq.poses[k];
        let out = rec.push(&seq.scans[k], Some([p.x, p.y, 0.0])).unwrap();
        // The first K - 1 scans of the stream, and of traversal 2 (its
        // clock starts 1000 s later: a gap), make no window.
        if k < 2 {
            assert!(out.is_none(), "scan {n}");
            continue;
        }
        let out = out.unwrap();
        assert_eq!(out.entry, entries);
        entries += 1;
        assert!(out.front_end_fallbacks <= 3);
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
    assert_eq!(rec.len(), stream.len() - 4);
    assert_eq!(rec.window_resets(), 1);
}

#[test]
fn a_stream_with_bad_times_or_bad_scans_is_told_and_keeps_nothing_of_them() {
    let sim = tdfa::sim::SimConfig::tiny();
    let seqs = tdfa::sim::simulate(&sim).unwrap();
    let vars = VarMap::new();
    let net = TdfaNet::new(
        ModelConfig::tiny(),
        seeded_var_builder(&vars, 3, DType::F32, &Device::Cpu),
    )
    .unwrap();
    let mut rec = PlaceRecognizer::new(
        net,
        RecognizerConfig::default(),
        tdfa::radar::scan_rng(5, 0),
    )
    .unwrap();
    let scans = &seqs[0].scans;
    for scan in &scans[..3] {
        rec.push(scan, None).unwrap();
    }
    assert_eq!(rec.len(), 1);
    let t = scans[2].timestamp_secs();
    // A NaN time, the same time again and a time going back: typed errors,
    // nothing inserted, and the stream goes on where it was.
    for bad in [f64::NAN, t, t - 0.05] {
        let mut s = scans[3].clone();
        s.set_timestamp_secs(bad);
        let e = rec.push(&s, None).unwrap_err();
        assert!(matches!(e, tdfa::Error::Timestamp { .. }), "{bad}: {e}");
        assert!(
            e.to_string()
                .contains("times must be finite and increasing"),
            "{e}"
        );
        assert_eq!(rec.len(), 1);
    }
    let r = rec.push(&scans[3], None).unwrap().unwrap();
    assert_eq!((r.entry, r.front_end_fallbacks), (1, 0));
    // Empty, one-point and all-NaN scans: windows whose front end fell
    // back, and they say so.
    let mut t = scans[3].timestamp_secs();
    let mut one = tdfa::radar::RadarScan::empty(0.0);
    one.push(tdfa::radar::RadarPoint {
        x: 10.0,
        y: 0.0,
        z: 0.0,
        v_r: -5.0,
        rcs: 1.0,
    });
    let s4 = &scans[4];
    let nan = tdfa::radar::RadarScan::new(
        vec![f32::NAN; s4.len()],
        s4.y().to_vec(),
        s4.z().to_vec(),
        s4.v_r().to_vec(),
        s4.rcs().to_vec(),
        0.0,
    )
    .unwrap();
    let bad = [tdfa::radar::RadarScan::empty(0.0), one, nan];
    for (i, scan) in bad.iter().enumerate() {
        t += 0.1;
        let mut s = scan.clone();
        s.set_timestamp_secs(t);
        let r = rec.push(&s, None).unwrap().unwrap();
        assert_eq!(r.front_end_fallbacks, i + 1, "scan {i}");
    }
    // A gap starts the window over.
    let mut s = scans[5].clone();
    s.set_timestamp_secs(t + 10.0);
    assert!(rec.push(&s, None).unwrap().is_none());
    assert_eq!(rec.window_resets(), 1);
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

/// A stream of both traversals of the `tiny` town through a recogniser
/// that verifies (`tiny` on half the range, freshly initialised): each
/// window's recognition with its true pose.
fn verified_stream(consistency: Option<usize>) -> Vec<(tdfa::sim::SimPose, tdfa::Recognition)> {
    let sim = tdfa::sim::SimConfig::tiny();
    let seqs = tdfa::sim::simulate(&sim).unwrap();
    let mut cfg = ModelConfig::tiny();
    cfg.bev.x_range_m = [0.0, 34.56];
    cfg.bev.y_range_m = [-19.84, 19.84];
    let vars = VarMap::new();
    let net = TdfaNet::new(cfg, seeded_var_builder(&vars, 3, DType::F32, &Device::Cpu)).unwrap();
    let rc = RecognizerConfig {
        top_k: 5,
        exclude_recent_secs: 5.0,
        verify: Some(tdfa::verify::VerifyConfig::default()),
        consistency,
        ..Default::default()
    };
    let mut rec = PlaceRecognizer::new(net, rc, tdfa::radar::scan_rng(5, 0)).unwrap();
    let mut out = Vec::new();
    for seq in &seqs {
        for (k, scan) in seq.scans.iter().enumerate() {
            let p = seq.poses[k];
            if let Some(r) = rec.push(scan, Some([p.x, p.y, 0.0])).unwrap() {
                assert_eq!(r.entry, out.len());
                out.push((p, r));
            }
        }
    }
    out
}

fn se2(p: &tdfa::sim::SimPose) -> tdfa::verify::Se2 {
    tdfa::verify::Se2 {
        x: p.x,
        y: p.y,
        yaw: p.yaw,
    }
}

#[test]
fn verified_closures_come_with_their_relative_pose() {
    let stream = verified_stream(None);
    let (mut accepted, mut right, mut errors) = (0, 0, Vec::new());
    for (q, r) in &stream {
        assert_eq!(r.closures.len(), r.candidates.len().min(5));
        // Accepted first, each part by score.
        for w in r.closures.windows(2) {
            assert!(w[0].accepted >= w[1].accepted);
            if w[0].accepted == w[1].accepted {
                assert!(w[0].score >= w[1].score);
            }
        }
        for c in r.closures.iter().filter(|c| c.accepted) {
            accepted += 1;
            let db = &stream[c.entry].0;
            if (db.x - q.x).hypot(db.y - q.y) > 5.0 {
                continue;
            }
            right += 1;
            // The query's pose in the candidate's frame.
            let truth = se2(db).inverse().compose(&se2(q));
            let p = c.relative_pose;
            errors.push((p.x - truth.x).hypot(p.y - truth.y));
        }
    }
    errors.sort_by(f64::total_cmp);
    let quartile = errors
        .get(errors.len() / 4)
        .copied()
        .unwrap_or(f64::INFINITY);
    eprintln!(
        "{} windows, {accepted} closures accepted (threshold 0), {right} of them within 5 m, pose error there: first quartile {quartile:.3} m, median {:?} m",
        stream.len(),
        errors.get(errors.len() / 2)
    );
    // An untrained model's candidates are anywhere, and this one-block
    // town repeats itself (poles every 20 m, facades along every street):
    // at threshold 0 many closures are other places or slid along a
    // street (measured: 293 accepted, 227 within 5 m, median error there
    // 0.62 m), which is what the calibrated threshold is for
    // (docs/results.md, "Loop closures"). A frame or sign error in the
    // wiring would put none of them near the truth; a quarter are within
    // 0.3 m.
    assert!(right >= 20, "{right} of {accepted}");
    assert!(quartile <= 0.3, "{errors:?}");
    // Sequence consistency only takes closures away, and a closure that
    // stands has M - 1 scans before it.
    let held = verified_stream(Some(3));
    let standing: usize = held
        .iter()
        .map(|(_, r)| r.closures.iter().filter(|c| c.accepted).count())
        .sum();
    assert!(standing < accepted, "{standing} >= {accepted}");
    let mut inconsistent = 0;
    for (n, (_, r)) in held.iter().enumerate() {
        if r.closures.iter().any(|c| c.accepted) {
            assert!(n >= 2);
        }
        inconsistent += r
            .closures
            .iter()
            .filter(|c| c.rejection == Some(tdfa::closure::ClosureRejection::Inconsistent))
            .count();
    }
    assert!(inconsistent > 0);
}
