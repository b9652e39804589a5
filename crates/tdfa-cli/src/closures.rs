//! What `tdfa eval --verify`, `tdfa map build --verify` and `tdfa map
//! query --verify` share: the verification's settings, the threshold
//! calibrated on a split that is never the test queries, and the g2o
//! writer of accepted closures.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Result, bail};
use serde::{Deserialize, Serialize};
use tdfa::closure::{ClosureConfig, calibrate};
use tdfa::data::{Dataset, Sequence};
use tdfa::verify::{Se2, VerifyConfig};
use tdfa::{DescribePath, Describer};

/// The verification's settings on the command line.
#[derive(clap::Args, Clone)]
pub(crate) struct VerifyArgs {
    /// Verify candidates geometrically: each query's top `--verify-top`
    /// registered against their static points, re-ranked, accepted above
    /// a threshold calibrated on the dataset's validation split (or its
    /// training sequences' revisits), never on the test queries.
    #[arg(long)]
    pub(crate) verify: bool,
    /// Candidates verified per query.
    #[arg(long, default_value_t = 5, requires = "verify")]
    pub(crate) verify_top: usize,
    /// The acceptance threshold instead of calibrating one (e.g. one
    /// calibrated on another dataset of the same sensor).
    #[arg(long, requires = "verify")]
    pub(crate) min_score: Option<f64>,
    /// The verification's inlier distance (m; default tdfa-verify's).
    #[arg(long, requires = "verify")]
    pub(crate) inlier_distance_m: Option<f64>,
    /// The verification's bound on the inliers' RMS residual (m).
    #[arg(long, requires = "verify")]
    pub(crate) max_rmse_m: Option<f64>,
}

/// The settings a map keeps, so that its queries verify as it was
/// calibrated.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub(crate) struct Settings {
    pub(crate) top_k: usize,
    pub(crate) min_score: f64,
    pub(crate) inlier_distance_m: f64,
    pub(crate) max_rmse_m: f64,
    /// How `min_score` was found (the calibration's record, or "given").
    pub(crate) calibration: serde_json::Value,
}

impl Settings {
    pub(crate) fn verify(&self) -> VerifyConfig {
        VerifyConfig {
            inlier_distance_m: self.inlier_distance_m,
            max_rmse_m: self.max_rmse_m,
            ..VerifyConfig::default()
        }
    }

    pub(crate) fn closures(&self) -> ClosureConfig {
        ClosureConfig {
            top_k: self.top_k,
            min_score: self.min_score,
        }
    }
}

impl VerifyArgs {
    /// The settings: the given threshold, or one calibrated with `model`
    /// on the calibration split of `ds` (its sequences `seqs`, every
    /// `stride`-th query, the front end seeded by `seed`).
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn settings(
        &self,
        model: &Describer,
        ds: &Dataset,
        seqs: &[Sequence],
        stride: usize,
        seed: u64,
        path: DescribePath,
        bars: &mut crate::progress::Bars,
    ) -> Result<Settings> {
        let d = VerifyConfig::default();
        let verify = VerifyConfig {
            inlier_distance_m: self.inlier_distance_m.unwrap_or(d.inlier_distance_m),
            max_rmse_m: self.max_rmse_m.unwrap_or(d.max_rmse_m),
            ..d
        };
        verify.validate()?;
        let mut closures = ClosureConfig {
            top_k: self.verify_top,
            min_score: self.min_score.unwrap_or(0.0),
        };
        closures.validate()?;
        let calibration = match self.min_score {
            Some(m) => serde_json::json!({"min_score": m, "given": true}),
            None => {
                let radii = tdfa::data::Radii::default();
                let Some((cal, what)) =
                    tdfa::eval::EvalPlan::calibration_sets(seqs, ds.manifest(), radii, stride)
                else {
                    bail!(
                        "{}: no split to calibrate the verification on (no validation sequences, no training sequence that revisits its scenario); give --min-score",
                        ds.root().display()
                    );
                };
                let (_, _, sets) = model.evaluate_verified(
                    seqs,
                    &cal,
                    "calibration",
                    seed,
                    path,
                    &verify,
                    &closures,
                    bars,
                )?;
                let names: Vec<String> = cal
                    .sets
                    .iter()
                    .filter(|s| s.name != "All")
                    .map(|s| s.name.clone())
                    .collect();
                let samples: Vec<_> = sets
                    .iter()
                    .filter(|s| s.name == "All")
                    .flat_map(|s| s.samples.iter().copied())
                    .collect();
                let c = calibrate(&samples, names);
                closures.min_score = c.min_score;
                let mut v = serde_json::to_value(&c)?;
                v["split"] = serde_json::json!(what);
                v
            }
        };
        Ok(Settings {
            top_k: closures.top_k,
            min_score: closures.min_score,
            inlier_distance_m: verify.inlier_distance_m,
            max_rmse_m: verify.max_rmse_m,
            calibration,
        })
    }
}

/// One vertex of a g2o pose graph.
pub(crate) struct Vertex {
    pub(crate) id: usize,
    pub(crate) pose: Se2,
}

/// One edge: `to`'s pose in `from`'s frame, with its information matrix
/// of (x, y, yaw).
pub(crate) struct Edge {
    pub(crate) from: usize,
    pub(crate) to: usize,
    pub(crate) measurement: Se2,
    pub(crate) information: [[f64; 3]; 3],
}

/// The information of an odometry edge from the sequence's poses: 10 cm
/// and 1 deg standard deviations, a documented choice (the poses carry no
/// covariance).
pub(crate) const ODOMETRY_INFORMATION: [[f64; 3]; 3] = {
    let yaw_sd = std::f64::consts::PI / 180.0;
    [
        [100.0, 0.0, 0.0],
        [0.0, 100.0, 0.0],
        [0.0, 0.0, 1.0 / (yaw_sd * yaw_sd)],
    ]
};

/// g2o's 2D format: `VERTEX_SE2 id x y theta`, then `EDGE_SE2 i j dx dy
/// dtheta` and the upper triangle of the information (I11 I12 I13 I22 I23
/// I33), which g2o, GTSAM's `readG2o` and most pose-graph tools read.
pub(crate) fn write_g2o(path: &Path, vertices: &[Vertex], edges: &[Edge]) -> Result<()> {
    let mut s = String::new();
    for v in vertices {
        let p = v.pose;
        writeln!(s, "VERTEX_SE2 {} {:.6} {:.6} {:.6}", v.id, p.x, p.y, p.yaw)?;
    }
    for e in edges {
        let (m, i) = (e.measurement, e.information);
        writeln!(
            s,
            "EDGE_SE2 {} {} {:.6} {:.6} {:.6} {:.6} {:.6} {:.6} {:.6} {:.6} {:.6}",
            e.from, e.to, m.x, m.y, m.yaw, i[0][0], i[0][1], i[0][2], i[1][1], i[1][2], i[2][2]
        )?;
    }
    tdfa::data::fsutil::write_atomic(path, s.as_bytes())
        .map_err(|e| anyhow::anyhow!("writing {}: {e}", path.display()))?;
    Ok(())
}
