//! `tdfa inspect`: where a trained checkpoint's deformable attention
//! samples, against where it started.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use serde::Serialize;
use tdfa::candle::Device;
use tdfa::stpdfa::{PointDrift, sampling_drift};

use crate::bench::median;
use crate::train::{RUN_FOLDER, read_log};

/// What `tdfa inspect` takes.
#[derive(clap::Args)]
pub(crate) struct InspectArgs {
    /// The run folder with the checkpoint.
    #[arg(long)]
    pub(crate) run: PathBuf,
    /// The checkpoint: best or latest (or a name `tdfa whiten` saved).
    #[arg(long, default_value = "latest")]
    pub(crate) checkpoint: String,
    /// One JSON object (every layer's points with it) instead of a table.
    #[arg(long)]
    pub(crate) json: bool,
}

/// One attention layer's points, summed up, and the points.
#[derive(Debug, Serialize)]
struct LayerSummary {
    /// The layer's variables' prefix, e.g. `stpdfa.dfa0.attention`.
    layer: String,
    /// The bias's move from the initial ring, cells of the layer's level.
    drift_median: f32,
    drift_max: f32,
    /// The mean of the points' moves `(row, column)`: the shift common
    /// to every point, what a travel between the frames would need.
    mean_shift: [f32; 2],
    /// Each point's offsets-weight norm ([`PointDrift::query_gain`]).
    query_gain_median: f32,
    query_gain_max: f32,
    /// Every point, `head * points + point`.
    points: Vec<PointDrift>,
}

/// The learning rates of `train.jsonl`'s steps up to the checkpoint's.
#[derive(Debug, Serialize)]
struct LrSum {
    /// The sum of `lr` over the step records `1..=step`.
    sum: f64,
    /// How many step records it summed.
    steps: usize,
    /// Lines that were not a JSON record (a killed run's half line),
    /// skipped.
    skipped_lines: usize,
}

#[derive(Debug, Serialize)]
struct Report {
    checkpoint: String,
    run: PathBuf,
    step: usize,
    heads: usize,
    points: usize,
    /// How far the fresh ring reaches, cells.
    initial_reach: f64,
    layers: Vec<LayerSummary>,
    /// Over every layer's points.
    drift_median: f32,
    drift_max: f32,
    query_gain_median: f32,
    query_gain_max: f32,
    /// Absent without the run's `train.jsonl`.
    lr_sum: Option<LrSum>,
}

fn med(v: impl Iterator<Item = f32>) -> f32 {
    median(v.map(f64::from).collect()) as f32
}

fn max(v: impl Iterator<Item = f32>) -> f32 {
    v.fold(0.0, f32::max)
}

fn summarise(layer: String, points: Vec<PointDrift>) -> LayerSummary {
    let n = points.len().max(1) as f32;
    let shift = |i: usize| points.iter().map(|p| p.bias[i] - p.initial[i]).sum::<f32>() / n;
    LayerSummary {
        drift_median: med(points.iter().map(|p| p.drift)),
        drift_max: max(points.iter().map(|p| p.drift)),
        mean_shift: [shift(0), shift(1)],
        query_gain_median: med(points.iter().map(|p| p.query_gain)),
        query_gain_max: max(points.iter().map(|p| p.query_gain)),
        layer,
        points,
    }
}

/// The sum of the step records' `lr` in `path` up to `step`; `None` when
/// the file is absent.
fn lr_sum(path: &Path, step: usize) -> Result<Option<LrSum>> {
    let Some(text) = read_log(path)? else {
        return Ok(None);
    };
    let mut out = LrSum {
        sum: 0.0,
        steps: 0,
        skipped_lines: 0,
    };
    for (i, line) in text.lines().enumerate() {
        let Ok(record) = serde_json::from_str::<serde_json::Value>(line) else {
            out.skipped_lines += 1;
            continue;
        };
        if record.get("kind").and_then(|k| k.as_str()) != Some("step") {
            continue;
        }
        let s = record.get("step").and_then(|s| s.as_u64());
        let lr = record.get("lr").and_then(|l| l.as_f64());
        let (Some(s), Some(lr)) = (s, lr) else {
            bail!(
                "{} line {}: a step record without `step` or `lr`",
                path.display(),
                i + 1
            );
        };
        if s as usize <= step {
            out.sum += lr;
            out.steps += 1;
        }
    }
    Ok(Some(out))
}

pub(crate) fn inspect(a: &InspectArgs) -> Result<()> {
    let name = a.checkpoint.as_str();
    crate::dataset::expect_folder(&a.run, "--run", RUN_FOLDER)?;
    let loaded = tdfa::checkpoint::load(&a.run, name, &Device::Cpu)
        .with_context(|| format!("reading checkpoint `{name}` of {}", a.run.display()))?;
    let cfg = loaded
        .config()
        .with_context(|| format!("the config of checkpoint `{name}` of {}", a.run.display()))?;
    let s = &cfg.stpdfa;
    let mut biases: Vec<&String> = loaded
        .weights
        .keys()
        .filter(|k| k.ends_with(".attention.offsets.bias"))
        .collect();
    biases.sort();
    if biases.is_empty() {
        bail!(
            "checkpoint `{name}` of {} has no deformable attention ({})",
            a.run.display(),
            if cfg.peer().is_some() {
                "a peer's network".to_string()
            } else {
                format!("TDFANet with deformable = {}", s.deformable)
            }
        );
    }
    let mut layers = Vec::with_capacity(biases.len());
    for bias_name in biases {
        let prefix = bias_name.trim_end_matches(".offsets.bias");
        let weight_name = format!("{prefix}.offsets.weight");
        let weight = loaded.weights.get(&weight_name).with_context(|| {
            format!("checkpoint `{name}` has `{bias_name}` but no `{weight_name}`")
        })?;
        let points = sampling_drift(weight, &loaded.weights[bias_name], s)
            .with_context(|| format!("`{prefix}` of checkpoint `{name}`"))?;
        layers.push(summarise(prefix.to_string(), points));
    }
    let all = || layers.iter().flat_map(|l| l.points.iter());
    let report = Report {
        checkpoint: name.to_string(),
        run: a.run.clone(),
        step: loaded.meta.step,
        heads: s.heads,
        points: s.points,
        initial_reach: s.initial_reach(),
        drift_median: med(all().map(|p| p.drift)),
        drift_max: max(all().map(|p| p.drift)),
        query_gain_median: med(all().map(|p| p.query_gain)),
        query_gain_max: max(all().map(|p| p.query_gain)),
        lr_sum: lr_sum(&a.run.join("train.jsonl"), loaded.meta.step)?,
        layers,
    };
    if a.json {
        return crate::emit(serde_json::to_string(&report)?);
    }
    print_table(&report)
}

fn print_table(r: &Report) -> Result<()> {
    crate::emit(format_args!(
        "checkpoint `{}` of {} (step {}): {} heads x {} points a layer, the fresh ring {} cells out",
        r.checkpoint,
        r.run.display(),
        r.step,
        r.heads,
        r.points,
        r.initial_reach
    ))?;
    crate::emit(
        "the sampling offsets against their initialisation, cells of each layer's level:\n\
         | layer | bias drift, median | max | mean shift (row, column) | query gain, median | max |\n\
         |---|---|---|---|---|---|",
    )?;
    for l in &r.layers {
        crate::emit(format_args!(
            "| {} | {:.3} | {:.3} | ({:+.3}, {:+.3}) | {:.3} | {:.3} |",
            l.layer,
            l.drift_median,
            l.drift_max,
            l.mean_shift[0],
            l.mean_shift[1],
            l.query_gain_median,
            l.query_gain_max
        ))?;
    }
    crate::emit(format_args!(
        "| all {} points | {:.3} | {:.3} | | {:.3} | {:.3} |",
        r.layers.iter().map(|l| l.points.len()).sum::<usize>(),
        r.drift_median,
        r.drift_max,
        r.query_gain_median,
        r.query_gain_max
    ))?;
    crate::emit(
        "(query gain: the norm of a point's two offsets-weight rows, its rms move for a query of unit rms per channel)",
    )?;
    match &r.lr_sum {
        Some(l) => {
            crate::emit(format_args!(
                "train.jsonl's learning rates summed over its {} step records up to step {}: {:.3} (an Adam step moves a variable by about its learning rate at most, up to 3.2 times that only under very sparse gradients, Kingma and Ba sec. 2.1: about the most a bias could have moved, in cells, at the run's --lr){}",
                l.steps,
                r.step,
                l.sum,
                if l.skipped_lines > 0 {
                    format!("; {} lines not a record skipped", l.skipped_lines)
                } else {
                    String::new()
                }
            ))?;
        }
        None => crate::emit("no train.jsonl in the run folder: no learning-rate sum")?,
    }
    Ok(())
}
