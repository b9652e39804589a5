//! `tdfa dataset check`: a dataset read whole and checked against every
//! rule of `docs/dataset-format.md` and of the protocol, with the counts a
//! user needs before training: per sequence its role, scans, time span,
//! path length, windows and how many of its queries have a database scan
//! within the positive radius.

use std::collections::BTreeMap;

use crate::dataset::{Dataset, Sequence};
use crate::manifest::SequenceInfo;
use crate::split::{Radii, SequencePoses, Split, database_of, split_sets};
use crate::window::{WindowConfig, windows};

/// What [`check`] checks against.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CheckOptions {
    /// A query counts when a database scan lies within this distance (m).
    pub radius_m: f64,
    /// A step between consecutive poses faster than this (m/s) is a jump
    /// in the trajectory, not driving.
    pub max_speed_mps: f64,
    /// A scan's pose must carry its time to within this (s).
    pub pose_time_tolerance_secs: f64,
    /// The windows the model is built on.
    pub window: WindowConfig,
}

impl Default for CheckOptions {
    fn default() -> Self {
        Self {
            radius_m: 5.0,
            max_speed_mps: 100.0,
            pose_time_tolerance_secs: 1e-3,
            window: WindowConfig::default(),
        }
    }
}

/// The checked figures of one sequence.
#[derive(Debug, Clone, PartialEq)]
pub struct SequenceCheck {
    /// Its name.
    pub name: String,
    /// Its scenario.
    pub scenario: u32,
    /// What the protocol does with it: `train`, `database`, `test query`,
    /// `validation query`, `reverse query`, `train-only` (comma-joined
    /// where several hold).
    pub role: String,
    /// Scans.
    pub scans: usize,
    /// Mean points a scan.
    pub mean_points: f64,
    /// First and last scan time (s).
    pub time_span_secs: [f64; 2],
    /// Length of the path through its poses (m).
    pub path_m: f64,
    /// Complete K-scan windows (never across a gap).
    pub windows: usize,
    /// For a query sequence: (queries with a database scan within the
    /// radius, all its scans).
    pub queries: Option<(usize, usize)>,
}

/// The result of [`check`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CheckReport {
    /// One entry a sequence that could be read, in manifest order.
    pub sequences: Vec<SequenceCheck>,
    /// What breaks the format or the protocol; the dataset fails when any.
    pub problems: Vec<String>,
    /// What a user should know but that breaks nothing.
    pub notes: Vec<String>,
}

impl CheckReport {
    /// Whether nothing is wrong.
    pub fn ok(&self) -> bool {
        self.problems.is_empty()
    }

    /// The per-sequence table as markdown.
    pub fn table(&self) -> String {
        let mut out = String::from(
            "| sequence | role | scans | points/scan | time (s) | span (s) | path (m) | windows | queries within radius |\n|---|---|---:|---:|---|---:|---:|---:|---:|\n",
        );
        for s in &self.sequences {
            let queries = s
                .queries
                .map_or("-".to_string(), |(hit, all)| format!("{hit} of {all}"));
            out.push_str(&format!(
                "| {} | {} | {} | {:.0} | {:.2}-{:.2} | {:.1} | {:.0} | {} | {} |\n",
                s.name,
                s.role,
                s.scans,
                s.mean_points,
                s.time_span_secs[0],
                s.time_span_secs[1],
                s.time_span_secs[1] - s.time_span_secs[0],
                s.path_m,
                s.windows,
                queries
            ));
        }
        out
    }
}

/// Reads every sequence of `ds` (every rule of the format: a sequence
/// that breaks one is a problem naming the file and offset, and the
/// others are still checked) and checks the protocol: times increase,
/// poses carry the scans' times and move no faster than
/// `max_speed_mps`; every sequence has a complete window; every queried
/// scenario has a database and at least one later traversal; every
/// query sequence has a query within the radius of its database;
/// train-only scenarios exist; validation sequences are queries, not
/// databases.
pub fn check(ds: &Dataset, opts: CheckOptions) -> CheckReport {
    let m = ds.manifest();
    let mut report = CheckReport::default();
    let mut read: Vec<Option<Sequence>> = Vec::with_capacity(m.sequences.len());
    for s in &m.sequences {
        match ds.read_sequence(&s.name) {
            Ok(seq) => read.push(Some(seq)),
            Err(e) => {
                report.problems.push(format!("sequence {}: {e}", s.name));
                read.push(None);
            }
        }
    }
    let infos: Vec<&SequenceInfo> = m.sequences.iter().collect();
    let database_of = |scenario: u32| database_of(&infos, scenario);
    // Each query sequence's set as the protocol builds it (test sets and
    // the validation split), over the sequences that could be read:
    // name -> (queries with a database scan within the radius, all).
    let views: Vec<SequencePoses<'_>> = read.iter().flatten().map(Sequence::poses_view).collect();
    let radii = Radii {
        positive_m: opts.radius_m,
        ..Radii::default()
    };
    let mut sets = split_sets(&views, &m.train_only_scenarios, m.test_split(), radii);
    let test_queries = sets
        .iter()
        .find(|s| s.name == crate::ALL_SET)
        .map_or(0, |all| all.queries.len());
    if !m.validation.is_empty() {
        sets.extend(split_sets(
            &views,
            &m.train_only_scenarios,
            Split::Validation(&m.validation),
            radii,
        ));
    }
    // A forward test set whose queries mostly face the other way is a
    // reversed traversal that `reverse` does not list: it would drag
    // "All" down with a set no forward radar can match.
    for set in sets.iter().filter(|s| !s.is_pool()) {
        let against = set.queries.iter().filter(|q| !q.same_direction).count();
        if !set.queries.is_empty() && 2 * against > set.queries.len() {
            report.notes.push(format!(
                "sequence {}: {} of its {} queries face the other way from their database; if it is a reversed traversal, list it in `reverse` (scored in its own column, never in \"All\")",
                set.name,
                against,
                set.queries.len()
            ));
        }
    }
    let counts: BTreeMap<String, (usize, usize)> = sets
        .iter()
        .filter(|s| !s.is_pool())
        .map(|s| {
            (
                s.name.clone(),
                (s.queries.len(), s.queries.len() + s.left_out),
            )
        })
        .collect();
    for &t in &m.train_only_scenarios {
        if !m.sequences.iter().any(|s| s.scenario == t) {
            report.problems.push(format!(
                "train_only_scenarios lists scenario {t}, which has no sequence"
            ));
        }
    }
    if m.train.is_empty() {
        report
            .notes
            .push("the manifest names no training sequence: `tdfa train` will refuse it".into());
    }
    if m.validation.is_empty() {
        report.notes.push(
            "no validation split: training picks its best checkpoint on the test queries".into(),
        );
    }
    for (i, info) in m.sequences.iter().enumerate() {
        let train_only = m.train_only_scenarios.contains(&info.scenario);
        let db = database_of(info.scenario);
        let is_db = db == Some(i);
        let validation = m.is_validation(&info.name);
        let later = m
            .sequences
            .iter()
            .filter(|s| s.scenario == info.scenario)
            .count()
            > 1;
        let mut roles = Vec::new();
        if m.train.contains(&info.name) {
            roles.push("train");
        }
        if train_only && !validation {
            roles.push("train-only");
        } else if is_db {
            roles.push("database");
        } else if validation {
            roles.push("validation query");
        } else if m.is_reverse(&info.name) {
            roles.push("reverse query");
        } else {
            roles.push("test query");
        }
        if validation && is_db {
            report.problems.push(format!(
                "validation lists {}, the database (earliest traversal) of scenario {}: a database has no queries",
                info.name, info.scenario
            ));
        }
        if is_db && !later && !train_only && !m.train.contains(&info.name) {
            report.problems.push(format!(
                "scenario {} has one traversal ({}): it has no query to score against its database, or no database for its queries; add its other traversals, or list it in train_only_scenarios",
                info.scenario, info.name
            ));
        }
        let Some(seq) = &read[i] else { continue };
        let t: Vec<f64> = seq.scans.iter().map(|s| s.timestamp_secs()).collect();
        if let Some(k) = (1..t.len()).find(|&k| t[k] <= t[k - 1]) {
            report.problems.push(format!(
                "sequence {}: scan {k} at {} s is not after scan {} at {} s",
                info.name,
                t[k],
                k - 1,
                t[k - 1]
            ));
        }
        if let Some(k) = (0..t.len())
            .find(|&k| (seq.poses[k].timestamp_secs - t[k]).abs() > opts.pose_time_tolerance_secs)
        {
            report.problems.push(format!(
                "sequence {}: scan {k} is at {} s, its pose at {} s",
                info.name, t[k], seq.poses[k].timestamp_secs
            ));
        }
        let mut path = 0.0;
        let mut jump = None;
        for k in 1..seq.poses.len() {
            let (a, b) = (&seq.poses[k - 1], &seq.poses[k]);
            let d = (0..3)
                .map(|j| (b.position[j] - a.position[j]).powi(2))
                .sum::<f64>()
                .sqrt();
            let dt = b.timestamp_secs - a.timestamp_secs;
            if jump.is_none() && d > opts.max_speed_mps * dt.max(0.0) + 1e-9 && d > 0.0 {
                jump = Some((k, d, dt));
            }
            path += d;
        }
        if let Some((k, d, dt)) = jump {
            report.problems.push(format!(
                "sequence {}: the pose jumps {d:.1} m in {dt:.3} s at scan {k} (over {} m/s): the trajectory is not continuous",
                info.name, opts.max_speed_mps
            ));
        }
        let windows = windows(&t, opts.window).len();
        if windows == 0 && !seq.scans.is_empty() {
            report.problems.push(format!(
                "sequence {}: no complete {}-scan window (consecutive scans more than {} s apart)",
                info.name, opts.window.frames, opts.window.max_gap_secs
            ));
        }
        let queries = counts.get(&info.name).copied();
        if let (Some((0, all)), Some(d)) = (queries, db) {
            report.problems.push(format!(
                "sequence {}: none of its {all} scans has a database scan ({}) within {} m: the traversals do not overlap, or their poses are in different frames",
                info.name, m.sequences[d].name, opts.radius_m
            ));
        }
        let points: usize = seq.scans.iter().map(|s| s.len()).sum();
        report.sequences.push(SequenceCheck {
            name: info.name.clone(),
            scenario: info.scenario,
            role: roles.join(", "),
            scans: seq.scans.len(),
            mean_points: points as f64 / seq.scans.len().max(1) as f64,
            time_span_secs: [
                t.first().copied().unwrap_or(0.0),
                t.last().copied().unwrap_or(0.0),
            ],
            path_m: path,
            windows,
            queries,
        });
    }
    if test_queries == 0 && report.problems.is_empty() {
        report
            .notes
            .push("no test query: `tdfa eval` will have nothing to score".into());
    }
    report
}
