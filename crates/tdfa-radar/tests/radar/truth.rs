//! Ground truth for View-of-Delft scans, written out here so that it does
//! not come from the code under test; shared with the example. The scans
//! themselves come from `tdfa_data::formats::vod`.

use tdfa_data::formats::vod::VodRadarScan;
use tdfa_radar::RadarScan;

/// The ground-truth ego-velocity: `v_r - v_r_compensated` is exactly the
/// Doppler of the radar's own motion, so a least-squares fit over all points
/// recovers it (`None` for a degenerate scan).
pub(crate) fn ego_velocity_truth(vod: &VodRadarScan) -> Option<[f64; 3]> {
    least_squares_ego(&vod.scan, &vod.ego_doppler())
}

/// Least squares of `ego_doppler = -u . v` over all points (normal
/// equations), written out here so that the ground truth does not come from
/// the code under test.
pub(crate) fn least_squares_ego(scan: &RadarScan, ego_doppler: &[f32]) -> Option<[f64; 3]> {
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
