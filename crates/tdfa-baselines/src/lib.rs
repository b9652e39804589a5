//! Non-learned baselines of the paper's Table I, evaluated by the same code
//! as the model. First: ScanContext (Kim and Kim, IROS 2018) adapted to a
//! forward-looking radar.
//!
//! A [`ScanContext`] is a polar grid over the radar's azimuth span (not a
//! full circle) with, per bin, the highest point (or the strongest RCS).
//! Its ring key (occupancy per ring) is invariant to heading and picks
//! candidates from a [`tdfa_retrieval::DescriptorIndex`]; the full distance
//! compares columns under the best azimuth shift, over the columns that
//! overlap.
//!
//! ```
//! use tdfa_baselines::{ScanContextConfig, ScanContext};
//! use tdfa_radar::{RadarPoint, RadarScan};
//!
//! let pts: Vec<RadarPoint> = (0..50)
//!     .map(|i| RadarPoint { x: 5.0 + i as f32, y: (i as f32 * 0.7).sin() * 10.0, z: 1.0, v_r: 0.0, rcs: 5.0 })
//!     .collect();
//! let cfg = ScanContextConfig::default();
//! let a = ScanContext::new(&RadarScan::from_points(&pts, 0.0), &cfg);
//! assert!(a.distance(&a, &cfg) < 1e-6);
//! ```

use rayon::prelude::*;
use tdfa_radar::RadarScan;
use tdfa_retrieval::{Backend, DescriptorIndex, Exclude};

/// What a bin holds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum BinValue {
    /// The highest point's height plus `offset_m` (so that points below the
    /// radar still count); 0 for an empty bin.
    MaxHeight {
        /// Added to z (m).
        offset_m: f32,
    },
    /// The strongest RCS above `floor_db` (dB over the floor); 0 for empty.
    MaxRcs {
        /// RCS mapped to 0 (dBsm).
        floor_db: f32,
    },
}

/// ScanContext settings.
#[derive(Debug, Clone, PartialEq)]
pub struct ScanContextConfig {
    /// Rings from the radar out to `max_range_m`.
    pub rings: usize,
    /// Sectors across the azimuth span.
    pub sectors: usize,
    /// Largest range (m).
    pub max_range_m: f32,
    /// Half the azimuth span (rad).
    pub half_fov_rad: f32,
    /// What a bin holds.
    pub value: BinValue,
    /// Largest column shift tried (sectors), each way.
    pub max_shift: usize,
    /// Candidates taken by ring key before the full distance.
    pub candidates: usize,
}

impl Default for ScanContextConfig {
    fn default() -> Self {
        Self {
            rings: 20,
            sectors: 40,
            max_range_m: 70.0,
            half_fov_rad: 56f32.to_radians(),
            value: BinValue::MaxHeight { offset_m: 3.0 },
            max_shift: 6,
            candidates: 25,
        }
    }
}

/// A scan's context: `rings x sectors`, row-major by ring.
#[derive(Debug, Clone, PartialEq)]
pub struct ScanContext {
    rings: usize,
    sectors: usize,
    bins: Vec<f32>,
}

impl ScanContext {
    /// The context of a scan (radar frame). Non-finite points and points
    /// outside the range or the span are skipped.
    pub fn new(scan: &RadarScan, cfg: &ScanContextConfig) -> Self {
        let (rings, sectors) = (cfg.rings.max(1), cfg.sectors.max(1));
        let mut bins = vec![0.0f32; rings * sectors];
        for p in scan.points() {
            if p.defect().is_some() {
                continue;
            }
            let r = (p.x * p.x + p.y * p.y).sqrt();
            let az = p.y.atan2(p.x);
            if r >= cfg.max_range_m || az.abs() >= cfg.half_fov_rad {
                continue;
            }
            let ring = ((r / cfg.max_range_m) * rings as f32) as usize;
            let sector =
                (((az + cfg.half_fov_rad) / (2.0 * cfg.half_fov_rad)) * sectors as f32) as usize;
            let v = match cfg.value {
                BinValue::MaxHeight { offset_m } => (p.z + offset_m).max(1e-3),
                BinValue::MaxRcs { floor_db } => (p.rcs - floor_db).max(1e-3),
            };
            let b = &mut bins[ring.min(rings - 1) * sectors + sector.min(sectors - 1)];
            *b = b.max(v);
        }
        Self {
            rings,
            sectors,
            bins,
        }
    }

    /// The ring key: the share of occupied bins per ring (heading-invariant).
    pub fn ring_key(&self) -> Vec<f32> {
        self.bins
            .chunks(self.sectors)
            .map(|ring| ring.iter().filter(|&&v| v > 0.0).count() as f32 / self.sectors as f32)
            .collect()
    }

    fn column(&self, s: usize, out: &mut [f32]) {
        for (r, o) in out.iter_mut().enumerate() {
            *o = self.bins[r * self.sectors + s];
        }
    }

    /// ScanContext's distance: `1 - mean cosine` of the columns that are
    /// non-empty in both, under the best shift within `max_shift`; 1 when
    /// no columns overlap.
    pub fn distance(&self, other: &Self, cfg: &ScanContextConfig) -> f32 {
        if self.rings != other.rings || self.sectors != other.sectors {
            return 1.0;
        }
        let n = self.sectors as isize;
        let mut a = vec![0.0f32; self.rings];
        let mut b = vec![0.0f32; self.rings];
        let mut best = 1.0f32;
        let max_shift = cfg.max_shift.min(self.sectors.saturating_sub(1)) as isize;
        for shift in -max_shift..=max_shift {
            let (mut sum, mut count) = (0.0f32, 0usize);
            for s in 0..n {
                let t = s + shift;
                if !(0..n).contains(&t) {
                    continue;
                }
                self.column(s as usize, &mut a);
                other.column(t as usize, &mut b);
                let (na, nb) = (
                    a.iter().map(|v| v * v).sum::<f32>(),
                    b.iter().map(|v| v * v).sum::<f32>(),
                );
                if na == 0.0 || nb == 0.0 {
                    continue;
                }
                let dot: f32 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
                sum += dot / (na.sqrt() * nb.sqrt());
                count += 1;
            }
            if count > 0 {
                best = best.min(1.0 - sum / count as f32);
            }
        }
        best
    }
}

/// A database of scan contexts searched by ring key, then by the full distance.
#[derive(Debug)]
pub struct ScanContextDatabase {
    cfg: ScanContextConfig,
    contexts: Vec<ScanContext>,
    keys: DescriptorIndex,
}

/// Errors of the baselines.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// From the retrieval index.
    #[error(transparent)]
    Retrieval(#[from] tdfa_retrieval::Error),
}

impl ScanContextDatabase {
    /// Builds the database of `scans` (owned or borrowed).
    pub fn new<S: std::borrow::Borrow<RadarScan> + Sync>(
        scans: &[S],
        cfg: ScanContextConfig,
    ) -> Result<Self, Error> {
        let contexts: Vec<ScanContext> = scans
            .par_iter()
            .map(|s| ScanContext::new(s.borrow(), &cfg))
            .collect();
        let flat: Vec<f32> = contexts.iter().flat_map(|c| c.ring_key()).collect();
        let keys = DescriptorIndex::from_batch(cfg.rings.max(1), &flat, None, Backend::Flat)?;
        Ok(Self {
            cfg,
            contexts,
            keys,
        })
    }

    /// The `k` best database entries for `scan`, as `(index, distance)`.
    pub fn query(&self, scan: &RadarScan, k: usize) -> Result<Vec<(usize, f32)>, Error> {
        let q = ScanContext::new(scan, &self.cfg);
        let cands = self
            .keys
            .search(&q.ring_key(), self.cfg.candidates.max(k), Exclude::None)?;
        let mut scored: Vec<(usize, f32)> = cands
            .iter()
            .map(|n| (n.index, q.distance(&self.contexts[n.index], &self.cfg)))
            .collect();
        scored.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
        scored.truncate(k);
        Ok(scored)
    }
}
