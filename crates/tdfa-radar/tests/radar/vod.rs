//! A small View-of-Delft radar reader for tests and the example, until
//! tdfa-data has the real one: `.bin` files of N x 7 little-endian f32
//! (x, y, z, RCS, v_r, v_r_compensated, time).

use std::path::Path;

use anyhow::{Context, bail};
use tdfa_radar::{RadarPoint, RadarScan};

/// One VoD scan and its ego-compensated range rates.
pub(crate) struct VodScan {
    pub(crate) scan: RadarScan,
    pub(crate) v_r_compensated: Vec<f32>,
}

impl VodScan {
    /// The ground-truth ego-velocity: `v_r - v_r_compensated` is exactly the
    /// Doppler of the radar's own motion, so a least-squares fit over all
    /// points recovers it (`None` for a degenerate scan).
    pub(crate) fn ego_velocity_truth(&self) -> Option<[f64; 3]> {
        let ego_doppler: Vec<f32> = self
            .scan
            .v_r()
            .iter()
            .zip(&self.v_r_compensated)
            .map(|(v, c)| v - c)
            .collect();
        least_squares_ego(&self.scan, &ego_doppler)
    }
}

/// Least squares of `ego_doppler = -u . v` over all points (normal
/// equations), written out here so that the ground truth does not come from
/// the code under test.
fn least_squares_ego(scan: &RadarScan, ego_doppler: &[f32]) -> Option<[f64; 3]> {
    let mut m = [[0.0f64; 3]; 3];
    let mut b = [0.0f64; 3];
    for (i, &d) in ego_doppler.iter().enumerate() {
        let p = [scan.x()[i], scan.y()[i], scan.z()[i]].map(f64::from);
        let r = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
        if !(r > 1e-3 && d.is_finite()) {
            continue;
        }
        let u = p.map(|c| c / r);
        for k in 0..3 {
            b[k] -= u[k] * f64::from(d);
            for l in 0..3 {
                m[k][l] += u[k] * u[l];
            }
        }
    }
    // Gaussian elimination on the 3 x 3 system.
    for col in 0..3 {
        let piv = (col..3).max_by(|&i, &j| m[i][col].abs().total_cmp(&m[j][col].abs()))?;
        m.swap(col, piv);
        b.swap(col, piv);
        if m[col][col].abs() < 1e-12 {
            return None;
        }
        for row in col + 1..3 {
            let f = m[row][col] / m[col][col];
            for k in col..3 {
                m[row][k] -= f * m[col][k];
            }
            b[row] -= f * b[col];
        }
    }
    let mut v = [0.0; 3];
    for row in (0..3).rev() {
        let s: f64 = (row + 1..3).map(|k| m[row][k] * v[k]).sum();
        v[row] = (b[row] - s) / m[row][row];
    }
    Some(v)
}

pub(crate) fn read_vod_bin(path: &Path) -> anyhow::Result<VodScan> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    const RECORD: usize = 7 * 4;
    if bytes.len() % RECORD != 0 {
        bail!(
            "{}: {} bytes is not a whole number of {RECORD}-byte points (a partial point at byte {})",
            path.display(),
            bytes.len(),
            bytes.len() - bytes.len() % RECORD
        );
    }
    let mut scan = RadarScan::with_capacity(bytes.len() / RECORD, 0.0);
    let mut v_r_compensated = Vec::with_capacity(bytes.len() / RECORD);
    for rec in bytes.chunks_exact(RECORD) {
        let f: Vec<f32> = rec
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        scan.push(RadarPoint {
            x: f[0],
            y: f[1],
            z: f[2],
            v_r: f[4],
            rcs: f[3],
        });
        v_r_compensated.push(f[5]);
    }
    Ok(VodScan {
        scan,
        v_r_compensated,
    })
}
