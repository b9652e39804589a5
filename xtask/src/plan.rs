//! `cargo xtask convert --plan FILE.toml`: a recording set (several
//! traversals of several places) described in one file, converted into
//! one dataset with its roles.
//!
//! ```toml
//! name = "campus"                 # the dataset's name
//! out = "campus-dataset"          # optional; --out wins
//! train = ["1-1"]                 # the manifest's roles
//! train_only_scenarios = []
//! validation = ["2-2"]
//! reverse = ["1-3"]               # reversed traversals: their own column
//!
//! [sensor]                        # optional: replaces the format's (or the guess)
//! azimuth_fov_deg = 100.0
//!
//! [defaults]                      # optional: any sequence key but name and input
//! from = "pcd-dir"
//! poses_format = "tum"
//!
//! [[sequence]]
//! name = "1-1"                    # scenario-traversal
//! input = "place1/run1/radar"     # relative to the plan's folder
//! poses = "place1/run1/poses.txt"
//! ```
//!
//! A sequence's keys are the flags of a one-sequence conversion without
//! the dashes (`from`, `input`, `topic`, `time_topic`, `pose_topic`,
//! `doppler_field`, `rcs_field`, `poses`, `poses_format`, `times`,
//! `rate_hz`); they win over `[defaults]`, which win over the same flags
//! on the command line. Every error names the plan file and the line.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use serde::Deserialize;
use toml::Spanned;

use crate::convert::{From, Job, SensorArgs, SeqOptions, Spec};

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct PlanFile {
    name: Option<String>,
    out: Option<PathBuf>,
    #[serde(default)]
    train: Vec<String>,
    #[serde(default)]
    train_only_scenarios: Vec<u32>,
    #[serde(default)]
    validation: Vec<String>,
    #[serde(default)]
    reverse: Vec<String>,
    #[serde(default)]
    sensor: SensorArgs,
    #[serde(default)]
    defaults: Option<Spanned<toml::Table>>,
    #[serde(default)]
    sequence: Vec<Spanned<toml::Table>>,
}

/// The 1-based line of a byte offset.
fn line_of(text: &str, at: usize) -> usize {
    text.as_bytes()[..at.min(text.len())]
        .iter()
        .filter(|&&b| b == b'\n')
        .count()
        + 1
}

/// A table's `from` and the rest as sequence options.
fn options_of(table: &toml::Table) -> Result<(Option<From>, SeqOptions)> {
    let mut rest = table.clone();
    let from = match rest.remove("from") {
        None => None,
        Some(v) => Some(From::deserialize(v).context("`from`")?),
    };
    let options = SeqOptions::deserialize(toml::Value::Table(rest))?;
    Ok((from, options))
}

/// Reads a plan; paths in it are relative to its folder. `sensor` and
/// `options` are the command line's flags: `sensor` replaces the plan's
/// `[sensor]` fields it sets, `options` are the defaults under the plan's.
pub(crate) fn read(path: &Path, sensor: &SensorArgs, options: &SeqOptions) -> Result<Job> {
    let file = path.display();
    if path.is_dir() {
        bail!("--plan {file} is a folder; it takes a plan file (TOML)");
    }
    let text = std::fs::read_to_string(path).with_context(|| format!("--plan {file}"))?;
    // toml's message names the line and column.
    let plan: PlanFile = toml::from_str(&text)
        .map_err(|e| anyhow::anyhow!("{file}: {}", e.to_string().replace('\n', " ")))?;
    let base = path.parent().unwrap_or(Path::new("."));
    let resolve = |p: &Path| -> PathBuf {
        if p.is_absolute() {
            p.to_path_buf()
        } else {
            base.join(p)
        }
    };
    let (default_from, defaults) = match &plan.defaults {
        None => (None, SeqOptions::default()),
        Some(t) => options_of(t.get_ref()).map_err(|e| {
            anyhow::anyhow!(
                "{file}: line {}: [defaults]: {e:#}",
                line_of(&text, t.span().start)
            )
        })?,
    };
    let defaults = defaults.or(options);
    if plan.sequence.is_empty() {
        bail!("{file}: no [[sequence]]: the plan lists nothing to convert");
    }
    let mut specs: Vec<(Spec, String)> = Vec::new();
    for entry in &plan.sequence {
        let line = line_of(&text, entry.span().start);
        let at = format!("{file}: line {line}");
        let mut table = entry.get_ref().clone();
        let name = match table.remove("name") {
            Some(toml::Value::String(s)) => s,
            Some(_) => bail!("{at}: `name` must be a string like \"1-2\""),
            None => bail!("{at}: a [[sequence]] without `name`"),
        };
        let at = format!("{at}: sequence {name}");
        crate::convert::scenario_traversal(&name).map_err(|e| anyhow::anyhow!("{at}: {e:#}"))?;
        if let Some((_, other)) = specs.iter().find(|(s, _)| s.name == name) {
            bail!("{at}: the name is taken already ({other})");
        }
        let input = match table.remove("input") {
            Some(toml::Value::String(s)) => resolve(Path::new(&s)),
            Some(_) => bail!("{at}: `input` must be a path string"),
            None => bail!("{at}: no `input`"),
        };
        let (from, options) = options_of(&table).map_err(|e| anyhow::anyhow!("{at}: {e:#}"))?;
        let Some(from) = from.or(default_from) else {
            bail!("{at}: no `from` (here or in [defaults])");
        };
        let mut options = options.or(&defaults);
        options.resolve(resolve);
        if !input.exists() {
            bail!("{at}: input {} does not exist", input.display());
        }
        for (key, p) in [("poses", &options.poses), ("times", &options.times)] {
            if let Some(p) = p
                && !p.is_file()
            {
                bail!("{at}: {key} file {} does not exist", p.display());
            }
        }
        specs.push((
            Spec {
                name,
                from,
                input,
                options,
            },
            at,
        ));
    }
    let sensor_all = sensor.clone().or(plan.sensor);
    let name = plan.name.unwrap_or_else(|| {
        path.file_stem()
            .map_or("plan".into(), |s| s.to_string_lossy().into_owned())
    });
    Ok(Job {
        specs,
        name,
        out: plan.out.as_deref().map(resolve),
        train: plan.train,
        train_only_scenarios: plan.train_only_scenarios,
        validation: plan.validation,
        reverse: plan.reverse,
        sensor: sensor_all,
        source: path.to_path_buf(),
    })
}
