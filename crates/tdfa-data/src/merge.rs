//! `tdfa dataset merge`: datasets converted separately made into one. The
//! sequences' files are copied as they are (each atomically, checked
//! first), the roles carried over, and the manifest written last.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use crate::dataset::{Dataset, check_scan_count};
use crate::error::{Error, Result};
use crate::fsutil::copy_atomic;
use crate::manifest::{MANIFEST_VERSION, Manifest};

/// How [`merge`] treats inputs that share a scenario number.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct MergeOptions {
    /// Give a scenario number that an earlier input already uses a new,
    /// unused number (and rename its `S-T` sequences). Off: a shared
    /// number means the same place (another traversal of it), and a
    /// sequence name in two inputs is an error.
    pub renumber_scenarios: bool,
    /// The merged dataset's name (default: the inputs' names joined).
    pub name: Option<String>,
}

/// What [`merge`] did besides copying.
#[derive(Debug, Clone)]
pub struct Merged {
    /// The merged dataset.
    pub dataset: Dataset,
    /// (input folder, old scenario, new scenario) for each renumbering.
    pub renumbered: Vec<(PathBuf, u32, u32)>,
    /// (input folder, old name, new name) for each renamed sequence.
    pub renamed: Vec<(PathBuf, String, String)>,
    /// Scenarios that hold sequences of more than one input.
    pub shared_scenarios: Vec<u32>,
    /// What a user should know (e.g. a differing nominal frame rate).
    pub notes: Vec<String>,
}

/// Merges `inputs` into a new dataset at `out`, which must not exist or
/// be an empty folder. The inputs must have one sensor. Roles (train,
/// validation, train-only scenarios) follow their sequences.
pub fn merge(out: &Path, inputs: &[Dataset], opts: &MergeOptions) -> Result<Merged> {
    let Some(first) = inputs.first() else {
        return Err(Error::invalid("nothing to merge"));
    };
    if out.exists() {
        let empty = std::fs::read_dir(out)
            .map_err(|e| Error::io(out, e))?
            .next()
            .is_none();
        if !empty {
            return Err(Error::invalid(format!(
                "{} exists and is not empty: merge writes a new dataset",
                out.display()
            )));
        }
    }
    let sensor = &first.manifest().sensor;
    let mut notes = Vec::new();
    for ds in &inputs[1..] {
        if &ds.manifest().sensor != sensor {
            return Err(Error::invalid(format!(
                "{}: sensor {:?} differs from {}'s {:?}; a dataset has one sensor",
                ds.root().display(),
                ds.manifest().sensor,
                first.root().display(),
                sensor
            )));
        }
        let rate = ds.manifest().frame_rate_hz;
        if rate != first.manifest().frame_rate_hz {
            notes.push(format!(
                "{}: nominal frame rate {rate} Hz, the merged dataset keeps {}'s {} Hz (scans carry their own times)",
                ds.root().display(),
                first.root().display(),
                first.manifest().frame_rate_hz
            ));
        }
    }
    let mut manifest = Manifest {
        format_version: MANIFEST_VERSION,
        name: opts.name.clone().unwrap_or_else(|| {
            inputs
                .iter()
                .map(|d| d.manifest().name.as_str())
                .collect::<Vec<_>>()
                .join(" + ")
        }),
        frame_rate_hz: first.manifest().frame_rate_hz,
        train: vec![],
        train_only_scenarios: vec![],
        validation: vec![],
        reverse: vec![],
        sensor: sensor.clone(),
        sequences: vec![],
    };
    let mut used: BTreeSet<u32> = BTreeSet::new();
    let mut owner: BTreeMap<String, PathBuf> = BTreeMap::new();
    let mut from_inputs: BTreeMap<u32, BTreeSet<usize>> = BTreeMap::new();
    let (mut renumbered, mut renamed) = (Vec::new(), Vec::new());
    let mut copies: Vec<(PathBuf, PathBuf)> = Vec::new();
    for (k, ds) in inputs.iter().enumerate() {
        let m = ds.manifest();
        let mine: BTreeSet<u32> = m.sequences.iter().map(|s| s.scenario).collect();
        let mut map: BTreeMap<u32, u32> = BTreeMap::new();
        for &s in &mine {
            let new = if opts.renumber_scenarios && used.contains(&s) {
                let n = (1..)
                    .find(|n| {
                        !used.contains(n) && !mine.contains(n) && !map.values().any(|v| v == n)
                    })
                    .unwrap_or(s);
                renumbered.push((ds.root().to_path_buf(), s, n));
                n
            } else {
                s
            };
            map.insert(s, new);
        }
        let new_name = |name: &str, scenario: u32| -> String {
            let new = map.get(&scenario).copied().unwrap_or(scenario);
            match name.split_once('-') {
                Some((s, t)) if new != scenario && s == scenario.to_string() => {
                    format!("{new}-{t}")
                }
                _ => name.to_string(),
            }
        };
        for s in &m.sequences {
            let name = new_name(&s.name, s.scenario);
            if let Some(other) = owner.get(&name) {
                return Err(Error::invalid(format!(
                    "sequence `{name}` is in both {} and {}{}",
                    other.display(),
                    ds.root().display(),
                    if opts.renumber_scenarios {
                        ""
                    } else {
                        " (--renumber-scenarios gives the later input's clashing scenarios new numbers)"
                    }
                )));
            }
            owner.insert(name.clone(), ds.root().to_path_buf());
            if name != s.name {
                renamed.push((ds.root().to_path_buf(), s.name.clone(), name.clone()));
            }
            let scenario = map.get(&s.scenario).copied().unwrap_or(s.scenario);
            from_inputs.entry(scenario).or_default().insert(k);
            let mut info = s.clone();
            info.name = name.clone();
            info.scenario = scenario;
            if m.train.contains(&s.name) {
                manifest.train.push(name.clone());
            }
            if m.is_validation(&s.name) {
                manifest.validation.push(name.clone());
            }
            if m.is_reverse(&s.name) {
                manifest.reverse.push(name.clone());
            }
            let src = ds.root().join("sequences").join(&s.name);
            let dst = out.join("sequences").join(&name);
            // The scan file's header and index, before anything is copied
            // (the commit checks the copies again).
            check_scan_count(&src, s)?;
            copies.push((src.join("scans.bin"), dst.join("scans.bin")));
            copies.push((src.join("poses.csv"), dst.join("poses.csv")));
            if s.ego_velocity {
                copies.push((src.join("ego_velocity.csv"), dst.join("ego_velocity.csv")));
            }
            manifest.sequences.push(info);
        }
        for t in &m.train_only_scenarios {
            let t = map.get(t).copied().unwrap_or(*t);
            if !manifest.train_only_scenarios.contains(&t) {
                manifest.train_only_scenarios.push(t);
            }
        }
        used.extend(map.values().copied());
    }
    manifest.validate(&out.join("manifest.toml"))?;
    for (src, dst) in &copies {
        copy_atomic(src, dst)?;
    }
    let dataset = Dataset::commit(out, manifest)?;
    let shared_scenarios = from_inputs
        .into_iter()
        .filter(|(_, k)| k.len() > 1)
        .map(|(s, _)| s)
        .collect();
    Ok(Merged {
        dataset,
        renumbered,
        renamed,
        shared_scenarios,
        notes,
    })
}
