//! The user's whole path on a `tiny` world: simulate a dataset to disk,
//! open it, train a few dozen steps with checkpoints, stop, resume, and
//! evaluate to a report. The resumed run ends with the weights of the
//! uninterrupted one (by hash, and byte for byte on disk). (A save
//! interrupted mid-write: crates/tdfa/tests/checkpoint.rs.)

use anyhow::Result;
use tdfa::checkpoint;
use tdfa::data::{Dataset, Radii, Sequence, TupleConfig};
use tdfa::eval::EvalPlan;
use tdfa::sim::SimConfig;
use tdfa::{FitData, ModelConfig, NoProgress, TrainConfig, Trainer};

/// `tiny` on half the range (54 x 62 cells), so that a step is quick.
fn small_model() -> ModelConfig {
    let mut cfg = ModelConfig::tiny();
    cfg.bev.x_range_m = [0.0, 34.56];
    cfg.bev.y_range_m = [-19.84, 19.84];
    cfg
}

fn train_cfg() -> TrainConfig {
    TrainConfig {
        steps_per_epoch: 8,
        seed: 5,
        tuple: TupleConfig::tiny(),
        ..Default::default()
    }
}

/// Trains to `epochs` in `dir` (continuing its `latest` when there is
/// one), without validation.
fn fit(
    dir: &std::path::Path,
    epochs: usize,
    seqs: &[Sequence],
    train: &[usize],
    train_only: &[u32],
) -> Result<Trainer> {
    let mut trainer = if checkpoint::read_meta(dir, "latest").is_ok() {
        Trainer::resume(dir, "latest", train_cfg(), seqs, train)?
    } else {
        Trainer::new(small_model(), train_cfg(), seqs, train)?
    };
    let data = FitData {
        sequences: seqs,
        train_only_scenarios: train_only,
        validation: &[],
        validate: false,
        query_stride: 1,
    };
    let mut log = Vec::new();
    trainer.fit(epochs, dir, &data, &mut log, &mut NoProgress)?;
    Ok(trainer)
}

#[test]
fn simulate_train_stop_resume_and_evaluate_on_a_tiny_world() -> Result<()> {
    let tmp = tempfile::tempdir()?;
    let ds = tdfa::write_simulated_dataset(&SimConfig::tiny(), &tmp.path().join("data"))?;
    let ds = Dataset::open(ds.root())?;
    let names: Vec<String> = ds
        .manifest()
        .sequences
        .iter()
        .map(|s| s.name.clone())
        .collect();
    let seqs = names
        .iter()
        .map(|n| ds.read_sequence(n))
        .collect::<Result<Vec<_>, _>>()?;
    let train: Vec<usize> = (0..seqs.len()).collect();
    let train_only = ds.manifest().train_only_scenarios.clone();

    // Three epochs of 8 steps straight through...
    let whole_dir = tmp.path().join("whole");
    let whole = fit(&whole_dir, 3, &seqs, &train, &train_only)?;
    assert_eq!(whole.steps(), 24);
    // ... and the same stopped after the first epoch and resumed twice.
    let parts_dir = tmp.path().join("parts");
    let first = fit(&parts_dir, 1, &seqs, &train, &train_only)?;
    assert_eq!(first.steps(), 8);
    let first_hash = first.weights_hash()?;
    drop(first);
    fit(&parts_dir, 2, &seqs, &train, &train_only)?;
    let resumed = fit(&parts_dir, 3, &seqs, &train, &train_only)?;
    assert_eq!(resumed.steps(), 24);
    assert_ne!(first_hash, resumed.weights_hash()?, "training moved on");
    assert_eq!(
        whole.weights_hash()?,
        resumed.weights_hash()?,
        "the resumed run ends with the uninterrupted run's weights"
    );
    // The checkpoints on disk are the same bytes (weights and moments).
    let on_disk = |dir: &std::path::Path| -> Result<Vec<u8>> {
        let name = "latest-step000000024.safetensors";
        Ok(std::fs::read(dir.join(name))?)
    };
    assert_eq!(on_disk(&whole_dir)?, on_disk(&parts_dir)?);

    // The evaluation report: one set per query sequence and "All".
    let plan = EvalPlan::new(&seqs, &train_only, Radii::default(), 1);
    let report = resumed.evaluate_plan(&plan, "end to end", &mut NoProgress)?;
    let sets: Vec<&str> = report.sets.iter().map(|s| s.name.as_str()).collect();
    assert_eq!(sets, ["1-2", "All"]);
    for s in &report.sets {
        assert!(s.evaluation.queries > 100, "{}", s.name);
        assert!((0.0..=100.0).contains(&s.evaluation.recall[0]));
    }
    assert!(report.to_markdown().contains("| All |"));
    Ok(())
}
