//! AutoPlace's RCS-histogram re-ranking: the top candidates of the
//! descriptor search re-ordered by `alpha KL(q || c) + (1 - alpha) d`,
//! where `KL` compares the query scan's and the candidate scan's histograms
//! of RCS and `d` is the descriptor distance. Without tensors: a histogram
//! is computed once per scan and kept beside its descriptor.

use serde::{Deserialize, Serialize};
use tdfa_radar::RadarScan;

use crate::error::{Error, Result, check_interval, check_positive};

/// Added to every bin before normalising, as AutoPlace does, so that an
/// empty bin does not make the divergence infinite.
pub const BIN_FLOOR: f64 = 1e-5;

/// The histogram's bins and the blend.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RcsRerankConfig {
    /// `[min, max)` of the bins (dBsm); a value outside counts in the end
    /// bin on its side.
    pub range_dbsm: [f64; 2],
    /// The bins' width (dBsm).
    pub bin_dbsm: f64,
    /// The divergence's weight in the blended score, in [0, 1]; 0 keeps the
    /// descriptor order.
    pub alpha: f64,
}

impl Default for RcsRerankConfig {
    fn default() -> Self {
        Self {
            range_dbsm: [-20.0, 40.0],
            bin_dbsm: 1.0,
            alpha: 0.1,
        }
    }
}

impl RcsRerankConfig {
    /// Checks every value.
    pub fn validate(&self) -> Result<()> {
        check_interval("range_dbsm", self.range_dbsm)?;
        check_positive("bin_dbsm", self.bin_dbsm, "width")?;
        if !(0.0..=1.0).contains(&self.alpha) {
            return Err(Error::InvalidConfig {
                key: "alpha",
                reason: format!("{} is not in [0, 1]", self.alpha),
            });
        }
        Ok(())
    }

    /// The number of bins.
    pub fn bins(&self) -> usize {
        ((self.range_dbsm[1] - self.range_dbsm[0]) / self.bin_dbsm)
            .ceil()
            .max(1.0) as usize
    }
}

/// One scan's normalised RCS histogram.
#[derive(Debug, Clone, PartialEq)]
pub struct RcsHistogram {
    /// Bin shares with [`BIN_FLOOR`] added, summing to 1.
    pub shares: Vec<f64>,
    /// Points counted (those with a finite RCS).
    pub points: usize,
}

impl RcsHistogram {
    /// The histogram of `scan`'s RCS values.
    pub fn of(scan: &RadarScan, cfg: &RcsRerankConfig) -> Self {
        let n = cfg.bins();
        let mut counts = vec![0.0; n];
        let mut points = 0;
        for &r in scan.rcs() {
            if !r.is_finite() {
                continue;
            }
            let b = ((f64::from(r) - cfg.range_dbsm[0]) / cfg.bin_dbsm).floor();
            counts[b.clamp(0.0, (n - 1) as f64) as usize] += 1.0;
            points += 1;
        }
        let total: f64 = counts.iter().map(|c| c + BIN_FLOOR).sum();
        Self {
            shares: counts.iter().map(|c| (c + BIN_FLOOR) / total).collect(),
            points,
        }
    }

    /// `KL(self || other)`; histograms of other bins are an error.
    pub fn kl(&self, other: &Self) -> Result<f64> {
        if self.shares.len() != other.shares.len() {
            return Err(Error::Mismatch(format!(
                "histograms of {} and {} bins",
                self.shares.len(),
                other.shares.len()
            )));
        }
        Ok(self
            .shares
            .iter()
            .zip(&other.shares)
            .map(|(p, q)| p * (p / q).ln())
            .sum())
    }
}

/// The candidates `(index, descriptor distance)` re-ordered by the blended
/// score, ascending, each with it; `histogram(index)` gives a candidate's
/// histogram. Ties keep the descriptor order.
pub fn rerank<'a>(
    query: &RcsHistogram,
    candidates: &[(usize, f64)],
    histogram: impl Fn(usize) -> Option<&'a RcsHistogram>,
    cfg: &RcsRerankConfig,
) -> Result<Vec<(usize, f64)>> {
    cfg.validate()?;
    let mut scored = candidates
        .iter()
        .map(|&(index, d)| {
            let h = histogram(index)
                .ok_or_else(|| Error::Mismatch(format!("no histogram for candidate {index}")))?;
            Ok((index, cfg.alpha * query.kl(h)? + (1.0 - cfg.alpha) * d))
        })
        .collect::<Result<Vec<_>>>()?;
    scored.sort_by(|a, b| a.1.total_cmp(&b.1));
    Ok(scored)
}
