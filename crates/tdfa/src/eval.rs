//! The evaluation protocol as one plan that every method is scored on:
//! the model ([`crate::Trainer::evaluate_plan`] in training,
//! [`crate::Describer::evaluate`] from a checkpoint), ScanContext
//! ([`scancontext_report`]) and anything that can describe a frame
//! ([`descriptor_report`]) see the same databases and the same queries.

use tdfa_baselines::{ScanContextConfig, ScanContextDatabase};
use tdfa_data::{EvalSet, FrameRef, Radii, Sequence, SequencePoses, Split, split_sets};
use tdfa_radar::RadarScan;
use tdfa_retrieval::{Backend, DescriptorIndex, Exclude, QueryResult, Report, SetReport, evaluate};

use crate::{Error, Result};

/// Recall is reported for N = 1..=`MAX_N`.
pub const MAX_N: usize = 25;

/// The protocol's sets (one per query sequence and "All") on `sequences`,
/// with every `query_stride`-th query of each set kept (1: all); the
/// databases whole.
#[derive(Debug, Clone)]
pub struct EvalPlan {
    /// The sets, "All" last.
    pub sets: Vec<EvalSet>,
    /// The radii it was built with.
    pub radii: Radii,
    /// Every frame some set needs (databases and queries), sorted, once.
    pub frames: Vec<FrameRef>,
}

impl EvalPlan {
    /// The plan for `sequences`, never querying `train_only_scenarios`:
    /// every query sequence is a test set ([`Split::ALL_TESTS`]).
    pub fn new(
        sequences: &[Sequence],
        train_only_scenarios: &[u32],
        radii: Radii,
        query_stride: usize,
    ) -> Self {
        Self::with_split(
            sequences,
            train_only_scenarios,
            Split::ALL_TESTS,
            radii,
            query_stride,
        )
    }

    /// The test sets of a dataset: its train-only scenarios never queried,
    /// its validation split left out.
    pub fn test_sets(
        sequences: &[Sequence],
        manifest: &tdfa_data::Manifest,
        radii: Radii,
        query_stride: usize,
    ) -> Self {
        let split = Split::Test {
            validation: &manifest.validation,
        };
        Self::with_split(
            sequences,
            &manifest.train_only_scenarios,
            split,
            radii,
            query_stride,
        )
    }

    /// The plan of one split of `sequences`: the test sets without the
    /// manifest's validation sequences, or the validation split alone.
    pub fn with_split(
        sequences: &[Sequence],
        train_only_scenarios: &[u32],
        split: Split<'_>,
        radii: Radii,
        query_stride: usize,
    ) -> Self {
        let poses: Vec<SequencePoses<'_>> = sequences.iter().map(Sequence::poses_view).collect();
        let mut sets = split_sets(&poses, train_only_scenarios, split, radii);
        for set in &mut sets {
            set.queries = set
                .queries
                .iter()
                .step_by(query_stride.max(1))
                .cloned()
                .collect();
        }
        let mut frames: Vec<FrameRef> = sets
            .iter()
            .flat_map(|s| {
                s.database
                    .iter()
                    .copied()
                    .chain(s.queries.iter().map(|q| q.frame))
            })
            .collect();
        frames.sort_unstable();
        frames.dedup();
        Self {
            sets,
            radii,
            frames,
        }
    }

    /// Queries over all sets but "All" (each is also in "All").
    pub fn queries(&self) -> usize {
        self.sets
            .iter()
            .filter(|s| s.name != "All")
            .map(|s| s.queries.len())
            .sum()
    }
}

/// Scores descriptors by the plan: `descriptors` holds one row of `dim`
/// per frame of [`EvalPlan::frames`], in that order; each set's database
/// goes into an exact (flat) index and each query takes its top
/// [`MAX_N`].
pub fn descriptor_report(
    title: &str,
    plan: &EvalPlan,
    descriptors: &[f32],
    dim: usize,
) -> Result<Report> {
    if dim == 0 || descriptors.len() != plan.frames.len() * dim {
        return Err(Error::Model(format!(
            "{} descriptor values for {} frames of dimension {dim}",
            descriptors.len(),
            plan.frames.len()
        )));
    }
    let row = |f: &FrameRef| -> Result<&[f32]> {
        let k = plan
            .frames
            .binary_search(f)
            .map_err(|_| Error::Model(format!("frame {f:?} is not in the plan")))?;
        Ok(&descriptors[k * dim..(k + 1) * dim])
    };
    report_by(title, plan, |set| {
        let mut db = Vec::with_capacity(set.database.len() * dim);
        for f in &set.database {
            db.extend_from_slice(row(f)?);
        }
        let index = DescriptorIndex::from_batch(dim, &db, None, Backend::Flat)
            .map_err(|e| Error::Model(format!("descriptor index: {e}")))?;
        set.queries
            .iter()
            .map(|q| {
                let hits = index
                    .search(row(&q.frame)?, MAX_N, Exclude::None)
                    .map_err(|e| Error::Model(format!("search: {e}")))?;
                Ok(hits.iter().map(|n| (n.index, n.distance_sq)).collect())
            })
            .collect()
    })
}

/// The report of a method that, given a set, returns each query's
/// retrieved database entries `(index, distance)`, best first.
fn report_by(
    title: &str,
    plan: &EvalPlan,
    mut retrieve: impl FnMut(&EvalSet) -> Result<Vec<Vec<(usize, f32)>>>,
) -> Result<Report> {
    let mut report = Report {
        title: title.to_string(),
        positive_radius_m: plan.radii.positive_m,
        sets: Vec::new(),
    };
    for set in &plan.sets {
        let results: Vec<QueryResult> = retrieve(set)?
            .into_iter()
            .zip(&set.queries)
            .map(|(retrieved, q)| QueryResult {
                retrieved,
                positives: q.positives.clone(),
                same_direction: q.same_direction,
            })
            .collect();
        report.sets.push(SetReport {
            name: set.name.clone(),
            evaluation: evaluate(&results, set.left_out, MAX_N),
        });
    }
    Ok(report)
}

/// ScanContext by the plan, on `scans[sequence][scan]` (give it the static
/// points, as TDFANet's DPR gives the model, for a like-for-like
/// comparison).
pub fn scancontext_report(
    title: &str,
    plan: &EvalPlan,
    scans: &[Vec<RadarScan>],
    cfg: &ScanContextConfig,
) -> Result<Report> {
    let scan = |f: &FrameRef| -> Result<&RadarScan> {
        scans
            .get(f.sequence)
            .and_then(|s| s.get(f.scan))
            .ok_or_else(|| Error::Model(format!("no scan for frame {f:?}")))
    };
    report_by(title, plan, |set| {
        let db_scans = set
            .database
            .iter()
            .map(scan)
            .collect::<Result<Vec<&RadarScan>>>()?;
        let db = ScanContextDatabase::new(&db_scans, cfg.clone())
            .map_err(|e| Error::Model(format!("ScanContext database: {e}")))?;
        set.queries
            .iter()
            .map(|q| {
                db.query(scan(&q.frame)?, MAX_N)
                    .map_err(|e| Error::Model(format!("ScanContext query: {e}")))
            })
            .collect()
    })
}
