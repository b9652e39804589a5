//! `tdfa dataset check`, `merge` and `alignment`: a dataset checked whole
//! before training, datasets converted apart made into one, and how well
//! the model's alignment lines its windows up against the poses.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use tdfa::data::{CheckOptions, Dataset, MergeOptions, check, merge};

/// What `tdfa dataset check` takes.
#[derive(clap::Args)]
pub(crate) struct CheckArgs {
    /// The dataset folder.
    pub(crate) dataset: PathBuf,
    /// A query counts when a database scan lies within this distance (m).
    #[arg(long, default_value_t = 5.0)]
    pub(crate) radius_m: f64,
    /// A step between poses faster than this (m/s) is a jump.
    #[arg(long, default_value_t = 100.0)]
    pub(crate) max_speed_mps: f64,
}

/// What `tdfa dataset alignment` takes.
#[derive(clap::Args)]
pub(crate) struct AlignmentArgs {
    /// The dataset folder (its poses are the truth).
    pub(crate) dataset: PathBuf,
    /// A model config file, or a preset name (tiny, paper): its frames,
    /// DPR and alignment settings (no weights are involved).
    #[arg(long, default_value = "tiny")]
    pub(crate) config: String,
    /// Only these sequences (repeatable); all of them by default.
    #[arg(long = "sequence")]
    pub(crate) sequences: Vec<String>,
    /// The front ends' RANSAC seed, as `tdfa eval` seeds them.
    #[arg(long, default_value_t = 0)]
    pub(crate) seed: u64,
    /// One JSON object a line per sequence instead of text.
    #[arg(long)]
    pub(crate) json: bool,
}

/// What `tdfa dataset merge` takes.
#[derive(clap::Args)]
pub(crate) struct MergeArgs {
    /// The new dataset folder (must not exist, or be empty).
    pub(crate) out: PathBuf,
    /// The datasets to merge, in order.
    #[arg(required = true, num_args = 2..)]
    pub(crate) inputs: Vec<PathBuf>,
    /// Give a scenario number that an earlier input already uses a new
    /// number (renaming its `S-T` sequences); without it a shared number
    /// is the same place, and a sequence name in two inputs is an error.
    #[arg(long)]
    pub(crate) renumber_scenarios: bool,
    /// The merged dataset's name.
    #[arg(long)]
    pub(crate) name: Option<String>,
}

/// Opens the dataset passed as `flag`, saying so when it is a file.
pub(crate) fn open(path: &Path, flag: &str) -> Result<Dataset> {
    if path.is_file() {
        bail!(
            "{flag} {} is a file; {flag} takes a dataset folder (with manifest.toml)",
            path.display()
        );
    }
    Dataset::open(path).with_context(|| format!("opening {flag} {}", path.display()))
}

/// Checks that `path`, given as `flag`, is not a file or a dataset
/// folder where `what` (a run folder, a map folder) is meant.
pub(crate) fn expect_folder(path: &Path, flag: &str, what: &str) -> Result<()> {
    if path.is_file() {
        bail!("{flag} {} is a file; {flag} takes {what}", path.display());
    }
    if path.join("manifest.toml").is_file() {
        bail!(
            "{flag} {} is a dataset folder; {flag} takes {what} (a dataset goes to --dataset)",
            path.display()
        );
    }
    Ok(())
}

pub(crate) fn check_cmd(a: &CheckArgs) -> Result<()> {
    let ds = open(&a.dataset, "the dataset")?;
    let opts = CheckOptions {
        radius_m: a.radius_m,
        max_speed_mps: a.max_speed_mps,
        ..Default::default()
    };
    let report = check(&ds, opts);
    let m = ds.manifest();
    crate::emit(format_args!(
        "dataset {} ({}): {} sequences, sensor `{}`",
        ds.root().display(),
        m.name,
        m.sequences.len(),
        m.sensor.name
    ))?;
    crate::emit_text(format_args!("{}", report.table()))?;
    for n in &report.notes {
        crate::emit(format_args!("note: {n}"))?;
    }
    for p in &report.problems {
        eprintln!("problem: {p}");
    }
    if !report.ok() {
        bail!(
            "{}: {} problem{}; the first: {}",
            ds.root().display(),
            report.problems.len(),
            if report.problems.len() == 1 { "" } else { "s" },
            report.problems[0]
        );
    }
    crate::emit(format_args!(
        "ok: every rule of the format and the protocol holds"
    ))?;
    Ok(())
}

pub(crate) fn merge_cmd(a: &MergeArgs) -> Result<()> {
    let inputs = a
        .inputs
        .iter()
        .map(|p| open(p, "an input"))
        .collect::<Result<Vec<_>>>()?;
    let opts = MergeOptions {
        renumber_scenarios: a.renumber_scenarios,
        name: a.name.clone(),
    };
    let merged = merge(&a.out, &inputs, &opts)
        .with_context(|| format!("merging into {}", a.out.display()))?;
    for (dir, old, new) in &merged.renumbered {
        crate::emit(format_args!(
            "{}: scenario {old} is now {new}",
            dir.display()
        ))?;
    }
    for (dir, old, new) in &merged.renamed {
        crate::emit(format_args!(
            "{}: sequence {old} is now {new}",
            dir.display()
        ))?;
    }
    for s in &merged.shared_scenarios {
        crate::emit(format_args!(
            "scenario {s} holds sequences of several inputs (the same place)"
        ))?;
    }
    for n in &merged.notes {
        crate::emit(format_args!("note: {n}"))?;
    }
    let m = merged.dataset.manifest();
    crate::emit(format_args!(
        "wrote {}: {} sequences ({}), {} scans; train: [{}], validation: [{}], reverse: [{}], train-only scenarios: {:?}",
        a.out.display(),
        m.sequences.len(),
        m.sequences
            .iter()
            .map(|s| s.name.as_str())
            .collect::<Vec<_>>()
            .join(", "),
        m.sequences.iter().map(|s| s.scans).sum::<usize>(),
        m.train.join(", "),
        m.validation.join(", "),
        m.reverse.join(", "),
        m.train_only_scenarios
    ))?;
    Ok(())
}

/// `tdfa dataset alignment`: per sequence, how far the newest frame's
/// static points land from where the poses put them in the window's
/// oldest frame, unaligned, aligned and by the true translation alone.
pub(crate) fn alignment_cmd(a: &AlignmentArgs) -> Result<()> {
    let ds = open(&a.dataset, "the dataset")?;
    // Untrained weights: the check runs the front end and the alignment.
    let net = crate::bench::frozen_net(crate::train::model_config(&a.config)?)?;
    let names: Vec<String> = if a.sequences.is_empty() {
        ds.manifest()
            .sequences
            .iter()
            .map(|s| s.name.clone())
            .collect()
    } else {
        a.sequences.clone()
    };
    let text = |r: &tdfa::alignment::Residuals, cell: f64| {
        format!(
            "{:.2} / {:.2} m ({:.2} / {:.2} cells)",
            r.median_m,
            r.p95_m,
            r.median_m / cell,
            r.p95_m / cell
        )
    };
    for (index, name) in names.iter().enumerate() {
        let seq = ds.read_sequence(name)?;
        let check = tdfa::alignment::alignment_check(&net, &seq, index, a.seed)
            .with_context(|| format!("sequence {name}"))?;
        if a.json {
            crate::emit(serde_json::to_string(&check)?)?;
            continue;
        }
        let cell = check.cell_m[0].min(check.cell_m[1]);
        crate::emit(format_args!(
            "{name}: {} windows ({} skipped), the oldest frame {} scans back; residual median / p95",
            check.all.aligned.windows, check.skipped, check.lag
        ))?;
        for (label, p) in [("all", &check.all), ("turning", &check.turning)] {
            if p.aligned.windows == 0 {
                continue;
            }
            crate::emit(format_args!(
                "  {label} ({} windows): unaligned {}, aligned {}, true translation {}",
                p.aligned.windows,
                text(&p.unaligned, cell),
                text(&p.aligned, cell),
                text(&p.true_translation, cell)
            ))?;
        }
    }
    Ok(())
}
