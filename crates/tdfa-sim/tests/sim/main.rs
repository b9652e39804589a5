//! Integration tests of tdfa-sim: determinism, and that the simulated radar
//! looks like radar.

use tdfa_radar::random::gaussian;
use tdfa_radar::{
    EgoVelocityConfig, EgoVelocityEstimator, EgoVelocityFilter, TrackConfig, scan_rng,
    smooth_ego_velocities,
};
use tdfa_sim::{Label, SimConfig, SimSequence, simulate};

fn stats(seqs: &[SimSequence]) -> (Vec<usize>, [usize; 4]) {
    let mut counts = Vec::new();
    let mut labels = [0usize; 4];
    for s in seqs {
        for (scan, l) in s.scans.iter().zip(&s.labels) {
            counts.push(scan.len());
            for &b in l {
                labels[b as usize] += 1;
            }
        }
    }
    (counts, labels)
}

#[test]
fn same_config_gives_the_same_sequences_on_1_and_2_threads() {
    let cfg = SimConfig::tiny();
    let a = simulate(&cfg).unwrap();
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let b = one.install(|| simulate(&cfg).unwrap());
    assert_eq!(a, b);
    let mut other = cfg.clone();
    other.seed += 1;
    assert_ne!(simulate(&other).unwrap()[0].scans, a[0].scans);
}

#[test]
fn traversals_revisit_places_with_the_scene_changed() {
    let seqs = simulate(&SimConfig::tiny()).unwrap();
    assert_eq!(seqs.len(), 2);
    let (a, b) = (&seqs[0], &seqs[1]);
    // Every pose of the second traversal is within a few metres of the first's route.
    for p in &b.poses {
        let d = a
            .poses
            .iter()
            .map(|q| ((p.x - q.x).powi(2) + (p.y - q.y).powi(2)).sqrt())
            .fold(f64::INFINITY, f64::min);
        assert!(d < 3.0, "{d}");
    }
    assert!(
        b.poses[0].timestamp_secs > a.poses.last().unwrap().timestamp_secs,
        "later in time"
    );
}

#[test]
fn simulated_radar_looks_like_radar_on_the_demo_preset() {
    let cfg = SimConfig::demo();
    let started = std::time::Instant::now();
    let seqs = simulate(&cfg).unwrap();
    let secs = started.elapsed().as_secs_f64();
    let (mut counts, labels) = stats(&seqs);
    counts.sort_unstable();
    let total: usize = labels.iter().sum();
    let frac = |l: Label| labels[l as usize] as f64 / total as f64;
    eprintln!(
        "demo: {} sequences, {} scans in {secs:.1} s; points a scan p5 {} median {} p95 {}; static {:.3} dynamic {:.3} ghost {:.3} clutter {:.3}",
        seqs.len(),
        counts.len(),
        counts[counts.len() / 20],
        counts[counts.len() / 2],
        counts[counts.len() * 19 / 20],
        frac(Label::Static),
        frac(Label::Dynamic),
        frac(Label::Ghost),
        frac(Label::Clutter)
    );
    assert_eq!(seqs.len(), 14);
    assert!(counts.len() > 2000, "{} scans", counts.len());
    // Typical scans hold 200-1000 points; the few at the town's edge that
    // look out into open country hold fewer.
    let median = counts[counts.len() / 2];
    assert!(
        (200..=1000).contains(&median),
        "median {median} points a scan"
    );
    assert!(
        counts[counts.len() / 20] >= 40,
        "p5 {} points a scan",
        counts[counts.len() / 20]
    );
    assert!(*counts.last().unwrap() <= 1000, "at most max_points");
    assert!(
        (0.02..0.3).contains(&frac(Label::Dynamic)),
        "dynamic fraction"
    );
    assert!(frac(Label::Ghost) > 0.0 && frac(Label::Ghost) < 0.05);

    // tdfa-radar recovers the ground-truth ego-velocity within 0.1 m/s on
    // at least 95 % of the scans in the horizontal components. The vertical
    // one rests on the few degrees of elevation that street scenes span, and
    // at 10 m/s the angle noise (1 deg azimuth, 2 deg elevation at 10 dB
    // SNR, up to 3x more on weak points) feeds it an errors-in-variables
    // error: in 3D the share is lower (76 % measured), asserted at 70 % so
    // that a regression shows. Told the sensor's angle noise
    // (`SensorConfig::angle_noise`), the estimator weighs and corrects for
    // it: 90 % measured in 3D, asserted at 85 %, with the vz bias (median
    // +0.035 m/s plain) under 0.02.
    // Beside the observed share, the share that each estimate's own
    // covariance predicts (64 seeded Gaussian draws a scan): an estimator
    // whose errors match its covariance can do no better than the scans'
    // information allows.
    let share = |config: EgoVelocityConfig| {
        let est = EgoVelocityEstimator::new(config).unwrap();
        let mut per_scan = Share::default();
        let (mut filtered, mut smoothed) = (Share::default(), Share::default());
        let mut dz = Vec::new();
        let mut predicted = 0.0;
        let mut rng = scan_rng(5, 5);
        for s in &seqs {
            let results = est.estimate_batch(&s.scans, 1);
            let mut filter = EgoVelocityFilter::new(TrackConfig::default()).unwrap();
            let track = smooth_ego_velocities(
                &TrackConfig::default(),
                s.scans
                    .iter()
                    .zip(&results)
                    .map(|(scan, r)| (scan.timestamp_secs(), r.as_ref().ok())),
            )
            .unwrap();
            for (k, (r, truth)) in results.iter().zip(&s.ego_velocity).enumerate() {
                let e = r.as_ref().ok();
                per_scan.add(e.map(|e| e.velocity), truth);
                let f = filter.update(s.scans[k].timestamp_secs(), e).unwrap();
                filtered.add(f.map(|f| f.velocity), truth);
                smoothed.add(track.steps[k].map(|f| f.velocity), truth);
                if let Some(e) = e {
                    dz.push(e.velocity[2] - truth[2]);
                    predicted += predicted_share(&e.covariance, 0.1, &mut rng);
                }
            }
            // Every scan tracked; few estimates outside the gate (the plain

            // tracks: 3 restarts and 28 rejections over the 12 sequences).
            let c = track.counts;
            assert_eq!(c.untracked, 0, "{}: {c:?}", s.name);
            assert!(c.rejected + c.started <= 10, "{}: {c:?}", s.name);
        }
        dz.sort_by(f64::total_cmp);
        let predicted = 100.0 * predicted / (per_scan.n - per_scan.failed) as f64;
        (per_scan, dz[dz.len() / 2], predicted, filtered, smoothed)
    };
    let (plain, plain_dz, plain_pred, plain_f, plain_s) = share(EgoVelocityConfig::default());
    let (corr, corr_dz, corr_pred, corr_f, corr_s) = share(EgoVelocityConfig {
        angle_noise: Some(cfg.sensor.angle_noise()),
        ..Default::default()
    });
    let n = plain.n;
    let (failed, corr_failed) = (plain.failed, corr.failed);
    let [plain_h, plain_3d] = plain.pct();
    let [corr_h, corr_3d] = corr.pct();
    eprintln!(
        "ego-velocity within 0.1 m/s on {n} demo scans: plain {plain_h:.1} % horizontally, {plain_3d:.1} % in 3D (its covariances predict {plain_pred:.1} %), median vz error {plain_dz:+.3}, {failed} failed; with the angle noise {corr_h:.1} %, {corr_3d:.1} % ({corr_pred:.1} %), {corr_dz:+.3}, {corr_failed} failed"
    );
    let [[pf_h, pf_3d], [ps_h, ps_3d]] = [plain_f.pct(), plain_s.pct()];
    let [[cf_h, cf_3d], [cs_h, cs_3d]] = [corr_f.pct(), corr_s.pct()];
    eprintln!(
        "over each sequence (TrackConfig::default()): plain filtered {pf_h:.1} % / {pf_3d:.1} % in 3D, smoothed {ps_h:.1} / {ps_3d:.1}; corrected filtered {cf_h:.1} / {cf_3d:.1}, smoothed {cs_h:.1} / {cs_3d:.1}"
    );
    // Over the sequence, the filter adds what one scan lacks: consecutive
    // scans 0.1 s apart see almost the same velocity, and a road vehicle's
    // vertical velocity changes slowly (0.3 m/s^2 in the default model).
    // Measured: corrected 99.5 % filtered and 99.96 % smoothed in 3D; plain
    // 91.6 and 95.5 (its vz bias stays).
    assert!(cf_h >= 99.0 && cs_h >= 99.0);
    assert!(cf_3d >= 97.0, "filtered 3D {cf_3d}");
    assert!(cs_3d >= 98.0, "smoothed 3D {cs_3d}");
    assert!(ps_3d > plain_3d + 10.0, "plain smoothed {ps_3d}");
    // Measured: the plain covariances predict 94.3 % against 76.1 % seen;
    // the corrected ones 92.0 % against 90.1 %.
    assert!(
        (corr_pred - corr_3d).abs() < 5.0,
        "corrected: {corr_3d} seen, {corr_pred} predicted"
    );
    assert!(plain_h >= 95.0);
    assert!(plain_3d >= 70.0);
    assert!(corr_h >= 95.0);
    assert!(corr_3d >= 85.0);
    assert!(corr_dz.abs() < 0.02, "median vz error {corr_dz}");
}

/// How many scans' velocities are within 0.1 m/s of the truth.
#[derive(Debug, Default)]
struct Share {
    n: usize,
    failed: usize,
    good_h: usize,
    good_3d: usize,
}

impl Share {
    fn add(&mut self, v: Option<[f64; 3]>, truth: &[f64; 3]) {
        self.n += 1;
        let Some(v) = v else {
            self.failed += 1;
            return;
        };
        let d: Vec<f64> = (0..3).map(|k| v[k] - truth[k]).collect();
        let h = d[0].hypot(d[1]);
        self.good_h += usize::from(h < 0.1);
        self.good_3d += usize::from(h.hypot(d[2]) < 0.1);
    }

    /// Horizontally and in 3D, per cent of all scans.
    fn pct(&self) -> [f64; 2] {
        [self.good_h, self.good_3d].map(|k| 100.0 * k as f64 / self.n as f64)
    }
}

/// The probability that a zero-mean Gaussian error of covariance `c` is
/// shorter than `r`, by 64 draws through its Cholesky factor.
fn predicted_share(c: &[[f64; 3]; 3], r: f64, rng: &mut tdfa_radar::ChaCha8Rng) -> f64 {
    let mut l = [[0.0f64; 3]; 3];
    for j in 0..3 {
        let d = c[j][j] - (0..j).map(|k| l[j][k] * l[j][k]).sum::<f64>();
        l[j][j] = d.max(0.0).sqrt();
        for i in j + 1..3 {
            let s = c[i][j] - (0..j).map(|k| l[i][k] * l[j][k]).sum::<f64>();
            l[i][j] = if l[j][j] > 0.0 { s / l[j][j] } else { 0.0 };
        }
    }
    let draws = 64;
    let inside = (0..draws)
        .filter(|_| {
            let z = [gaussian(rng), gaussian(rng), gaussian(rng)];
            let x: Vec<f64> = (0..3)
                .map(|i| (0..=i).map(|k| l[i][k] * z[k]).sum::<f64>())
                .collect();
            x.iter().map(|v| v * v).sum::<f64>() < r * r
        })
        .count();
    inside as f64 / draws as f64
}

#[test]
fn the_train_world_is_many_training_only_towns_none_of_them_a_demo_or_paper_town() {
    let cfg = SimConfig::train_world(5);
    cfg.validate().expect("valid");
    assert_eq!(cfg.scenarios.len(), 5);
    assert!(cfg.scenarios.iter().all(|s| {
        s.train_only
            && s.traversals.len() == 3
            && s.traversals
                .iter()
                .all(|t| t.direction == tdfa_sim::Direction::Forward)
    }));
    assert_eq!(cfg.train.len(), 15);
    assert_eq!(cfg.train[0], "1-1");
    assert_eq!(cfg.train[14], "5-3");
    // The preset by name has the default count, and its towns are not
    // the demo's or the paper's.
    let named = SimConfig::preset("train").expect("train");
    assert_eq!(named.scenarios.len(), tdfa_sim::TRAIN_WORLD_TOWNS as usize);
    let town = |c: &SimConfig| tdfa_sim::generate_world(c, 1).nodes;
    assert_ne!(town(&cfg), town(&SimConfig::demo()));
    assert_ne!(town(&cfg), town(&SimConfig::paper()));
    // Its streets and sensor are the demo's.
    assert_eq!(cfg.world, SimConfig::demo().world);
    assert_eq!(cfg.sensor, SimConfig::demo().sensor);
}

#[test]
fn the_validation_world_is_unseen_towns_whose_revisits_are_all_validation() {
    let cfg = SimConfig::validation_world(3);
    cfg.validate().expect("valid");
    assert_eq!(cfg.scenarios.len(), 3);
    assert!(cfg.scenarios.iter().all(|s| {
        !s.train_only
            && s.traversals.len() == 2
            && s.traversals
                .iter()
                .all(|t| t.direction == tdfa_sim::Direction::Forward)
    }));
    assert!(cfg.train.is_empty() && cfg.reverse().is_empty());
    assert_eq!(cfg.validation, ["1-2", "2-2", "3-2"]);
    let named = SimConfig::preset("validation").expect("validation");
    assert_eq!(
        named.scenarios.len(),
        tdfa_sim::VALIDATION_WORLD_TOWNS as usize
    );
    // Its towns are no other preset's, the train world's included.
    let town = |c: &SimConfig| tdfa_sim::generate_world(c, 1).nodes;
    for other in [
        SimConfig::demo(),
        SimConfig::paper(),
        SimConfig::train_world(1),
    ] {
        assert_ne!(town(&cfg), town(&other), "{}", other.name);
    }
    assert_eq!(cfg.world, SimConfig::demo().world);
    assert_eq!(cfg.sensor, SimConfig::demo().sensor);
}

#[test]
fn the_paper_worlds_3_3_is_a_forward_revisit_with_at_least_twice_3_2s_change() {
    let cfg = SimConfig::paper();
    cfg.validate().expect("valid");
    let town = &cfg.scenarios[2];
    assert_eq!(town.scenario, 3);
    let spec = |t: u32| town.traversals.iter().find(|s| s.traversal == t).unwrap();
    let (db, second, third) = (spec(1), spec(2), spec(3));
    assert!(
        [db, second, third]
            .iter()
            .all(|t| t.direction == tdfa_sim::Direction::Forward)
    );
    let world = tdfa_sim::generate_world(&cfg, 3);
    let scene = |t: &tdfa_sim::TraversalSpec| (t.epoch, t.change);
    let c2 = world.appearance_change(scene(db), scene(second));
    let c3 = world.appearance_change(scene(db), scene(third));
    assert!(c2 > 0.02, "3-2 changes the scene: {c2}");
    assert!(
        c3 >= 2.0 * c2,
        "3-3's change {c3} is under twice 3-2's {c2}"
    );
    // The same epoch and factor is the same scene; epoch 0 ignores the factor.
    assert_eq!(world.appearance_change(scene(second), scene(second)), 0.0);
    assert_eq!(world.appearance_change((0, 1.0), (0, 3.0)), 0.0);
    // Nothing reversed, and a validation town that is never a test set.
    assert!(cfg.reverse().is_empty());
    assert_eq!(cfg.validation, ["4-2"]);
    assert_eq!(cfg.train, ["1-1"]);
}

#[test]
fn the_demo_lists_its_reversed_traversals_and_validates_on_a_town_of_its_own() {
    let cfg = SimConfig::demo();
    cfg.validate().expect("valid");
    assert_eq!(cfg.reverse(), ["1-3", "2-3", "3-3", "4-3"]);
    assert_eq!(cfg.validation, ["5-2"]);
    let validation_town = cfg.scenarios.iter().find(|s| s.scenario == 5).unwrap();
    assert!(!validation_town.train_only);
    assert!(cfg.train.iter().all(|t| t.starts_with("4-")));
}

#[test]
fn no_road_user_sits_on_the_egos_bumper() {
    // Road users follow their own paths, not the ego. Before the ego
    // clearance the demo's 1-1 had a road user within 5 m ahead in 84 of its 406
    // scans (61 in a row), blinding the database there.
    let close = |cfg: &SimConfig| -> Vec<(String, usize, usize, usize)> {
        simulate(cfg)
            .unwrap()
            .iter()
            .map(|s| {
                let (mut count, mut run, mut longest) = (0, 0, 0);
                for (scan, labels) in s.scans.iter().zip(&s.labels) {
                    let near = (0..scan.len()).any(|i| {
                        labels[i] == Label::Dynamic as u8
                            && scan.x()[i] < 5.0
                            && scan.y()[i].abs() < 1.5
                    });
                    (count, run) = if near {
                        (count + 1, run + 1)
                    } else {
                        (count, 0)
                    };
                    longest = longest.max(run);
                }
                (s.name.clone(), s.scans.len(), count, longest)
            })
            .collect()
    };
    let demo = SimConfig::preset("demo").unwrap();
    for (name, scans, count, longest) in close(&demo) {
        assert!(
            count * 25 <= scans && longest <= 5,
            "{name}: {count} of {scans} scans with a road user within 5 m ahead, {longest} in a row"
        );
    }
    // The rule is what does it: off, the same world has such stretches.
    let mut off = demo.clone();
    off.traffic.ego_clearance_m = 0.0;
    let worst = close(&off).iter().map(|c| c.3).max().unwrap();
    assert!(worst > 20, "{worst}");
}
