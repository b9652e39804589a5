//! [`PlaceRecognizer`]: online loop-closure detection, one scan at a time.

use std::collections::VecDeque;

use candle::Tensor;
use tdfa_align::MotionSample;
use tdfa_radar::{ChaCha8Rng, RadarScan};
use tdfa_retrieval::{Backend, DescriptorIndex, Exclude};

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
    /// once per scan, not K times. An approximation; its recall against
    /// the exact path is in docs/results.md ("Streaming").
    pub cached_pyramid: bool,
    /// A gap between consecutive scans longer than this (s) starts the
    /// window over, as the dataset's windows never cross one
    /// ([`tdfa_data::WindowConfig`]): the alignment would integrate the
    /// ego-velocity across it. The next K - 1 scans then give no window.
    pub max_gap_secs: f64,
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
}

/// Takes scans one at a time, keeps the last K after the front end,
/// describes each complete window, queries the database of earlier
/// windows (skipping recent ones), then inserts the window.
pub struct PlaceRecognizer {
    net: TdfaNet,
    cfg: RecognizerConfig,
    /// The last K - 1 (then K) scans' motion and BEV map (with
    /// `cached_pyramid`, its pyramid levels): each scan is encoded once,
    /// when it arrives.
    history: VecDeque<(MotionSample, MotionStatus, Vec<Tensor>)>,
    /// The previous scan's time.
    last_secs: Option<f64>,
    /// Windows started over at a gap.
    resets: usize,
    index: DescriptorIndex,
    times: Vec<f64>,
    positions: Vec<Option<[f64; 3]>>,
    rng: ChaCha8Rng,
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
        let dim = net.config().stpdfa.descriptor_dim;
        let index = DescriptorIndex::new(dim, cfg.backend)
            .map_err(|e| Error::Model(format!("descriptor index: {e}")))?;
        Ok(Self {
            history: VecDeque::with_capacity(net.config().frames),
            net,
            cfg,
            index,
            times: Vec::new(),
            positions: Vec::new(),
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
        self.history.push_back((front.motion, front.status, kept));
        if self.history.len() < k {
            return Ok(None);
        }
        let front_end_fallbacks = self
            .history
            .iter()
            .filter(|(_, s, _)| *s == MotionStatus::Failed)
            .count();
        let (motions, kept): (Vec<MotionSample>, Vec<Vec<Tensor>>) =
            self.history.iter().map(|(m, _, t)| (*m, t.clone())).unzip();
        let d = if self.cfg.cached_pyramid {
            self.net.describe_cached(&kept, &motions)?
        } else {
            let frames = kept.into_iter().flatten().collect();
            self.net.describe_maps(frames, &[motions], None)?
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
        let entry = self
            .index
            .insert(&d, now)
            .map_err(|e| Error::Model(format!("insert: {e}")))?;
        self.times.push(now);
        self.positions.push(position);
        Ok(Some(Recognition {
            entry,
            candidates,
            front_end_fallbacks,
        }))
    }
}
