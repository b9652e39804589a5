//! [`PlaceRecognizer`]: online loop-closure detection, one scan at a time.

use std::collections::VecDeque;

use candle::Tensor;
use tdfa_align::MotionSample;
use tdfa_radar::{ChaCha8Rng, RadarScan};
use tdfa_retrieval::{Backend, DescriptorIndex, Exclude};
use tdfa_verify::{Points, VerifyConfig};

use crate::closure::{ClosureConfig, Consistency, LoopClosure, verify_candidates};
use crate::model::{MotionStatus, TdfaNet};
use crate::{Error, Result};

/// How the recogniser queries.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RecognizerConfig {
    /// Candidates returned per scan at most.
    pub top_k: usize,
    /// Entries newer than this many seconds before the current scan are
    /// never candidates (the place the robot has just been).
    pub exclude_recent_secs: f64,
    /// Candidates farther than this (squared descriptor distance) are
    /// dropped; `None` keeps the `top_k`.
    pub max_distance_sq: Option<f32>,
    /// The index's search (exact flat scan by default).
    pub backend: Backend,
    /// Keep each scan's pyramid levels and translate them per level
    /// ([`TdfaNet::describe_cached`]) instead of keeping its BEV map and
    /// re-running the pyramid on every aligned window: the pyramid runs
    /// once per scan, not K times. Exact for a model of
    /// [`crate::ModelConfig::align_levels`]; otherwise an approximation,
    /// whose recall against the exact path is in docs/results.md
    /// ("Streaming").
    pub cached_pyramid: bool,
    /// A gap between consecutive scans longer than this (s) starts the
    /// window over, as the dataset's windows never cross one
    /// ([`tdfa_data::WindowConfig`]): the alignment would integrate the
    /// ego-velocity across it. The next K - 1 scans then give no window.
    pub max_gap_secs: f64,
    /// Verify the candidates geometrically ([`tdfa_verify`]): each
    /// window's static points are kept with its entry (about 10 KB), and
    /// the top `closures.top_k` candidates of each scan are registered
    /// against the query's and returned as [`Recognition::closures`].
    /// `None` (the default): candidates by descriptor distance only.
    pub verify: Option<VerifyConfig>,
    /// How verified candidates are ranked and accepted (the threshold is
    /// one [`crate::closure::calibrate`] found on a validation split).
    pub closures: ClosureConfig,
    /// Sequence consistency: a closure stands only when the last M scans'
    /// best accepted closures move along the database one way
    /// ([`Consistency`]); `None` accepts each scan on its own.
    pub consistency: Option<usize>,
}

impl Default for RecognizerConfig {
    fn default() -> Self {
        Self {
            top_k: 5,
            exclude_recent_secs: 30.0,
            max_distance_sq: None,
            backend: Backend::Flat,
            cached_pyramid: false,
            max_gap_secs: tdfa_data::WindowConfig::default().max_gap_secs,
            verify: None,
            closures: ClosureConfig::default(),
            consistency: None,
        }
    }
}

/// A loop-closure candidate: an earlier place that looks like this one.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopCandidate {
    /// Its entry in the recogniser's database (the order of insertion).
    pub entry: usize,
    /// Squared distance of the descriptors (0..4 for unit descriptors).
    pub distance_sq: f32,
    /// Its scan's timestamp (s).
    pub timestamp_secs: f64,
    /// Its position, if one was given with its scan.
    pub position: Option<[f64; 3]>,
}

/// What one scan gave.
#[derive(Debug, Clone, PartialEq)]
pub struct Recognition {
    /// The entry this scan's window was inserted as.
    pub entry: usize,
    /// Candidates, nearest first.
    pub candidates: Vec<LoopCandidate>,
    /// Scans of the window whose front end fell back (the ego-velocity
    /// estimate failed: too few points, no consensus, degenerate
    /// geometry), so that they kept all their points and counted as
    /// standing still for the alignment. A caller may skip such windows.
    pub front_end_fallbacks: usize,
    /// With [`RecognizerConfig::verify`]: the verified candidates,
    /// accepted closures first by score, then the rejected (empty without
    /// it).
    pub closures: Vec<LoopClosure>,
}

/// Takes scans one at a time, keeps the last K after the front end,
/// describes each complete window, queries the database of earlier
/// windows (skipping recent ones), then inserts the window.
pub struct PlaceRecognizer {
    net: TdfaNet,
    cfg: RecognizerConfig,
    /// The last K - 1 (then K) scans' motion and BEV map (with
    /// `cached_pyramid`, its pyramid levels), and with verification its
    /// front end's points: each scan is encoded once, when it arrives.
    history: VecDeque<Scan>,
    /// The previous scan's time.
    last_secs: Option<f64>,
    /// Windows started over at a gap.
    resets: usize,
    index: DescriptorIndex,
    times: Vec<f64>,
    positions: Vec<Option<[f64; 3]>>,
    /// Each entry's window points (empty without verification).
    points: Vec<Points>,
    consistency: Option<Consistency>,
    rng: ChaCha8Rng,
}

/// One scan of the window.
struct Scan {
    motion: MotionSample,
    status: MotionStatus,
    kept: Vec<Tensor>,
    /// The front end's points, with verification.
    points: Option<RadarScan>,
}

impl PlaceRecognizer {
    /// A recogniser with an empty database; `rng` seeds the front end's
    /// RANSAC.
    pub fn new(net: TdfaNet, cfg: RecognizerConfig, rng: ChaCha8Rng) -> Result<Self> {
        let recent_ok = cfg.exclude_recent_secs.is_finite() && cfg.exclude_recent_secs >= 0.0;
        let gap_ok = cfg.max_gap_secs.is_finite() && cfg.max_gap_secs > 0.0;
        if cfg.top_k == 0 || !recent_ok || !gap_ok {
            return Err(Error::Config(format!(
                "the recogniser needs top_k >= 1, exclude_recent_secs >= 0 and max_gap_secs > 0: {cfg:?}"
            )));
        }
        if let Some(v) = &cfg.verify {
            v.validate().map_err(|e| Error::Config(e.to_string()))?;
            cfg.closures.validate()?;
        }
        let consistency = cfg.consistency.map(Consistency::new).transpose()?;
        let dim = net.config().descriptor_dim();
        let index = DescriptorIndex::new(dim, cfg.backend)
            .map_err(|e| Error::Model(format!("descriptor index: {e}")))?;
        Ok(Self {
            history: VecDeque::with_capacity(net.config().frames),
            net,
            cfg,
            index,
            times: Vec::new(),
            positions: Vec::new(),
            points: Vec::new(),
            consistency,
            rng,
            last_secs: None,
            resets: 0,
        })
    }

    /// How many times a gap started the window over.
    pub fn window_resets(&self) -> usize {
        self.resets
    }

    /// Entries in the database.
    pub fn len(&self) -> usize {
        self.index.len()
    }

    /// Whether the database is empty.
    pub fn is_empty(&self) -> bool {
        self.index.is_empty()
    }

    /// The descriptor of entry `i`.
    pub fn descriptor(&self, i: usize) -> Option<&[f32]> {
        self.index.descriptor(i)
    }

    /// Feeds one scan (with its position, if known): `None` until K scans
    /// have arrived (after the start or a gap), then the window's
    /// candidates and its new entry. A time that is not finite or not
    /// after the previous scan's is [`Error::Timestamp`], and nothing of
    /// the scan is kept.
    pub fn push(
        &mut self,
        scan: &RadarScan,
        position: Option<[f64; 3]>,
    ) -> Result<Option<Recognition>> {
        let now = scan.timestamp_secs();
        if !now.is_finite() || self.last_secs.is_some_and(|p| now <= p) {
            return Err(Error::Timestamp {
                timestamp_secs: now,
                previous_secs: self.last_secs,
            });
        }
        if self
            .last_secs
            .is_some_and(|p| now - p > self.cfg.max_gap_secs)
        {
            self.history.clear();
            self.resets += 1;
            if let Some(c) = &mut self.consistency {
                c.reset();
            }
        }
        self.last_secs = Some(now);
        let k = self.net.config().frames;
        let front = self.net.front_end(scan, &mut self.rng);
        let kept = if self.cfg.cached_pyramid {
            self.net.encode_levels(&front)?
        } else {
            vec![self.net.encode(&front)?]
        };
        if self.history.len() == k {
            self.history.pop_front();
        }
        let points = self.cfg.verify.is_some().then_some(front.scan);
        self.history.push_back(Scan {
            motion: front.motion,
            status: front.status,
            kept,
            points,
        });
        if self.history.len() < k {
            return Ok(None);
        }
        let front_end_fallbacks = self
            .history
            .iter()
            .filter(|s| s.status == MotionStatus::Failed)
            .count();
        let motions: Vec<MotionSample> = self.history.iter().map(|s| s.motion).collect();
        let kept: Vec<Vec<Tensor>> = self.history.iter().map(|s| s.kept.clone()).collect();
        let d = if self.cfg.cached_pyramid {
            self.net.describe_cached(&kept, &motions)?
        } else {
            let frames = kept.into_iter().flatten().collect();
            self.net
                .describe_maps(frames, std::slice::from_ref(&motions), None)?
        };
        let d: Vec<f32> = d.flatten_all()?.to_vec1()?;
        let candidates = if !self.index.is_empty() {
            let hits = self
                .index
                .search(
                    &d,
                    self.cfg.top_k,
                    Exclude::AfterTime(now - self.cfg.exclude_recent_secs),
                )
                .map_err(|e| Error::Model(format!("search: {e}")))?;
            hits.into_iter()
                .filter(|n| self.cfg.max_distance_sq.is_none_or(|m| n.distance_sq <= m))
                .map(|n| LoopCandidate {
                    entry: n.index,
                    distance_sq: n.distance_sq,
                    timestamp_secs: self.times[n.index],
                    position: self.positions[n.index],
                })
                .collect()
        } else {
            Vec::new()
        };
        let query_points = self.window_points(&motions);
        let closures = match (self.cfg.verify, &query_points) {
            (Some(v), Some(q)) => self.closures(q, &candidates, &v, now)?,
            _ => Vec::new(),
        };
        let entry = self
            .index
            .insert(&d, now)
            .map_err(|e| Error::Model(format!("insert: {e}")))?;
        self.times.push(now);
        self.positions.push(position);
        self.points.push(query_points.unwrap_or_default());
        Ok(Some(Recognition {
            entry,
            candidates,
            front_end_fallbacks,
            closures,
        }))
    }

    /// The window's points in its newest scan's frame, with verification.
    fn window_points(&self, motions: &[MotionSample]) -> Option<Points> {
        self.cfg.verify?;
        let scans: Option<Vec<&RadarScan>> =
            self.history.iter().map(|s| s.points.as_ref()).collect();
        let velocities: Vec<[f64; 3]> = motions.iter().map(|m| m.velocity_mps).collect();
        Points::from_window(&scans?, &velocities).ok()
    }

    /// The candidates verified against the query's points, re-ranked, and
    /// held to sequence consistency when it is on.
    fn closures(
        &mut self,
        query: &Points,
        candidates: &[LoopCandidate],
        verify: &VerifyConfig,
        now: f64,
    ) -> Result<Vec<LoopClosure>> {
        let mut closures = verify_candidates(
            query,
            candidates
                .iter()
                .map(|c| (c.entry, c.distance_sq, &self.points[c.entry])),
            verify,
            &self.cfg.closures,
        )?;
        if let Some(consistency) = &mut self.consistency {
            let times = &self.times;
            consistency.hold(now, &mut closures, |e| times[e]);
        }
        Ok(closures)
    }
}
