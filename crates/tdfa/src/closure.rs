//! Loop closures: the top candidates of a retrieval verified
//! geometrically ([`tdfa_verify`]), re-ranked by a score that combines the
//! descriptor distance and the fit, accepted against a threshold
//! calibrated on a split that is never the test queries, and (optionally)
//! held back until the last M queries' matches move along the database
//! consistently.

use serde::{Deserialize, Serialize};
use tdfa_radar::RadarScan;
use tdfa_verify::{Points, Rejection, Se2, Verification, VerifyConfig};

use crate::model::FrontEnd;
use crate::{Error, Result};

/// How candidates become closures. The verification itself is
/// [`VerifyConfig`] (its defaults; a caller may pass another).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ClosureConfig {
    /// Candidates verified per query: the retrieval's top k.
    pub top_k: usize,
    /// A geometrically consistent candidate is accepted when its
    /// [`score`] is at least this ([`calibrate`] sets it).
    pub min_score: f64,
}

impl Default for ClosureConfig {
    fn default() -> Self {
        Self {
            top_k: 5,
            min_score: 0.0,
        }
    }
}

impl ClosureConfig {
    /// Checks the ranges.
    pub fn validate(&self) -> Result<()> {
        if self.top_k == 0 || !(0.0..=1.0).contains(&self.min_score) {
            return Err(Error::Config(format!(
                "closures need top_k >= 1 and min_score in [0, 1]: {self:?}"
            )));
        }
        Ok(())
    }
}

/// Why a candidate is not a closure.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ClosureRejection {
    /// Too few points on one side to register (an empty window, a front
    /// end that kept nothing).
    TooFewPoints,
    /// Too few of the query's points landed near the candidate's.
    LowOverlap,
    /// The inliers' residuals are too large.
    LargeResidual,
    /// The points fix the pose along one direction only.
    Degenerate,
    /// Geometrically consistent, but its score is under the threshold.
    LowScore,
    /// Accepted alone, but the last M queries' matches do not move along
    /// the database with the query ([`Consistency`]).
    Inconsistent,
}

impl ClosureRejection {
    /// Its name as JSON spells it (`"low_score"`).
    pub fn name(&self) -> &'static str {
        match self {
            Self::TooFewPoints => "too_few_points",
            Self::LowOverlap => "low_overlap",
            Self::LargeResidual => "large_residual",
            Self::Degenerate => "degenerate",
            Self::LowScore => "low_score",
            Self::Inconsistent => "inconsistent",
        }
    }
}

impl From<Rejection> for ClosureRejection {
    fn from(r: Rejection) -> Self {
        match r {
            Rejection::LowOverlap => Self::LowOverlap,
            Rejection::LargeResidual => Self::LargeResidual,
            Rejection::Degenerate => Self::Degenerate,
        }
    }
}

/// One verified candidate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopClosure {
    /// The candidate's database entry.
    pub entry: usize,
    /// Squared descriptor distance (0..4 for unit descriptors).
    pub distance_sq: f32,
    /// Its rank by descriptor distance among the verified (0: nearest).
    pub rank: usize,
    /// The query's newest scan in the candidate's newest scan's frame
    /// (x, y in metres, yaw in radians; z, roll and pitch are zero:
    /// a radar's sparse points do not fix them).
    pub relative_pose: Se2,
    /// Information matrix of (x, y, yaw) from the final fit.
    pub information: [[f64; 3]; 3],
    /// Share of the query's points within the inlier distance.
    pub inlier_ratio: f64,
    /// Share of the candidate's points within the inlier distance of a
    /// moved query point.
    pub candidate_inlier_ratio: f64,
    /// RMS residual of the inliers (m).
    pub rmse_m: f64,
    /// [`score`] of the candidate (0 when it could not be registered).
    pub score: f64,
    /// Whether it is a closure.
    pub accepted: bool,
    /// Why not, when not.
    pub rejection: Option<ClosureRejection>,
}

/// The score a candidate is ranked and accepted by: the fit's overlap
/// (the geometric mean of the query's and the candidate's inlier shares,
/// so that a sparse window lost in a dense one does not score) times the
/// descriptor similarity `1 - d^2 / 4` (d the distance of unit
/// descriptors), all in [0, 1]: a near descriptor with a weak fit and a
/// far one with a strong fit both rank below a near one with a strong fit.
pub fn score(distance_sq: f32, inlier_ratio: f64, candidate_inlier_ratio: f64) -> f64 {
    let similarity = (1.0 - f64::from(distance_sq.max(0.0)) / 4.0).clamp(0.0, 1.0);
    let overlap = (inlier_ratio.clamp(0.0, 1.0) * candidate_inlier_ratio.clamp(0.0, 1.0)).sqrt();
    overlap * similarity
}

/// A pose on the ground plane (position x, y and heading): the frame a
/// relative pose between two scans is taken in.
pub fn planar_pose(p: &tdfa_data::Pose) -> Se2 {
    Se2 {
        x: p.position[0],
        y: p.position[1],
        yaw: p.yaw(),
    }
}

/// The static points of a window of front ends (oldest first) in its
/// newest scan's frame, by their estimated ego-velocities
/// ([`Points::from_window`]); the points are the ones the BEV encoder
/// sees, static when the model's DPR is on.
pub fn window_points(window: &[FrontEnd]) -> Points {
    let scans: Vec<&RadarScan> = window.iter().map(|f| &f.scan).collect();
    let velocities: Vec<[f64; 3]> = window.iter().map(|f| f.motion.velocity_mps).collect();
    // The two slices have one element per front end: never a mismatch.
    Points::from_window(&scans, &velocities).unwrap_or_default()
}

/// Verifies `candidates` (entry, squared descriptor distance, its window's
/// points), nearest first, against `query`, and returns them re-ranked:
/// accepted closures by score, then the rejected by score. A side with too
/// few points is a rejection ([`ClosureRejection::TooFewPoints`]), not an
/// error; a bad configuration is an error.
pub fn verify_candidates<'a>(
    query: &Points,
    candidates: impl IntoIterator<Item = (usize, f32, &'a Points)>,
    verify: &VerifyConfig,
    cfg: &ClosureConfig,
) -> Result<Vec<LoopClosure>> {
    verify
        .validate()
        .map_err(|e| Error::Config(e.to_string()))?;
    cfg.validate()?;
    let mut out: Vec<LoopClosure> = Vec::new();
    for (rank, (entry, distance_sq, points)) in candidates.into_iter().take(cfg.top_k).enumerate() {
        let closure = match tdfa_verify::verify(query, points, verify) {
            Ok(v) => closure_of(entry, distance_sq, rank, &v, cfg),
            Err(tdfa_verify::Error::TooFewPoints { .. }) => LoopClosure {
                entry,
                distance_sq,
                rank,
                relative_pose: Se2::default(),
                information: [[0.0; 3]; 3],
                inlier_ratio: 0.0,
                candidate_inlier_ratio: 0.0,
                rmse_m: f64::INFINITY,
                score: 0.0,
                accepted: false,
                rejection: Some(ClosureRejection::TooFewPoints),
            },
            Err(e) => return Err(Error::Config(e.to_string())),
        };
        out.push(closure);
    }
    out.sort_by(|a, b| {
        b.accepted
            .cmp(&a.accepted)
            .then(b.score.total_cmp(&a.score))
            .then(a.rank.cmp(&b.rank))
    });
    Ok(out)
}

fn closure_of(
    entry: usize,
    distance_sq: f32,
    rank: usize,
    v: &Verification,
    cfg: &ClosureConfig,
) -> LoopClosure {
    let score = score(distance_sq, v.inlier_ratio, v.candidate_inlier_ratio);
    let rejection = match v.rejection {
        Some(r) => Some(r.into()),
        None if score < cfg.min_score => Some(ClosureRejection::LowScore),
        None => None,
    };
    LoopClosure {
        entry,
        distance_sq,
        rank,
        relative_pose: v.relative_pose,
        information: v.information,
        inlier_ratio: v.inlier_ratio,
        candidate_inlier_ratio: v.candidate_inlier_ratio,
        rmse_m: v.rmse_m,
        score,
        accepted: rejection.is_none(),
        rejection,
    }
}

/// A closure is right when its relative pose is within this of the truth
/// (m), in the query's own town.
pub const CORRECT_TRANSLATION_M: f64 = 1.0;
/// ... and within this in yaw (rad; 5 deg).
pub const CORRECT_YAW_RAD: f64 = 5.0 * std::f64::consts::PI / 180.0;

/// One verified candidate of a calibration query: its score, whether the
/// fit alone passed, and whether its relative pose is right.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CalibrationSample {
    /// Its [`score`].
    pub score: f64,
    /// Whether the geometric checks passed (before the score threshold).
    pub consistent: bool,
    /// Whether it is the query's town with a relative pose within
    /// [`CORRECT_TRANSLATION_M`] and [`CORRECT_YAW_RAD`] of the truth
    /// (not the radius of place recognition: a candidate 7 m on with the
    /// right pose is a good closure, one 3 m away slid 3 m along a street
    /// is a false one).
    pub correct: bool,
}

/// The outcome of [`calibrate`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Calibration {
    /// The threshold: just above the best-scoring wrong candidate that
    /// passed the fit (0 when none did), so that on the calibration split
    /// every accepted closure is right.
    pub min_score: f64,
    /// Verified candidates it saw.
    pub candidates: usize,
    /// Of them, geometrically consistent and right.
    pub consistent_correct: usize,
    /// Of them, geometrically consistent and wrong.
    pub consistent_wrong: usize,
    /// Right candidates accepted at `min_score`.
    pub accepted_correct: usize,
    /// What the samples came from (the sets' names), for the record.
    pub calibrated_on: Vec<String>,
}

/// The acceptance threshold from verified candidates of a split that is
/// never the test queries: the SLAM operating point, no wrong closure
/// accepted on that split, with as many right ones as that allows.
pub fn calibrate(samples: &[CalibrationSample], calibrated_on: Vec<String>) -> Calibration {
    let consistent = samples.iter().filter(|s| s.consistent);
    let worst_wrong = consistent
        .clone()
        .filter(|s| !s.correct)
        .map(|s| s.score)
        .fold(None, |m: Option<f64>, s| Some(m.map_or(s, |m| m.max(s))));
    // Strictly above the best wrong score.
    let min_score = worst_wrong.map_or(0.0, |w| (w + 1e-9).min(1.0));
    Calibration {
        min_score,
        candidates: samples.len(),
        consistent_correct: consistent.clone().filter(|s| s.correct).count(),
        consistent_wrong: consistent.clone().filter(|s| !s.correct).count(),
        accepted_correct: consistent
            .filter(|s| s.correct && s.score >= min_score)
            .count(),
        calibrated_on,
    }
}

/// Sequence consistency (SeqSLAM's idea on verified matches): a query's
/// closure stands when it and the previous `m - 1` queries all have an
/// accepted closure, and their database times move one way along the
/// database, each step by at most `max_rate` times the query's own step
/// plus `slack_secs` (a revisit at another speed, a stop).
#[derive(Debug, Clone, PartialEq)]
pub struct Consistency {
    m: usize,
    /// The bound on the database's step over the query's.
    pub max_rate: f64,
    /// Added to each step's bound (s).
    pub slack_secs: f64,
    /// (query time, database time of its best accepted closure).
    recent: std::collections::VecDeque<(f64, Option<f64>)>,
}

impl Consistency {
    /// Over the last `m` queries (1: every accepted closure stands).
    pub fn new(m: usize) -> Result<Self> {
        if m == 0 {
            return Err(Error::Config(
                "sequence consistency needs m >= 1 queries".into(),
            ));
        }
        Ok(Self {
            m,
            max_rate: 3.0,
            slack_secs: 1.0,
            recent: std::collections::VecDeque::with_capacity(m),
        })
    }

    /// The number of queries it looks at.
    pub fn m(&self) -> usize {
        self.m
    }

    /// Forgets the queries seen (after a gap in the stream).
    pub fn reset(&mut self) {
        self.recent.clear();
    }

    /// [`Consistency::push`] for a query's re-ranked `closures` (accepted
    /// first, as [`verify_candidates`] returns them), the database time
    /// of an entry from `entry_secs`: when the best closure does not
    /// stand, every accepted one becomes [`ClosureRejection::Inconsistent`].
    pub fn hold(
        &mut self,
        query_secs: f64,
        closures: &mut [LoopClosure],
        entry_secs: impl Fn(usize) -> f64,
    ) {
        let best = closures
            .first()
            .filter(|c| c.accepted)
            .map(|c| entry_secs(c.entry));
        if !self.push(query_secs, best) {
            for c in closures.iter_mut().filter(|c| c.accepted) {
                c.accepted = false;
                c.rejection = Some(ClosureRejection::Inconsistent);
            }
        }
    }

    /// Records a query at `query_secs` whose best accepted closure's
    /// database entry is at `matched_secs` (`None`: no accepted closure),
    /// and says whether that closure stands.
    pub fn push(&mut self, query_secs: f64, matched_secs: Option<f64>) -> bool {
        if self.recent.len() == self.m {
            self.recent.pop_front();
        }
        self.recent.push_back((query_secs, matched_secs));
        if self.recent.len() < self.m || self.recent.iter().any(|(_, d)| d.is_none()) {
            return false;
        }
        let steps: Vec<(f64, f64)> = self
            .recent
            .iter()
            .zip(self.recent.iter().skip(1))
            .filter_map(|(a, b)| Some((b.0 - a.0, b.1? - a.1?)))
            .collect();
        let bounded = steps
            .iter()
            .all(|&(dq, dd)| dd.abs() <= self.max_rate * dq.abs() + self.slack_secs);
        let forward = steps.iter().all(|&(_, dd)| dd >= -self.slack_secs);
        let backward = steps.iter().all(|&(_, dd)| dd <= self.slack_secs);
        bounded && (forward || backward)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_score_combines_distance_and_fit() {
        assert_eq!(score(0.0, 1.0, 1.0), 1.0);
        assert_eq!(score(4.0, 1.0, 1.0), 0.0);
        assert!((score(1.0, 0.8, 0.8) - 0.6).abs() < 1e-12);
        assert!((score(0.0, 0.9, 0.4) - 0.6).abs() < 1e-12);
        assert!(score(0.5, 0.9, 0.9) > score(0.5, 0.6, 0.9));
        assert!(score(0.5, 0.9, 0.9) > score(1.5, 0.9, 0.9));
    }

    #[test]
    fn the_threshold_sits_above_every_wrong_consistent_candidate() {
        let s = |score, consistent, correct| CalibrationSample {
            score,
            consistent,
            correct,
        };
        let samples = [
            s(0.9, true, true),
            s(0.5, true, false),
            s(0.7, true, true),
            s(0.4, true, true),
            // A wrong candidate the fit rejected does not move it.
            s(0.95, false, false),
        ];
        let c = calibrate(&samples, vec!["4-2".into()]);
        assert!(c.min_score > 0.5 && c.min_score < 0.7, "{c:?}");
        assert_eq!((c.consistent_correct, c.consistent_wrong), (3, 1));
        assert_eq!(c.accepted_correct, 2);
        // No wrong one: accept whatever the fit accepts.
        assert_eq!(calibrate(&samples[..1], vec![]).min_score, 0.0);
    }

    #[test]
    fn consistency_needs_m_matches_moving_one_way() {
        let mut c = Consistency::new(3).unwrap_or_else(|e| panic!("{e}"));
        assert!(!c.push(0.0, Some(100.0)));
        assert!(!c.push(0.1, Some(100.1)));
        assert!(c.push(0.2, Some(100.2)));
        // A jump elsewhere in the database breaks it for the next m.
        assert!(!c.push(0.3, Some(300.0)));
        assert!(!c.push(0.4, Some(300.1)));
        assert!(c.push(0.5, Some(300.2)));
        // A query without a closure breaks it.
        assert!(!c.push(0.6, None));
        // Backwards along the database (a reversed revisit) is consistent.
        let mut c = Consistency::new(3).unwrap_or_else(|e| panic!("{e}"));
        for (k, d) in [50.0, 49.9, 49.8].into_iter().enumerate() {
            let ok = c.push(k as f64 * 0.1, Some(d));
            assert_eq!(ok, k == 2);
        }
        // Back and forth is not.
        let mut c = Consistency::new(3).unwrap_or_else(|e| panic!("{e}"));
        c.push(0.0, Some(10.0));
        c.push(0.1, Some(12.0));
        assert!(!c.push(0.2, Some(10.0)));
        assert!(Consistency::new(0).is_err());
    }

    #[test]
    fn rejection_names_are_the_json_ones() {
        for r in [
            ClosureRejection::TooFewPoints,
            ClosureRejection::LowOverlap,
            ClosureRejection::LargeResidual,
            ClosureRejection::Degenerate,
            ClosureRejection::LowScore,
            ClosureRejection::Inconsistent,
        ] {
            let json = serde_json::to_value(r).unwrap_or_default();
            assert_eq!(json.as_str(), Some(r.name()));
        }
    }
}
