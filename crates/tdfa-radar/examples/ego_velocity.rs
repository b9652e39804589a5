//! Ego-velocity and dynamic point removal on one radar scan.
//!
//! ```text
//! cargo run --release -p tdfa-radar --example ego_velocity               # a synthetic scan
//! cargo run --release -p tdfa-radar --example ego_velocity -- 00549.bin  # a View-of-Delft scan
//! ```
//!
//! A View-of-Delft radar `.bin` holds N x 7 little-endian f32 (x, y, z, RCS,
//! v_r, v_r_compensated, time); its `v_r - v_r_compensated` is the Doppler of
//! the radar's own motion, so the example also prints the ground truth.

#[path = "../tests/radar/truth.rs"]
mod truth;

use std::time::Instant;

use anyhow::Result;
use tdfa_radar::synthetic::{SyntheticScanConfig, synthetic_scan};
use tdfa_radar::{EgoVelocityEstimator, remove_dynamic_points, scan_rng};

fn main() -> Result<()> {
    let (scan, truth, what) = match std::env::args_os().nth(1) {
        Some(path) => {
            let path = std::path::PathBuf::from(path);
            let vod = tdfa_data::formats::vod::read_radar_bin(&path, 0.0)?;
            let truth = truth::ego_velocity_truth(&vod);
            (vod.scan, truth, path.display().to_string())
        }
        None => {
            let s = synthetic_scan(&SyntheticScanConfig::default(), &mut scan_rng(1, 0));
            let what = "a synthetic scan (500 points, 30 % on moving objects, 0.05 m/s noise)";
            (s.scan, Some(s.ego_velocity), what.to_string())
        }
    };
    println!("{what}: {} points", scan.len());

    let estimator = EgoVelocityEstimator::new(Default::default())?;
    let started = Instant::now();
    let dpr = remove_dynamic_points(&scan, &estimator, &mut scan_rng(0, 0))?;
    let elapsed = started.elapsed();
    let e = &dpr.ego_velocity;
    let sd = [0, 1, 2].map(|k| e.covariance[k][k].sqrt());
    println!(
        "ego-velocity (radar frame): [{:.3}, {:.3}, {:.3}] m/s, standard deviation [{:.3}, {:.3}, {:.3}]",
        e.velocity[0], e.velocity[1], e.velocity[2], sd[0], sd[1], sd[2]
    );
    if let Some(t) = truth {
        let err = (0..3)
            .map(|k| (e.velocity[k] - t[k]).powi(2))
            .sum::<f64>()
            .sqrt();
        println!(
            "ground truth: [{:.3}, {:.3}, {:.3}] m/s, error {err:.4} m/s",
            t[0], t[1], t[2]
        );
    }
    println!(
        "{} static, {} dynamic, {} unusable points; {} RANSAC iterations, residual RMS {:.3} m/s, condition number {:.1}, {:?}; {:.1} us",
        dpr.split.static_indices.len(),
        dpr.split.dynamic_indices.len(),
        dpr.split.invalid_indices.len(),
        e.iterations,
        e.residual_rms_mps,
        e.condition_number,
        e.observability,
        elapsed.as_secs_f64() * 1e6
    );
    Ok(())
}
