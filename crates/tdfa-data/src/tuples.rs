//! Training tuples for the lazy quadruplet loss: a query, positives,
//! negatives and one other negative (PointNetVLAD's layout), drawn with a
//! seeded ChaCha8 generator.
//!
//! Positives lie within the positive radius *and face the same way* (heading
//! difference under a bound, 60 deg by default): a forward-looking radar sees
//! another scene when a place is driven the other way, and distance-only
//! positives were measured to stall training (DESIGN.md). They come from
//! other traversals of the same place where those exist (the hard, useful
//! signal), else from nearby frames of the same traversal.

use rand_chacha::ChaCha8Rng;
use tdfa_radar::random::uniform_index;

use crate::places::PositionIndex;
use crate::pose::heading_difference;
use crate::split::{FrameRef, Radii, SequencePoses};

/// How tuples are drawn. `Default` is DESIGN.md's `paper` preset.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TupleConfig {
    /// Positives per tuple.
    pub positives: usize,
    /// Negatives per tuple.
    pub negatives: usize,
    /// Distances that make positives and negatives.
    pub radii: Radii,
    /// Largest heading difference of a positive (radians).
    pub max_heading_diff_rad: f64,
    /// With a miner, the hardest negatives are taken from this many random
    /// candidates.
    pub mining_pool: usize,
}

impl Default for TupleConfig {
    fn default() -> Self {
        Self {
            positives: 2,
            negatives: 18,
            radii: Radii::default(),
            max_heading_diff_rad: 60f64.to_radians(),
            mining_pool: 200,
        }
    }
}

impl TupleConfig {
    /// DESIGN.md's `tiny` preset: 2 positives, 4 negatives.
    pub fn tiny() -> Self {
        Self {
            negatives: 4,
            ..Self::default()
        }
    }
}

/// A training tuple.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Tuple {
    /// The query.
    pub query: FrameRef,
    /// Positives (repeated when fewer exist than asked for, so that every
    /// tuple has the same shape).
    pub positives: Vec<FrameRef>,
    /// Negatives.
    pub negatives: Vec<FrameRef>,
    /// A frame far from the query and from every negative.
    pub other_negative: FrameRef,
}

/// Ranks negative candidates for hard-negative mining, e.g. from a cache of
/// descriptors refreshed every few epochs: larger is harder (closer in
/// descriptor space to the query).
pub trait NegativeMiner {
    /// How hard `candidate` is as a negative of `query`.
    fn hardness(&self, query: FrameRef, candidate: FrameRef) -> f64;
}

#[derive(Debug, Clone, Copy)]
struct Frame {
    frame: FrameRef,
    scenario: u32,
    traversal: u32,
    position: [f64; 2],
    yaw: f64,
}

/// Draws tuples over the frames of the training sequences.
#[derive(Debug)]
pub struct TupleSampler {
    frames: Vec<Frame>,
    index: PositionIndex,
    cfg: TupleConfig,
}

impl TupleSampler {
    /// A sampler over the sequences at `train` (indices into `sequences`).
    pub fn new(sequences: &[SequencePoses<'_>], train: &[usize], cfg: TupleConfig) -> Self {
        let mut frames = Vec::new();
        for &s in train {
            let Some(seq) = sequences.get(s) else {
                continue;
            };
            for (scan, pose) in seq.poses.iter().enumerate() {
                frames.push(Frame {
                    frame: FrameRef { sequence: s, scan },
                    scenario: seq.info.scenario,
                    traversal: seq.info.traversal,
                    position: [pose.position[0], pose.position[1]],
                    yaw: pose.yaw(),
                });
            }
        }
        let positions: Vec<[f64; 2]> = frames.iter().map(|f| f.position).collect();
        Self {
            index: PositionIndex::new(&positions),
            frames,
            cfg,
        }
    }

    /// Number of training frames (possible queries).
    pub fn len(&self) -> usize {
        self.frames.len()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// Training frame `i`.
    pub fn frame(&self, i: usize) -> Option<FrameRef> {
        self.frames.get(i).map(|f| f.frame)
    }

    /// The positives of training frame `i` (indices of training frames):
    /// same scenario, within the radius, facing the same way; from other
    /// traversals if any qualify, else from the query's own traversal.
    pub fn positives_of(&self, i: usize) -> Vec<usize> {
        let Some(q) = self.frames.get(i) else {
            return Vec::new();
        };
        let near: Vec<usize> = self
            .index
            .within(q.position, self.cfg.radii.positive_m)
            .into_iter()
            .filter(|&j| {
                let f = &self.frames[j];
                j != i
                    && f.scenario == q.scenario
                    && heading_difference(f.yaw, q.yaw) < self.cfg.max_heading_diff_rad
            })
            .collect();
        let other: Vec<usize> = near
            .iter()
            .copied()
            .filter(|&j| {
                self.frames[j].traversal != q.traversal
                    || self.frames[j].frame.sequence != q.frame.sequence
            })
            .collect();
        if other.is_empty() { near } else { other }
    }

    fn is_negative(&self, a: &Frame, b: &Frame) -> bool {
        let dx = a.position[0] - b.position[0];
        let dy = a.position[1] - b.position[1];
        a.scenario != b.scenario || (dx * dx + dy * dy).sqrt() > self.cfg.radii.negative_m
    }

    /// Draws `places` `[query, positive]` pairs for a batch whose every
    /// other window is a negative (in-batch negatives): queries uniform
    /// over the training frames with a positive, one positive each (as
    /// [`Self::positives_of`] gives them), and every query a negative of
    /// every other pair's query and positive. `None` when 64 draws a
    /// place cannot find one that fits.
    pub fn sample_pairs(&self, places: usize, rng: &mut ChaCha8Rng) -> Option<Vec<[FrameRef; 2]>> {
        self.sample_pairs_mined(places, rng, None)
    }

    /// [`Self::sample_pairs`], with a miner a hard batch: the queries are
    /// drawn from `rows` (training frames the miner knows), the first as
    /// [`Self::sample_pairs`] draws it, each next one the hardest of
    /// `mining_pool` drawn candidates that fit (the largest hardness
    /// against any query taken so far), so that a batch's negatives are
    /// places that look alike. `None` as [`Self::sample_pairs`], or when
    /// no candidate of a pool fits.
    pub fn sample_pairs_mined(
        &self,
        places: usize,
        rng: &mut ChaCha8Rng,
        miner: Option<(&dyn NegativeMiner, &[usize])>,
    ) -> Option<Vec<[FrameRef; 2]>> {
        let n = self.frames.len();
        let f = |k: usize| &self.frames[k];
        // Query `i` and a positive drawn for it, where both are negatives
        // of every frame taken.
        let place = |i: usize, rng: &mut ChaCha8Rng, taken: &[(usize, usize)]| {
            let q = f(i);
            let apart = taken
                .iter()
                .all(|&(a, p)| self.is_negative(q, f(a)) && self.is_negative(q, f(p)));
            if !apart {
                return None;
            }
            let pos = self.positives_of(i);
            let p = *pos.get(uniform_index(rng, pos.len().max(1)))?;
            let fits = taken
                .iter()
                .all(|&(a, b)| self.is_negative(f(p), f(a)) && self.is_negative(f(p), f(b)));
            fits.then_some((i, p))
        };
        let mut taken: Vec<(usize, usize)> = Vec::with_capacity(places);
        for _ in 0..places {
            let pair = match miner {
                None => (0..64).find_map(|_| place(uniform_index(rng, n), rng, &taken))?,
                Some((_, [])) => return None,
                Some((_, rows)) if taken.is_empty() => (0..64)
                    .find_map(|_| place(rows[uniform_index(rng, rows.len())], rng, &taken))?,
                Some((miner, rows)) => {
                    let mut best: Option<(f64, (usize, usize))> = None;
                    for _ in 0..self.cfg.mining_pool.max(1) {
                        let Some(pair) = place(rows[uniform_index(rng, rows.len())], rng, &taken)
                        else {
                            continue;
                        };
                        let h = taken
                            .iter()
                            .map(|&(a, _)| miner.hardness(f(a).frame, f(pair.0).frame))
                            .fold(f64::NEG_INFINITY, f64::max);
                        if best.is_none_or(|(b, _)| h > b) {
                            best = Some((h, pair));
                        }
                    }
                    best?.1
                }
            };
            taken.push(pair);
        }
        Some(
            taken
                .into_iter()
                .map(|(i, p)| [self.frames[i].frame, self.frames[p].frame])
                .collect(),
        )
    }

    /// Draws a tuple for training frame `i`; `None` when it has no positive
    /// or the frames cannot supply enough negatives.
    pub fn sample(
        &self,
        i: usize,
        rng: &mut ChaCha8Rng,
        miner: Option<&dyn NegativeMiner>,
    ) -> Option<Tuple> {
        let q = *self.frames.get(i)?;
        let mut pos = self.positives_of(i);
        if pos.is_empty() {
            return None;
        }
        // Partial Fisher-Yates: the first `take` are a uniform subset.
        let want = self.cfg.positives;
        let take = want.min(pos.len());
        for k in 0..take {
            let j = k + uniform_index(rng, pos.len() - k);
            pos.swap(k, j);
        }
        let mut positives: Vec<FrameRef> =
            pos[..take].iter().map(|&j| self.frames[j].frame).collect();
        while positives.len() < want {
            positives.push(self.frames[pos[uniform_index(rng, take)]].frame);
        }

        let n = self.frames.len();
        let draw_negative = |rng: &mut ChaCha8Rng, taken: &[usize]| -> Option<usize> {
            for _ in 0..64 {
                let j = uniform_index(rng, n);
                if self.is_negative(&q, &self.frames[j]) && !taken.contains(&j) {
                    return Some(j);
                }
            }
            None
        };
        let mut negatives: Vec<usize> = Vec::with_capacity(self.cfg.negatives);
        match miner {
            None => {
                for _ in 0..self.cfg.negatives {
                    negatives.push(draw_negative(rng, &negatives)?);
                }
            }
            Some(miner) => {
                let pool_size = self.cfg.mining_pool.max(self.cfg.negatives);
                let mut pool: Vec<usize> = Vec::with_capacity(pool_size);
                for _ in 0..pool_size {
                    match draw_negative(rng, &pool) {
                        Some(j) => pool.push(j),
                        None => break,
                    }
                }
                if pool.len() < self.cfg.negatives {
                    return None;
                }
                let mut scored: Vec<(f64, usize)> = pool
                    .into_iter()
                    .map(|j| (miner.hardness(q.frame, self.frames[j].frame), j))
                    .collect();
                scored.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
                negatives.extend(scored.iter().take(self.cfg.negatives).map(|&(_, j)| j));
            }
        }
        let other = (0..64).find_map(|_| {
            let j = uniform_index(rng, n);
            let f = &self.frames[j];
            let far = self.is_negative(&q, f)
                && negatives
                    .iter()
                    .all(|&k| self.is_negative(&self.frames[k], f));
            far.then_some(j)
        })?;
        Some(Tuple {
            query: q.frame,
            positives,
            negatives: negatives.iter().map(|&j| self.frames[j].frame).collect(),
            other_negative: self.frames[other].frame,
        })
    }
}
