//! Training end to end on a small simulated world: losses, the learning
//! rate schedule, and a resumed run that ends with the weights of an
//! uninterrupted one (by hash).

#![allow(clippy::unwrap_used)]

use std::collections::BTreeMap;

use tdfa::data::{Sequence, TupleConfig};
use tdfa::{Augment, LrScale, ModelConfig, SAMPLING_OFFSETS, TrainConfig, Trainer};

/// Two traversals of the tiny town (the second after appearance change).
fn sequences() -> Vec<Sequence> {
    tdfa::simulate_sequences(&tdfa::sim::SimConfig::tiny()).unwrap()
}

/// `tiny` on half the range (54 x 62 cells), so that a step is quick.
fn small_model() -> ModelConfig {
    let mut cfg = ModelConfig::tiny();
    cfg.bev.x_range_m = [0.0, 34.56];
    cfg.bev.y_range_m = [-19.84, 19.84];
    cfg
}

/// Fitting on `seqs` without validation (no `best`).
fn unvalidated(seqs: &[Sequence]) -> tdfa::FitData<'_> {
    tdfa::FitData {
        sequences: seqs,
        train_only_scenarios: &[],
        validation: &[],
        validate: false,
        query_stride: 10,
    }
}

fn train_cfg() -> TrainConfig {
    TrainConfig {
        steps_per_epoch: 3,
        seed: 11,
        tuple: TupleConfig::tiny(),
        ..Default::default()
    }
}

#[test]
fn a_resumed_run_ends_with_the_weights_of_an_uninterrupted_one() {
    let seqs = sequences();
    let train = [0, 1];
    let dir = tempfile::tempdir().unwrap();

    let mut whole = Trainer::new(small_model(), train_cfg(), &seqs, &train).unwrap();
    let before = whole.weights_hash().unwrap();
    let logs: Vec<_> = (0..6).map(|_| whole.step().unwrap()).collect();
    assert!(
        logs.iter().all(|l| l.loss.is_finite() && l.loss >= 0.0),
        "{logs:?}"
    );
    assert!(logs.iter().any(|l| l.loss > 0.0), "{logs:?}");
    // Exponential decay per epoch of 3 steps.
    assert_eq!(logs[2].lr, 8e-4);
    assert!((logs[3].lr - 8e-4 * 0.9).abs() < 1e-15);
    assert_eq!(logs[5].epoch, 1);
    let after = whole.weights_hash().unwrap();
    assert_ne!(before, after, "training moved the weights");

    let mut first = Trainer::new(small_model(), train_cfg(), &seqs, &train).unwrap();
    assert_eq!(
        first.weights_hash().unwrap(),
        before,
        "the seed fixes the initial weights"
    );
    let other = TrainConfig {
        seed: 12,
        ..train_cfg()
    };
    let other = Trainer::new(small_model(), other, &seqs, &train).unwrap();
    assert_ne!(
        other.weights_hash().unwrap(),
        before,
        "another seed, other weights"
    );
    for _ in 0..3 {
        first.step().unwrap();
    }
    let metrics = BTreeMap::from([("loss".to_string(), 0.5)]);
    first.save(dir.path(), "latest", metrics).unwrap();
    drop(first);
    let mut resumed = Trainer::resume(dir.path(), "latest", train_cfg(), &seqs, &train).unwrap();
    assert_eq!(resumed.steps(), 3);
    let rest: Vec<_> = (0..3).map(|_| resumed.step().unwrap()).collect();
    assert_eq!(rest, logs[3..].to_vec(), "the same losses, step for step");
    assert_eq!(
        resumed.weights_hash().unwrap(),
        after,
        "bit-identical weights"
    );
}

#[test]
fn fit_logs_every_step_and_epoch_and_keeps_latest_and_best() {
    let seqs = sequences();
    let dir = tempfile::tempdir().unwrap();
    let cfg = TrainConfig {
        steps_per_epoch: 2,
        ..train_cfg()
    };
    let mut trainer = Trainer::new(small_model(), cfg.clone(), &seqs, &[0]).unwrap();
    let data = tdfa::FitData {
        sequences: &seqs,
        train_only_scenarios: &[],
        validation: &[],
        validate: true,
        query_stride: 10,
    };
    let mut log = Vec::new();
    let best = trainer
        .fit(2, dir.path(), &data, &mut log, &mut tdfa::NoProgress)
        .unwrap();
    let lines: Vec<serde_json::Value> = String::from_utf8(log)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let kinds: Vec<&str> = lines.iter().map(|l| l["kind"].as_str().unwrap()).collect();
    assert_eq!(kinds, ["step", "step", "epoch", "step", "step", "epoch"]);
    assert_eq!(lines[3]["step"], 3);
    // Each epoch record says how long its steps and its end took.
    for e in [&lines[2], &lines[5]] {
        assert!(e["train_secs"].as_f64().unwrap() > 0.0, "{e}");
        assert!(e["end_secs"].as_f64().unwrap() >= 0.0, "{e}");
    }
    let recall = lines[5]["recall@1"].as_f64().unwrap();
    assert!((0.0..=100.0).contains(&recall));
    assert!(best.unwrap() >= recall);
    let latest = tdfa::checkpoint::read_meta(dir.path(), "latest").unwrap();
    assert_eq!((latest.step, latest.epoch), (4, 2));
    let best_meta = tdfa::checkpoint::read_meta(dir.path(), "best").unwrap();
    assert_eq!(best_meta.metrics["recall@1"], best.unwrap());
    // `best` is kept for inference (weights and whitening); the run goes
    // on from `latest`, which keeps the moments.
    assert!(best_meta.weights_only && !latest.weights_only);
    let Err(e) = Trainer::resume(dir.path(), "best", cfg.clone(), &seqs, &[0]) else {
        panic!("a weights-only `best` resumed");
    };
    let e = e.to_string();
    assert!(e.contains("weights only") && e.contains("`latest`"), "{e}");
    assert!(Trainer::resume(dir.path(), "latest", cfg.clone(), &seqs, &[0]).is_ok());
    let bytes = |name| tdfa::checkpoint::weights_bytes(dir.path(), name).unwrap();
    assert!(bytes("best") < bytes("latest"));
    // An exported `latest` describes as `latest` does, to the bit.
    tdfa::checkpoint::export_weights_only(dir.path(), "latest", dir.path(), "slim").unwrap();
    let describe = |name| {
        tdfa::Describer::from_checkpoint(dir.path(), name)
            .unwrap()
            .describe_sequences(&[&seqs[1]], &[1], 0, &mut tdfa::NoProgress)
            .unwrap()
    };
    assert_eq!(describe("slim"), describe("latest"));
    assert!(bytes("slim") < bytes("latest"));
    // Asking for epochs already done does nothing.
    let mut more = Vec::new();
    trainer
        .fit(2, dir.path(), &data, &mut more, &mut tdfa::NoProgress)
        .unwrap();
    assert!(more.is_empty());
}

#[test]
fn a_run_resumed_on_another_validation_split_scores_its_best_again_first() {
    use tdfa::checkpoint::{ValidationSplit, read_meta, rewrite_meta};
    let seqs = sequences();
    let dir = tempfile::tempdir().unwrap();
    let cfg = TrainConfig {
        steps_per_epoch: 2,
        ..train_cfg()
    };
    let data = |query_stride| tdfa::FitData {
        sequences: &seqs,
        train_only_scenarios: &[],
        validation: &[],
        validate: true,
        query_stride,
    };
    // The split a sidecar names, without its data's hash (checked apart).
    let split = |query_stride| ValidationSplit {
        sequences: vec![],
        query_stride,
        data_fnv1a64: None,
    };
    let named = |meta: &tdfa::checkpoint::CheckpointMeta| {
        let v = meta.validation.clone().unwrap();
        assert!(v.data_fnv1a64.is_some(), "{v:?}");
        Some(ValidationSplit {
            data_fnv1a64: None,
            ..v
        })
    };
    let mut trainer = Trainer::new(small_model(), cfg.clone(), &seqs, &[0]).unwrap();
    trainer
        .fit(
            1,
            dir.path(),
            &data(10),
            &mut Vec::new(),
            &mut tdfa::NoProgress,
        )
        .unwrap();
    let chosen = read_meta(dir.path(), "best").unwrap();
    assert_eq!(named(&chosen), Some(split(10)));
    let latest = read_meta(dir.path(), "latest").unwrap();
    assert_eq!(latest.validation, chosen.validation);
    let recall = chosen.metrics["recall@1"];
    // What an independent evaluation of `best` on `stride` gives.
    let independent = |stride| {
        let best = Trainer::from_weights(dir.path(), "best", cfg.clone(), &seqs, &[0]).unwrap();
        let plan = tdfa::eval::EvalPlan::with_split(
            &seqs,
            &[],
            tdfa::data::Split::ALL_TESTS,
            cfg.tuple.radii,
            stride,
        );
        let report = best
            .evaluate_plan(&plan, "v", &mut tdfa::NoProgress)
            .unwrap();
        let all = report.sets.iter().find(|s| s.name == "All").unwrap();
        all.evaluation.recall[0]
    };
    assert_eq!(independent(10), recall);
    // Resumed on the same split, nothing is scored again.
    let fit_on = |seqs: &[Sequence], stride| {
        let mut log = Vec::new();
        Trainer::resume(dir.path(), "latest", cfg.clone(), seqs, &[0])
            .unwrap()
            .fit(
                1,
                dir.path(),
                &tdfa::FitData {
                    sequences: seqs,
                    ..data(stride)
                },
                &mut log,
                &mut tdfa::NoProgress,
            )
            .unwrap();
        String::from_utf8(log).unwrap()
    };
    let fit = |stride| fit_on(&seqs, stride);
    assert_eq!(fit(10), "");
    // On another stride, `best` is scored again on it first, and its
    // sidecar says so; the weights stay the checkpoint's.
    let weights = chosen.step;
    let log = fit(3);
    let record: serde_json::Value = serde_json::from_str(log.trim()).unwrap();
    assert_eq!(record["kind"], "best_validated_again", "{log}");
    let again = read_meta(dir.path(), "best").unwrap();
    assert_eq!(named(&again), Some(split(3)));
    assert_eq!(again.metrics["recall@1"], independent(3));
    assert_eq!(record["recall@1"], again.metrics["recall@1"]);
    assert_eq!(again.step, weights);
    assert!(tdfa::Describer::from_checkpoint(dir.path(), "best").is_ok());
    // A `best` that does not say its split (written before the field was)
    // is scored again too, and on its first split gives what it was
    // chosen with.
    rewrite_meta(
        dir.path(),
        "best",
        &tdfa::checkpoint::CheckpointMeta {
            validation: None,
            ..chosen.clone()
        },
    )
    .unwrap();
    assert!(fit(10).contains("best_validated_again"));
    assert_eq!(read_meta(dir.path(), "best").unwrap(), chosen);
    // The same names and stride over other data (every pose a millimetre
    // higher, as a world simulated again would differ) are another split.
    let mut moved = seqs.clone();
    for pose in moved.iter_mut().flat_map(|s| s.poses.iter_mut()) {
        pose.position[2] += 1e-3;
    }
    assert!(fit_on(&moved, 10).contains("best_validated_again"));
    let rescored = read_meta(dir.path(), "best").unwrap();
    assert_eq!(named(&rescored), Some(split(10)));
    assert_ne!(rescored.validation, chosen.validation);
    assert_eq!(fit_on(&moved, 10), "");
}

#[test]
fn hard_negative_mining_changes_training_and_resumes_exactly() {
    let seqs = sequences();
    // One traversal, and at most 60 of its ~200 frames a refresh (each
    // refresh another third of them): quick, and the bounded cache is
    // what resumes.
    let train = [0];
    let dir = tempfile::tempdir().unwrap();
    let mined = TrainConfig {
        steps_per_epoch: 2,
        mining_every_epochs: Some(1),
        mining_windows: 60,
        ..train_cfg()
    };
    let random = TrainConfig {
        mining_every_epochs: None,
        ..mined.clone()
    };
    let mut plain = Trainer::new(small_model(), random, &seqs, &train).unwrap();
    let mut whole = Trainer::new(small_model(), mined.clone(), &seqs, &train).unwrap();
    let mut logs = Vec::new();
    for _ in 0..4 {
        plain.step().unwrap();
        logs.push(whole.step().unwrap());
    }
    assert_ne!(
        plain.weights_hash().unwrap(),
        whole.weights_hash().unwrap(),
        "mined negatives are other negatives"
    );
    // Stopped mid-epoch, after the cache of epoch 1 was computed: the
    // checkpoint carries the cache, so the rest is the same.
    let mut first = Trainer::new(small_model(), mined.clone(), &seqs, &train).unwrap();
    for _ in 0..3 {
        first.step().unwrap();
    }
    first.save(dir.path(), "latest", BTreeMap::new()).unwrap();
    let meta = tdfa::checkpoint::read_meta(dir.path(), "latest").unwrap();
    assert_eq!(meta.mining_epoch, Some(1));
    drop(first);
    // The cache is that of epoch 1's 60 frames: another bound does not
    // describe the same frames, and is refused.
    let other_bound = TrainConfig {
        mining_windows: 50,
        ..mined.clone()
    };
    let e = Trainer::resume(dir.path(), "latest", other_bound, &seqs, &train)
        .err()
        .expect("refused")
        .to_string();
    assert!(e.contains("the mining cache is 60 x 256"), "{e}");
    let mut resumed = Trainer::resume(dir.path(), "latest", mined, &seqs, &train).unwrap();
    let last = resumed.step().unwrap();
    assert_eq!(last, logs[3]);
    assert_eq!(
        resumed.weights_hash().unwrap(),
        whole.weights_hash().unwrap()
    );
}

/// A window of three scans with a marker point at (10, 0, 0) first, a
/// forward ego-velocity, and `n` other points.
fn marked_window(n: usize) -> Vec<tdfa::FrontEnd> {
    (0..3)
        .map(|k| {
            let mut x = vec![10.0f32];
            let mut y = vec![0.0f32];
            for i in 0..n {
                x.push(5.0 + (i % 50) as f32);
                y.push((i / 50) as f32 - 10.0);
            }
            let m = x.len();
            let scan = tdfa::radar::RadarScan::new(
                x,
                y,
                vec![0.5; m],
                vec![-1.0; m],
                vec![3.0; m],
                0.1 * k as f64,
            )
            .unwrap();
            tdfa::FrontEnd {
                scan,
                motion: tdfa::align::MotionSample {
                    velocity_mps: [5.0, 0.0, 0.0],
                    timestamp_secs: Some(0.1 * k as f64),
                    yaw_rate_rps: None,
                },
                status: tdfa::MotionStatus::Estimated,
            }
        })
        .collect()
}

#[test]
fn augmentation_turns_a_window_as_one_and_its_velocity_with_it() {
    let window = marked_window(400);
    let turn = Augment {
        yaw_deg: 30.0,
        shift_m: 0.0,
        drop: 0.0,
    };
    let mut rng = tdfa::radar::scan_rng(5, 0);
    let mut angles = Vec::new();
    for _ in 0..20 {
        let out = turn.apply(&window, &mut rng).unwrap();
        let first = &out[0];
        let (px, py) = (first.scan.x()[0], first.scan.y()[0]);
        let angle = f64::from(py).atan2(f64::from(px));
        assert!(angle.abs() <= 30f64.to_radians() + 1e-6, "{angle}");
        angles.push(angle);
        for f in &out {
            // The same draw for every scan, rigid, every point kept.
            assert_eq!(f.scan.len(), window[0].scan.len());
            assert!((f.scan.x()[0] - px).abs() < 1e-5 && (f.scan.y()[0] - py).abs() < 1e-5);
            let [vx, vy, vz] = f.motion.velocity_mps;
            assert!(
                (vy.atan2(vx) - angle).abs() < 1e-5,
                "velocity turned with the points"
            );
            assert!(((vx * vx + vy * vy).sqrt() - 5.0).abs() < 1e-9 && vz == 0.0);
            assert_eq!(f.scan.v_r(), window[0].scan.v_r());
        }
        let d = |s: &tdfa::radar::RadarScan, i: usize| {
            (f64::from(s.x()[i] - s.x()[0])).hypot(f64::from(s.y()[i] - s.y()[0]))
        };
        assert!((d(&first.scan, 77) - d(&window[0].scan, 77)).abs() < 1e-4);
    }
    // Draws differ from window to window.
    assert!(angles.windows(2).all(|w| w[0] != w[1]));

    let shift = Augment {
        yaw_deg: 0.0,
        shift_m: 2.0,
        drop: 0.5,
    };
    let out = shift.apply(&window, &mut rng).unwrap();
    let kept: usize = out.iter().map(|f| f.scan.len()).sum();
    let all = 3 * window[0].scan.len();
    assert!(
        (kept as f64 / all as f64 - 0.5).abs() < 0.05,
        "{kept} of {all} kept"
    );
    assert!(Augment { drop: 1.0, ..shift }.validate().is_err());
    assert!(Augment::default().is_off() && !shift.is_off());
}

#[test]
fn an_augmented_run_resumes_to_the_same_weights() {
    let seqs = sequences();
    let train = [0, 1];
    let dir = tempfile::tempdir().unwrap();
    let cfg = || TrainConfig {
        augment: Augment {
            yaw_deg: 10.0,
            shift_m: 1.0,
            drop: 0.1,
        },
        ..train_cfg()
    };
    let mut whole = Trainer::new(small_model(), cfg(), &seqs, &train).unwrap();
    let logs: Vec<_> = (0..4).map(|_| whole.step().unwrap()).collect();
    let mut plain = Trainer::new(small_model(), train_cfg(), &seqs, &train).unwrap();
    let plain_logs: Vec<_> = (0..4).map(|_| plain.step().unwrap()).collect();
    assert_ne!(logs, plain_logs, "augmentation changes the run");
    let mut first = Trainer::new(small_model(), cfg(), &seqs, &train).unwrap();
    for _ in 0..2 {
        first.step().unwrap();
    }
    first.save(dir.path(), "latest", BTreeMap::new()).unwrap();
    drop(first);
    let mut resumed = Trainer::resume(dir.path(), "latest", cfg(), &seqs, &train).unwrap();
    let rest: Vec<_> = (0..2).map(|_| resumed.step().unwrap()).collect();
    assert_eq!(rest, logs[2..].to_vec());
    assert_eq!(
        resumed.weights_hash().unwrap(),
        whole.weights_hash().unwrap()
    );
}

#[test]
fn a_fitted_whitening_is_kept_in_the_checkpoint_and_whitens_what_the_describer_gives() {
    let seqs = sequences();
    let dir = tempfile::tempdir().unwrap();
    let mut model = small_model();
    model.whitening.fit = true;
    let cfg = TrainConfig {
        steps_per_epoch: 2,
        ..train_cfg()
    };
    let mut trainer = Trainer::new(model, cfg.clone(), &seqs, &[0]).unwrap();
    let data = unvalidated(&seqs);
    trainer
        .fit(1, dir.path(), &data, &mut Vec::new(), &mut tdfa::NoProgress)
        .unwrap();
    let fitted = trainer.net_for_describing().whitening().cloned().unwrap();
    assert_eq!((fitted.dim(), fitted.out_dim()), (256, 256));

    let mut describer = tdfa::Describer::from_checkpoint(dir.path(), "latest").unwrap();
    assert_eq!(describer.net().whitening(), Some(&fitted));
    let seq = [&seqs[1]];
    let whitened = describer
        .describe_sequences(&seq, &[1], 0, &mut tdfa::NoProgress)
        .unwrap();
    describer.set_whitening(None).unwrap();
    let raw = describer
        .describe_sequences(&seq, &[1], 0, &mut tdfa::NoProgress)
        .unwrap();
    let expected = fitted.apply(&raw).unwrap();
    let worst = whitened
        .iter()
        .zip(&expected)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(worst < 1e-4, "whitened descriptors differ by {worst}");
    assert!(raw.iter().zip(&whitened).any(|(a, b)| (a - b).abs() > 1e-3));

    // A resumed trainer describes with the checkpoint's whitening.
    let resumed = Trainer::resume(dir.path(), "latest", cfg, &seqs, &[0]).unwrap();
    assert_eq!(resumed.net_for_describing().whitening(), Some(&fitted));
}

#[test]
fn in_batch_training_mined_or_not_resumes_exactly_and_refuses_bad_settings() {
    let seqs = sequences();
    let train = [0, 1];
    let cfg = TrainConfig {
        loss: tdfa::Loss::InBatch {
            places: 4,
            temperature: 0.1,
        },
        ..train_cfg()
    };
    let mut whole = Trainer::new(small_model(), cfg.clone(), &seqs, &train).unwrap();
    let logs: Vec<_> = (0..4).map(|_| whole.step().unwrap()).collect();
    // A cross-entropy: finite, positive.
    assert!(
        logs.iter().all(|l| l.loss.is_finite() && l.loss > 0.0),
        "{logs:?}"
    );
    let dir = tempfile::tempdir().unwrap();
    let mut first = Trainer::new(small_model(), cfg.clone(), &seqs, &train).unwrap();
    for _ in 0..2 {
        first.step().unwrap();
    }
    first.save(dir.path(), "latest", BTreeMap::new()).unwrap();
    let mut resumed = Trainer::resume(dir.path(), "latest", cfg.clone(), &seqs, &train).unwrap();
    let rest: Vec<_> = (0..2).map(|_| resumed.step().unwrap()).collect();
    assert_eq!(rest, logs[2..].to_vec(), "the same losses, step for step");
    assert_eq!(
        resumed.weights_hash().unwrap(),
        whole.weights_hash().unwrap()
    );
    // Mined batches (the cache saved with the checkpoint) resume exactly
    // too, and draw other batches than random ones.
    let mined_cfg = TrainConfig {
        mining_every_epochs: Some(1),
        ..cfg.clone()
    };
    let mut mined = Trainer::new(small_model(), mined_cfg.clone(), &seqs, &train).unwrap();
    let mined_logs: Vec<_> = (0..4).map(|_| mined.step().unwrap()).collect();
    assert!(
        mined_logs
            .iter()
            .all(|l| l.loss.is_finite() && l.loss > 0.0)
    );
    assert_ne!(mined_logs, logs, "mining changed no batch");
    let dir = tempfile::tempdir().unwrap();
    let mut first = Trainer::new(small_model(), mined_cfg.clone(), &seqs, &train).unwrap();
    first.step().unwrap();
    first.save(dir.path(), "latest", BTreeMap::new()).unwrap();
    let mut resumed = Trainer::resume(dir.path(), "latest", mined_cfg, &seqs, &train).unwrap();
    assert_eq!(
        resumed.step().unwrap(),
        mined_logs[1],
        "mined: the same loss"
    );
    // One place has no negative; a town of 200 m holds no 100 places 10 m
    // apart.
    let with = |loss| TrainConfig {
        loss,
        ..train_cfg()
    };
    let one = tdfa::Loss::InBatch {
        places: 1,
        temperature: 0.1,
    };
    assert!(Trainer::new(small_model(), with(one), &seqs, &train).is_err());
    let many = tdfa::Loss::InBatch {
        places: 100,
        temperature: 0.1,
    };
    let mut crowded = Trainer::new(small_model(), with(many), &seqs, &train).unwrap();
    let e = crowded.step().unwrap_err().to_string();
    assert!(e.contains("no batch of 100 places"), "{e}");
}

#[test]
fn a_mined_whitened_run_resumed_at_an_epoch_end_takes_the_cache_made_there() {
    let seqs = sequences();
    let cfg = TrainConfig {
        steps_per_epoch: 2,
        mining_every_epochs: Some(1),
        mining_windows: 40,
        ..train_cfg()
    };
    let data = unvalidated(&seqs);
    let fit = |t: &mut Trainer, epochs, dir: &std::path::Path| {
        t.fit(epochs, dir, &data, &mut Vec::new(), &mut tdfa::NoProgress)
            .unwrap();
    };
    let (whole_dir, dir) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let mut whole = Trainer::new(small_model(), cfg.clone(), &seqs, &[0]).unwrap();
    fit(&mut whole, 2, whole_dir.path());
    // Each epoch's end made the next epoch's cache (with its whitening).
    let meta = tdfa::checkpoint::read_meta(whole_dir.path(), "latest").unwrap();
    assert_eq!((meta.step, meta.mining_epoch), (4, Some(2)));
    let mut first = Trainer::new(small_model(), cfg.clone(), &seqs, &[0]).unwrap();
    fit(&mut first, 1, dir.path());
    drop(first);
    let mut resumed = Trainer::resume(dir.path(), "latest", cfg, &seqs, &[0]).unwrap();
    fit(&mut resumed, 2, dir.path());
    assert_eq!(
        resumed.weights_hash().unwrap(),
        whole.weights_hash().unwrap()
    );
}

/// Every BatchNorm statistic of `trainer`'s variables, by name.
fn batch_norm_stats(trainer: &Trainer) -> BTreeMap<String, Vec<f32>> {
    let data = trainer.vars().data().lock().unwrap();
    data.iter()
        .filter(|(k, _)| k.contains("running_"))
        .map(|(k, v)| (k.clone(), v.as_tensor().to_vec1::<f32>().unwrap()))
        .collect()
}

#[test]
fn precise_batch_norm_statistics_forget_the_moving_average_and_change_the_descriptors() {
    let seqs = sequences();
    let trained = || {
        let mut t = Trainer::new(small_model(), train_cfg(), &seqs, &[0]).unwrap();
        for _ in 0..2 {
            t.step().unwrap();
        }
        t
    };
    let (mut a, mut b) = (trained(), trained());
    let before = batch_norm_stats(&a);
    assert!(before.keys().any(|k| k.starts_with("bev.")));
    assert!(before.keys().any(|k| k.contains("pyramid")));
    // b's moving averages are spoilt: the recalibration must not read them.
    for (k, v) in b.vars().data().lock().unwrap().iter() {
        if k.contains("running_") {
            v.set(&v.as_tensor().affine(3.0, 7.0).unwrap()).unwrap();
        }
    }
    let frames = tdfa::data::FrameRef {
        sequence: 0,
        scan: 20,
    };
    let describe = |t: &Trainer| {
        let w = tdfa::window(t.front_ends(), small_model().frames, frames).unwrap();
        t.net_for_describing()
            .describe(&[w], None)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
    };
    let old = describe(&a);
    for t in [&mut a, &mut b] {
        let used = t
            .recalibrate_batch_norm(12, 5, &mut tdfa::NoProgress)
            .unwrap();
        assert_eq!(used, 12);
    }
    let (after, spoilt) = (batch_norm_stats(&a), batch_norm_stats(&b));
    for (k, v) in &after {
        let worst = v
            .iter()
            .zip(&spoilt[k])
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        assert!(worst < 1e-5, "{k}: {worst} apart after recalibrating");
        if k.ends_with("running_var") {
            assert!(v.iter().all(|&x| x.is_finite() && x >= 0.0), "{k}: {v:?}");
        }
    }
    assert_ne!(before, after);
    // The describing model follows the new statistics.
    assert!(
        old.iter()
            .zip(&describe(&a))
            .any(|(x, y)| (x - y).abs() > 1e-4)
    );
    // Nothing to average over is an error, not a silent no-op.
    assert!(
        a.recalibrate_batch_norm(0, 5, &mut tdfa::NoProgress)
            .is_err()
    );
    assert!(
        a.recalibrate_batch_norm(5, 0, &mut tdfa::NoProgress)
            .is_err()
    );
}

/// The variables whose names `pick` takes, as bits.
fn var_bits(trainer: &Trainer, pick: impl Fn(&str) -> bool) -> BTreeMap<String, Vec<u32>> {
    let data = trainer.vars().data().lock().unwrap();
    data.iter()
        .filter(|(name, _)| pick(name))
        .map(|(name, v)| {
            let t = v.as_tensor().flatten_all().unwrap();
            let values = t.to_vec1::<f32>().unwrap();
            (name.clone(), values.iter().map(|f| f.to_bits()).collect())
        })
        .collect()
}

fn is_offset(name: &str) -> bool {
    name.contains(SAMPLING_OFFSETS)
}

fn scaled(pattern: &str, scale: f64) -> TrainConfig {
    TrainConfig {
        lr_scales: vec![LrScale {
            pattern: pattern.into(),
            scale,
        }],
        ..train_cfg()
    }
}

#[test]
fn named_variables_learn_at_their_own_rate() {
    let seqs = sequences();
    let train = [0, 1];
    let run = |cfg: TrainConfig| {
        let mut trainer = Trainer::new(small_model(), cfg, &seqs, &train).unwrap();
        let offsets0 = var_bits(&trainer, is_offset);
        let others0 = var_bits(&trainer, |n| !is_offset(n));
        for _ in 0..3 {
            trainer.step().unwrap();
        }
        let offsets = var_bits(&trainer, is_offset);
        let others = var_bits(&trainer, |n| !is_offset(n));
        // Every DFA layer's offset projection: weight and bias.
        assert_eq!(offsets.len(), 8, "{:?}", offsets.keys());
        (
            offsets0 == offsets,
            others0 == others,
            trainer.weights_hash().unwrap(),
        )
    };
    let (offsets_kept, others_kept, frozen) = run(scaled(SAMPLING_OFFSETS, 0.0));
    assert!(offsets_kept, "a scale of 0 freezes the offsets");
    assert!(!others_kept, "and trains the rest");
    let (offsets_kept, _, slow) = run(scaled(SAMPLING_OFFSETS, 0.1));
    assert!(!offsets_kept, "a scale of 0.1 moves them");
    let (offsets_kept, _, full) = run(train_cfg());
    assert!(!offsets_kept);
    assert_ne!(frozen, slow);
    assert_ne!(slow, full);
    // A scale of 1 is today's training, to the bit.
    assert_eq!(run(scaled(SAMPLING_OFFSETS, 1.0)).2, full);
    // A later entry wins: the offsets at 0.1 after the whole attention at 0.
    let mut both = scaled(".attention.", 0.0);
    both.lr_scales.push(LrScale {
        pattern: SAMPLING_OFFSETS.into(),
        scale: 0.1,
    });
    let (offsets_kept, _, _) = run(both);
    assert!(!offsets_kept);
    for (pattern, scale, says) in [
        (SAMPLING_OFFSETS, -0.1, "at least 0"),
        (SAMPLING_OFFSETS, f64::NAN, "at least 0"),
        (SAMPLING_OFFSETS, f64::INFINITY, "at least 0"),
        ("", 0.5, "a pattern"),
        ("attention.ofsets", 0.5, "names no variable"),
    ] {
        let Err(err) = Trainer::new(small_model(), scaled(pattern, scale), &seqs, &train) else {
            panic!("`{pattern}` at {scale} was taken");
        };
        assert!(err.to_string().contains(says), "{pattern} {scale}: {err}");
    }
}
