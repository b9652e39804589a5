//! The evaluation protocol as one plan that every method is scored on:
//! the model ([`crate::Trainer::evaluate_plan`] in training,
//! [`crate::Describer::evaluate`] from a checkpoint), ScanContext
//! ([`scancontext_report`]) and anything that can describe a frame
//! ([`descriptor_report`]) see the same databases and the same queries.

use rayon::prelude::*;
use tdfa_baselines::{ScanContextConfig, ScanContextDatabase};
use tdfa_data::{EvalSet, FrameRef, Radii, Sequence, SequencePoses, Split, split_sets};
use tdfa_radar::RadarScan;
use tdfa_retrieval::{Backend, DescriptorIndex, Exclude, QueryResult, Report, SetReport, evaluate};
use tdfa_verify::{Points, Se2, VerifyConfig};

use crate::closure::{
    CORRECT_TRANSLATION_M, CORRECT_YAW_RAD, CalibrationSample, ClosureConfig, ClosureRejection,
    LoopClosure, verify_candidates,
};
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
    /// its validation split left out, its reversed traversals pooled in
    /// their own set ([`tdfa_data::REVERSE_SET`]) and not in "All".
    pub fn test_sets(
        sequences: &[Sequence],
        manifest: &tdfa_data::Manifest,
        radii: Radii,
        query_stride: usize,
    ) -> Self {
        Self::with_split(
            sequences,
            &manifest.train_only_scenarios,
            manifest.test_split(),
            radii,
            query_stride,
        )
    }

    /// The split a tuned setting (the verification's threshold) is
    /// calibrated on, never the test queries: the manifest's validation
    /// split when it has one, else the training sequences that revisit
    /// their scenario (a train-only town's later traversals), against
    /// their scenarios' databases. `None` when neither has a query.
    pub fn calibration_sets(
        sequences: &[Sequence],
        manifest: &tdfa_data::Manifest,
        radii: Radii,
        query_stride: usize,
    ) -> Option<(Self, &'static str)> {
        let (plan, what) = match Self::validation_sets(sequences, manifest, radii, query_stride) {
            Some(plan) => (plan, "the validation split"),
            None => (
                Self::with_split(
                    sequences,
                    &manifest.train_only_scenarios,
                    Split::Validation(&manifest.train),
                    radii,
                    query_stride,
                ),
                "the training sequences' revisits",
            ),
        };
        (plan.queries() > 0).then_some((plan, what))
    }

    /// The manifest's validation split alone (what picks a run's `best`),
    /// its queries against their scenarios' databases; `None` when the
    /// manifest has none.
    pub fn validation_sets(
        sequences: &[Sequence],
        manifest: &tdfa_data::Manifest,
        radii: Radii,
        query_stride: usize,
    ) -> Option<Self> {
        (!manifest.validation.is_empty()).then(|| {
            Self::with_split(
                sequences,
                &manifest.train_only_scenarios,
                Split::Validation(&manifest.validation),
                radii,
                query_stride,
            )
        })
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

    /// Queries over every set but "All" (a forward query is in its
    /// sequence's set and in "All", a reversed one in the reverse set
    /// only).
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
    let rows = Rows::new(plan, descriptors, dim)?;
    report_by(title, plan, |set| {
        let index = rows.index(set)?;
        set.queries
            .iter()
            .map(|q| rows.search(&index, &q.frame))
            .collect()
    })
}

/// [`descriptor_report`] with AutoPlace's re-ranking: each query's top
/// [`MAX_N`] re-ordered by `alpha KL + (1 - alpha) d` of the RCS
/// histograms of the windows' newest scans (`fronts[sequence][scan]`, the
/// front end's static points, as `Describer::describe_plan` gives them)
/// and the descriptor distance `d` (not squared, as AutoPlace's).
pub fn rcs_reranked_report(
    title: &str,
    plan: &EvalPlan,
    descriptors: &[f32],
    dim: usize,
    fronts: &[Vec<crate::FrontEnd>],
    cfg: &tdfa_peers::rcs::RcsRerankConfig,
) -> Result<Report> {
    use tdfa_peers::rcs::{RcsHistogram, rerank};
    cfg.validate()?;
    let rows = Rows::new(plan, descriptors, dim)?;
    let histograms = plan
        .frames
        .par_iter()
        .map(|f| {
            fronts
                .get(f.sequence)
                .and_then(|s| s.get(f.scan))
                .map(|front| RcsHistogram::of(&front.scan, cfg))
                .ok_or_else(|| Error::Model(format!("no front end for frame {f:?}")))
        })
        .collect::<Result<Vec<_>>>()?;
    let histogram = |f: &FrameRef| rows.position(f).map(|p| &histograms[p]);
    report_by(title, plan, |set| {
        let index = rows.index(set)?;
        let database = set
            .database
            .iter()
            .map(histogram)
            .collect::<Result<Vec<_>>>()?;
        set.queries
            .iter()
            .map(|q| {
                let candidates: Vec<(usize, f64)> = rows
                    .search(&index, &q.frame)?
                    .into_iter()
                    .map(|(i, d2)| (i, f64::from(d2).max(0.0).sqrt()))
                    .collect();
                let order = rerank(
                    histogram(&q.frame)?,
                    &candidates,
                    |i| database.get(i).copied(),
                    cfg,
                )?;
                Ok(order.into_iter().map(|(i, s)| (i, s as f32)).collect())
            })
            .collect()
    })
}

/// One descriptor row per frame of a plan.
struct Rows<'a> {
    plan: &'a EvalPlan,
    descriptors: &'a [f32],
    dim: usize,
}

impl<'a> Rows<'a> {
    fn new(plan: &'a EvalPlan, descriptors: &'a [f32], dim: usize) -> Result<Self> {
        if dim == 0 || descriptors.len() != plan.frames.len() * dim {
            return Err(Error::Model(format!(
                "{} descriptor values for {} frames of dimension {dim}",
                descriptors.len(),
                plan.frames.len()
            )));
        }
        Ok(Self {
            plan,
            descriptors,
            dim,
        })
    }

    /// The position of `f` in the plan's frames.
    fn position(&self, f: &FrameRef) -> Result<usize> {
        self.plan
            .frames
            .binary_search(f)
            .map_err(|_| Error::Model(format!("frame {f:?} is not in the plan")))
    }

    fn row(&self, f: &FrameRef) -> Result<&'a [f32]> {
        let k = self.position(f)?;
        Ok(&self.descriptors[k * self.dim..(k + 1) * self.dim])
    }

    /// An exact index of a set's database, in its order.
    fn index(&self, set: &EvalSet) -> Result<DescriptorIndex> {
        let mut db = Vec::with_capacity(set.database.len() * self.dim);
        for f in &set.database {
            db.extend_from_slice(self.row(f)?);
        }
        DescriptorIndex::from_batch(self.dim, &db, None, Backend::Flat)
            .map_err(|e| Error::Model(format!("descriptor index: {e}")))
    }

    /// A query's top [`MAX_N`] (database position, squared distance).
    fn search(&self, index: &DescriptorIndex, q: &FrameRef) -> Result<Vec<(usize, f32)>> {
        let hits = index
            .search(self.row(q)?, MAX_N, Exclude::None)
            .map_err(|e| Error::Model(format!("search: {e}")))?;
        Ok(hits.iter().map(|n| (n.index, n.distance_sq)).collect())
    }
}

/// A query's retrieved (database position, distance), best first.
type Retrieved = Vec<(usize, f32)>;

/// What verification did on one set.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct SetClosures {
    /// The set's name.
    pub name: String,
    /// Queries whose best candidate was accepted.
    pub accepted: usize,
    /// ... and lies within the positive radius.
    pub accepted_correct: usize,
    /// ... whose relative pose is wrong: another town's entry, or more
    /// than [`CORRECT_TRANSLATION_M`] or [`CORRECT_YAW_RAD`] off the
    /// poses' (a false closure in a pose graph, whatever the radius says).
    pub accepted_pose_wrong: usize,
    /// Translation error (m) of each accepted, correct best closure's
    /// relative pose against the poses' (sorted).
    pub translation_error_m: Vec<f64>,
    /// Its yaw error (deg, sorted).
    pub yaw_error_deg: Vec<f64>,
    /// Every verified candidate, for [`crate::closure::calibrate`].
    #[serde(skip)]
    pub samples: Vec<CalibrationSample>,
}

impl SetClosures {
    /// The `q`-quantile (0..1) of a sorted list (`None` when empty).
    pub fn quantile(sorted: &[f64], q: f64) -> Option<f64> {
        if sorted.is_empty() {
            return None;
        }
        let k = ((sorted.len() - 1) as f64 * q.clamp(0.0, 1.0)).round() as usize;
        Some(sorted[k])
    }
}

/// The scores of a plan with verification: the descriptors retrieve each
/// query's top [`MAX_N`], the top `cfg.top_k` are verified against
/// `points` (one window per frame of the plan, in its order) and re-ranked
/// by [`crate::closure::verify_candidates`]: the accepted first, then the
/// rest. Recall@N counts the re-ranked list. The PR curve runs over the
/// score of the geometrically consistent (their "distance" `1 - score`;
/// the rest have an infinite one and are never claimed), so that its
/// recall at 100 % precision is the best any score threshold reaches, as
/// the descriptor distance's curve is for the plain report; what the
/// calibrated threshold (`cfg.min_score`) accepts is in [`SetClosures`].
/// `poses` (each sequence's, as the plan's frames index them) give each
/// accepted closure's true relative pose, that of its window's newest scan
/// (a frame earlier than the `frames`-th of its sequence has the first
/// whole window, as [`crate::window`] gives it).
#[allow(clippy::too_many_arguments)]
pub fn verified_report(
    title: &str,
    plan: &EvalPlan,
    descriptors: &[f32],
    dim: usize,
    points: &[Points],
    frames: usize,
    poses: &[&[tdfa_data::Pose]],
    verify: &VerifyConfig,
    cfg: &ClosureConfig,
) -> Result<(Report, Vec<SetClosures>)> {
    let rows = Rows::new(plan, descriptors, dim)?;
    if points.len() != plan.frames.len() {
        return Err(Error::Model(format!(
            "{} point windows for {} frames",
            points.len(),
            plan.frames.len()
        )));
    }
    let pose_of = |f: &FrameRef| -> Result<Se2> {
        poses
            .get(f.sequence)
            .and_then(|s| s.get(f.scan.max(frames.max(1) - 1)))
            .map(crate::closure::planar_pose)
            .ok_or_else(|| Error::Model(format!("no pose for frame {f:?}")))
    };
    let mut closures = Vec::new();
    let report = report_by(title, plan, |set| {
        let index = rows.index(set)?;
        let db_points: Vec<&Points> = set
            .database
            .iter()
            .map(|f| Ok(&points[rows.position(f)?]))
            .collect::<Result<_>>()?;
        let per_query: Vec<(Retrieved, Vec<LoopClosure>)> = set
            .queries
            .par_iter()
            .map(|q| {
                let hits = rows.search(&index, &q.frame)?;
                let query_points = &points[rows.position(&q.frame)?];
                let verified = verify_candidates(
                    query_points,
                    hits.iter().map(|&(i, d)| (i, d, db_points[i])),
                    verify,
                    cfg,
                )?;
                let mut retrieved: Vec<(usize, f32)> = verified
                    .iter()
                    .map(|c| {
                        let d = if c.accepted || c.rejection == Some(ClosureRejection::LowScore) {
                            (1.0 - c.score) as f32
                        } else {
                            f32::INFINITY
                        };
                        (c.entry, d)
                    })
                    .collect();
                retrieved.extend(
                    hits.iter()
                        .skip(cfg.top_k)
                        .map(|&(i, _)| (i, f32::INFINITY)),
                );
                Ok((retrieved, verified))
            })
            .collect::<Result<_>>()?;
        let mut stats = SetClosures {
            name: set.name.clone(),
            accepted: 0,
            accepted_correct: 0,
            accepted_pose_wrong: 0,
            translation_error_m: Vec::new(),
            yaw_error_deg: Vec::new(),
            samples: Vec::new(),
        };
        for (q, (_, verified)) in set.queries.iter().zip(&per_query) {
            // The query's town: its positives' (every query has one).
            let town = q.positives.first().map(|&p| set.database_scenario[p]);
            // A closure's (translation, yaw) error against the poses.
            let error = |c: &LoopClosure| -> Result<(f64, f64)> {
                let truth = pose_of(&set.database[c.entry])?
                    .inverse()
                    .compose(&pose_of(&q.frame)?);
                let p = c.relative_pose;
                Ok((
                    (p.x - truth.x).hypot(p.y - truth.y),
                    tdfa_data::heading_difference(p.yaw, truth.yaw),
                ))
            };
            let pose_right = |c: &LoopClosure| -> Result<bool> {
                if Some(set.database_scenario[c.entry]) != town {
                    return Ok(false);
                }
                let (t, yaw) = error(c)?;
                Ok(t <= CORRECT_TRANSLATION_M && yaw <= CORRECT_YAW_RAD)
            };
            for c in verified {
                let consistent = c.accepted || c.rejection == Some(ClosureRejection::LowScore);
                stats.samples.push(CalibrationSample {
                    score: c.score,
                    consistent,
                    correct: consistent && pose_right(c)?,
                });
            }
            let Some(best) = verified.first().filter(|c| c.accepted) else {
                continue;
            };
            stats.accepted += 1;
            if !pose_right(best)? {
                stats.accepted_pose_wrong += 1;
            }
            if q.positives.contains(&best.entry) {
                stats.accepted_correct += 1;
                let (t, yaw) = error(best)?;
                stats.translation_error_m.push(t);
                stats.yaw_error_deg.push(yaw.to_degrees());
            }
        }
        stats.translation_error_m.sort_by(f64::total_cmp);
        stats.yaw_error_deg.sort_by(f64::total_cmp);
        closures.push(stats);
        Ok(per_query.into_iter().map(|(r, _)| r).collect())
    })?;
    Ok((report, closures))
}

/// A query its method got wrong at Recall@1: where it was, what came
/// first and how far down its list the first true match was
/// ([`descriptor_report_with_misses`]). Positions are the frames' scans' (x, y) in the world
/// frame, headings in degrees.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Miss {
    /// The set's name (a forward query misses in its own set and in "All").
    pub set: String,
    /// The query: its sequence (the plan's index) and scan.
    pub query: [usize; 2],
    /// Its index in the set's queries (consecutive misses there are a
    /// stretch of road the model fails on).
    pub index: usize,
    /// The query's position and heading.
    pub query_pose: [f64; 3],
    /// The first retrieved database frame.
    pub top1: [usize; 2],
    /// How far it is from the query (m); `None` when it is another
    /// town's (a pooled set's database mixes towns, whose world frames
    /// are unrelated).
    pub top1_distance_m: Option<f64>,
    /// Its heading against the query's (deg, 0..=180), in the same town.
    pub top1_heading_deg: Option<f64>,
    /// The rank (from 1) of the first true match, `None` beyond [`MAX_N`].
    pub first_match_rank: Option<usize>,
    /// The true match nearest to the query (the database frame it should
    /// have found): its sequence and scan.
    pub nearest_match: [usize; 2],
    /// How far [`Self::nearest_match`] is from the query (m).
    pub nearest_match_distance_m: f64,
}

/// [`descriptor_report`] and, from the same searches, the queries it
/// misses at Recall@1, set by set, for finding where a model fails;
/// `poses` are each sequence's, as the plan's frames index them. A query
/// without a true match is never a miss (it is left out).
pub fn descriptor_report_with_misses(
    title: &str,
    plan: &EvalPlan,
    descriptors: &[f32],
    dim: usize,
    poses: &[&[tdfa_data::Pose]],
) -> Result<(Report, Vec<Miss>)> {
    let rows = Rows::new(plan, descriptors, dim)?;
    let pose = |f: &FrameRef| -> Result<&tdfa_data::Pose> {
        poses
            .get(f.sequence)
            .and_then(|s| s.get(f.scan))
            .ok_or_else(|| Error::Model(format!("no pose for frame {f:?}")))
    };
    let mut out = Vec::new();
    let report = report_by(title, plan, |set| {
        let db = rows.index(set)?;
        let retrieved = set
            .queries
            .iter()
            .map(|q| rows.search(&db, &q.frame))
            .collect::<Result<Vec<Retrieved>>>()?;
        for (index, (q, hits)) in set.queries.iter().zip(&retrieved).enumerate() {
            let Some(&(top, _)) = hits.first() else {
                continue;
            };
            if q.positives.is_empty() || q.positives.contains(&top) {
                continue;
            }
            let (qp, tp) = (pose(&q.frame)?, pose(&set.database[top])?);
            let t = set.database[top];
            let distance = |p: &tdfa_data::Pose| {
                (qp.position[0] - p.position[0]).hypot(qp.position[1] - p.position[1])
            };
            // The positives are the query's own town's, so distances compare.
            let mut nearest = (f64::INFINITY, set.database[q.positives[0]]);
            for &i in &q.positives {
                let d = distance(pose(&set.database[i])?);
                if d < nearest.0 {
                    nearest = (d, set.database[i]);
                }
            }
            let same_town = set.database_scenario.get(top) == Some(&q.scenario);
            out.push(Miss {
                set: set.name.clone(),
                query: [q.frame.sequence, q.frame.scan],
                index,
                query_pose: [qp.position[0], qp.position[1], qp.yaw().to_degrees()],
                top1: [t.sequence, t.scan],
                top1_distance_m: same_town.then(|| distance(tp)),
                top1_heading_deg: same_town
                    .then(|| tdfa_data::heading_difference(qp.yaw(), tp.yaw()).to_degrees()),
                first_match_rank: hits
                    .iter()
                    .position(|(i, _)| q.positives.contains(i))
                    .map(|r| r + 1),
                nearest_match: [nearest.1.sequence, nearest.1.scan],
                nearest_match_distance_m: nearest.0,
            });
        }
        Ok(retrieved)
    })?;
    Ok((report, out))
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
