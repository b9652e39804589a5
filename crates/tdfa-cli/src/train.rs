//! `tdfa train` and `tdfa eval`.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use tdfa::data::{Dataset, Sequence, TupleConfig};
use tdfa::{FitData, ModelConfig, TrainConfig, Trainer};

/// The dataset's sequences, in manifest order, and the indices that train.
pub(crate) fn load(dataset: &Path) -> Result<(Dataset, Vec<Sequence>, Vec<usize>)> {
    let ds = Dataset::open(dataset).with_context(|| format!("opening {}", dataset.display()))?;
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
    let train: Vec<usize> = ds
        .manifest()
        .train
        .iter()
        .filter_map(|t| names.iter().position(|n| n == t))
        .collect();
    if train.is_empty() {
        bail!(
            "{}: the manifest names no training sequence",
            dataset.display()
        );
    }
    Ok((ds, seqs, train))
}

/// A model config from a TOML file or a preset name.
pub(crate) fn model_config(config: &str) -> Result<ModelConfig> {
    if let Some(cfg) = ModelConfig::preset(config) {
        return Ok(cfg);
    }
    let text = std::fs::read_to_string(config).with_context(|| format!("reading {config}"))?;
    ModelConfig::from_toml(&text).with_context(|| format!("in {config}"))
}

/// What `tdfa train` takes.
pub(crate) struct TrainArgs {
    pub(crate) dataset: PathBuf,
    pub(crate) config: String,
    pub(crate) out: PathBuf,
    pub(crate) epochs: usize,
    pub(crate) steps_per_epoch: usize,
    pub(crate) seed: u64,
    pub(crate) resume: bool,
    pub(crate) validate: bool,
    pub(crate) query_stride: usize,
    pub(crate) mine_every: Option<usize>,
}

pub(crate) fn train(a: TrainArgs) -> Result<()> {
    let (ds, seqs, train) = load(&a.dataset)?;
    let cfg = TrainConfig {
        steps_per_epoch: a.steps_per_epoch,
        seed: a.seed,
        tuple: TupleConfig::tiny(),
        mining_every_epochs: a.mine_every,
        ..Default::default()
    };
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let mut trainer = if a.resume {
        Trainer::resume(&a.out, "latest", cfg, &seqs, &train)
            .with_context(|| format!("resuming from {}", a.out.display()))?
    } else {
        Trainer::new(model_config(&a.config)?, cfg, &seqs, &train)?
    };
    let log_path = a.out.join("train.jsonl");
    let mut log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .with_context(|| format!("opening {}", log_path.display()))?;
    let data = FitData {
        sequences: &seqs,
        train_only_scenarios: &ds.manifest().train_only_scenarios,
        validate: a.validate,
        query_stride: a.query_stride,
    };
    let started = std::time::Instant::now();
    let mut bars = crate::progress::Bars::new("tdfa train");
    let best = trainer.fit(a.epochs, &a.out, &data, &mut log, &mut bars)?;
    log.flush()?;
    println!(
        "trained to step {} (epoch {}) in {:.1} s; best Recall@1 {}; checkpoints and train.jsonl in {}",
        trainer.steps(),
        trainer.epoch(),
        started.elapsed().as_secs_f64(),
        best.map_or("not validated".to_string(), |b| format!("{b:.1}")),
        a.out.display()
    );
    Ok(())
}

/// What `tdfa eval` takes.
pub(crate) struct EvalArgs {
    pub(crate) dataset: PathBuf,
    pub(crate) run: PathBuf,
    pub(crate) checkpoint: String,
    pub(crate) json: bool,
    pub(crate) cached_pyramid: bool,
    pub(crate) query_stride: usize,
}

pub(crate) fn eval(a: &EvalArgs) -> Result<()> {
    let (dataset, run, name) = (&a.dataset, &a.run, a.checkpoint.as_str());
    let (ds, seqs, train) = load(dataset)?;
    let cfg = TrainConfig {
        tuple: TupleConfig::tiny(),
        ..Default::default()
    };
    let trainer = Trainer::resume(run, name, cfg, &seqs, &train)
        .with_context(|| format!("loading checkpoint `{name}` of {}", run.display()))?;
    let path = if a.cached_pyramid {
        ", cached pyramid"
    } else {
        ""
    };
    let title = format!("TDFANet ({name}{path}) on {}", dataset.display());
    let plan = tdfa::eval::EvalPlan::new(
        &seqs,
        &ds.manifest().train_only_scenarios,
        tdfa::data::Radii::default(),
        a.query_stride,
    );
    let mut bars = crate::progress::Bars::new("tdfa eval");
    let report = if a.cached_pyramid {
        trainer.evaluate_plan_cached(&plan, &title, &mut bars)?
    } else {
        trainer.evaluate_plan_with(&plan, &title, &mut bars)?
    };
    if a.json {
        for set in &report.sets {
            let e = &set.evaluation;
            let at = |n: usize| e.recall.get(n - 1).copied().unwrap_or(0.0);
            let line = serde_json::json!({
                "set": set.name,
                "recall": {"1": at(1), "5": at(5), "10": at(10)},
                "queries": e.queries,
                "left_out": e.left_out,
                "max_f1": e.max_f1,
            });
            crate::emit(line)?;
        }
    } else {
        print!("{}", report.to_markdown());
    }
    Ok(())
}
