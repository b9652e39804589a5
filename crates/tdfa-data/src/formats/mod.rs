//! Readers of public radar formats, each strict and bounded: a typed error
//! with the file and byte offset, and no allocation beyond what the file
//! holds. So far: View-of-Delft radar scans, KITTI calibration and VoD
//! poses; aiMotive radar frames and calibration; PCD (ascii, binary,
//! binary_compressed; nuScenes radar fields); TUM, KITTI and GPS poses;
//! scan times (`times.txt`).

pub mod aimotive;
pub mod mcap;
pub mod pcd;
pub mod poses;
pub mod ros;
pub mod rosbag;
pub mod times;
pub mod vod;

use std::path::Path;

use tdfa_radar::{RadarPoint, RadarScan};

use crate::error::{Error, Result};

/// Which fields of a point cloud (PCD fields, ROS PointCloud2 fields or
/// PointCloud channels) become the range rate and the RCS.
#[derive(Debug, Clone, PartialEq)]
pub enum FieldMap {
    /// A range-rate field and an RCS-like field, by name (the first name
    /// present wins; a missing RCS reads as 0).
    Named {
        /// Candidate names of the range rate, e.g. `velocity`, `doppler`.
        doppler: Vec<String>,
        /// Candidate names of the RCS, e.g. `rcs`, `intensity`, `power`.
        rcs: Vec<String>,
    },
    /// nuScenes radar: `v_r = (x vx + y vy) / |(x, y)|` from the named
    /// velocity fields (`vx_comp`/`vy_comp` for ego-compensated, `vx`/`vy`
    /// for raw), and `rcs`.
    NuScenes {
        /// The x velocity field.
        vx: String,
        /// The y velocity field.
        vy: String,
    },
}

impl Default for FieldMap {
    fn default() -> Self {
        Self::Named {
            doppler: ["velocity", "doppler", "v_r", "vel", "radial_velocity"]
                .map(String::from)
                .to_vec(),
            rcs: ["rcs", "intensity", "power", "snr"]
                .map(String::from)
                .to_vec(),
        }
    }
}

/// Reads all of `r` but never more than `want + 1` bytes, so that a
/// decompression bomb cannot allocate past the chunk's declared size.
pub(crate) fn bounded_decode(r: impl std::io::Read, want: u64) -> std::io::Result<Vec<u8>> {
    use std::io::Read;
    let mut out = Vec::with_capacity(want.min(1 << 20) as usize);
    r.take(want + 1).read_to_end(&mut out)?;
    Ok(out)
}

pub(crate) fn find_field(names: &[&str], wanted: &[String]) -> Option<usize> {
    // The first candidate present wins, matched without regard to case
    // (NTU4DRadLM's channels are `Doppler`, `Power`).
    wanted
        .iter()
        .find_map(|w| names.iter().position(|n| n.eq_ignore_ascii_case(w)))
}

impl FieldMap {
    /// The scan of `n` points whose fields are `names`, read through
    /// `get(point, field)`: x and y required, z 0 when absent, the range rate
    /// and the RCS by this map (names compared without regard to case, the
    /// first candidate present winning; a missing RCS reads as 0). The one
    /// place a map is applied, for PCD files and ROS messages alike; `base`
    /// is the offset that errors name.
    pub(crate) fn build_scan(
        &self,
        path: &Path,
        base: u64,
        names: &[&str],
        n: usize,
        stamp: f64,
        get: impl Fn(usize, usize) -> f64,
    ) -> Result<RadarScan> {
        let map = self;
        let need = |name: &str| {
            names.iter().position(|f| *f == name).ok_or_else(|| {
                Error::corrupt(path, base, format!("no field `{name}` in {names:?}"))
            })
        };
        let (ix, iy) = (need("x")?, need("y")?);
        let iz = names.iter().position(|f| *f == "z");
        let (doppler, rcs) = match map {
            FieldMap::Named { doppler, rcs } => {
                let d = find_field(names, doppler).ok_or_else(|| {
                    Error::corrupt(
                        path,
                        base,
                        format!("no Doppler field among {doppler:?} in {names:?}"),
                    )
                })?;
                (Some(d), find_field(names, rcs))
            }
            FieldMap::NuScenes { .. } => (None, find_field(names, &["rcs".to_string()])),
        };
        let velocity = match map {
            FieldMap::NuScenes { vx, vy } => Some((need(vx)?, need(vy)?)),
            FieldMap::Named { .. } => None,
        };
        let mut scan = RadarScan::with_capacity(n, stamp);
        for p in 0..n {
            let (x, y) = (get(p, ix), get(p, iy));
            let z = iz.map_or(0.0, |k| get(p, k));
            let v_r = match (doppler, velocity) {
                (Some(k), _) => get(p, k),
                (None, Some((kx, ky))) => {
                    let r = (x * x + y * y).sqrt();
                    if r > 0.0 {
                        (x * get(p, kx) + y * get(p, ky)) / r
                    } else {
                        f64::NAN
                    }
                }
                (None, None) => f64::NAN,
            };
            scan.push(RadarPoint {
                x: x as f32,
                y: y as f32,
                z: z as f32,
                v_r: v_r as f32,
                rcs: rcs.map_or(0.0, |k| get(p, k)) as f32,
            });
        }
        Ok(scan)
    }
}

/// The names in `dir` that start with `prefix` and end with `suffix`,
/// with both cut off, sorted (the frame lists of the folder formats).
pub(crate) fn names_in(dir: &Path, prefix: &str, suffix: &str) -> Result<Vec<String>> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .map_err(|e| Error::io(dir, e))?
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            e.file_name()
                .to_str()
                .and_then(|n| n.strip_prefix(prefix))
                .and_then(|n| n.strip_suffix(suffix))
                .map(str::to_string)
        })
        .collect();
    names.sort();
    Ok(names)
}

/// A file's text, or a typed error (UTF-8 is required).
pub(crate) fn text(path: &Path) -> Result<String> {
    let bytes = crate::fsutil::read(path)?;
    String::from_utf8(bytes)
        .map_err(|e| Error::corrupt(path, e.utf8_error().valid_up_to() as u64, "not UTF-8"))
}

/// JSON parsed with the error's position turned into a byte offset.
pub(crate) fn json(path: &Path, text: &str) -> Result<serde_json::Value> {
    serde_json::from_str(text).map_err(|e| {
        let offset: usize = text
            .split_inclusive('\n')
            .take(e.line().saturating_sub(1))
            .map(str::len)
            .sum::<usize>()
            + e.column().saturating_sub(1);
        Error::corrupt(path, offset as u64, format!("JSON: {e}"))
    })
}

/// Whitespace-separated finite numbers of one line.
pub(crate) fn numbers(path: &Path, offset: u64, line: &str) -> Result<Vec<f64>> {
    line.split_whitespace()
        .map(|w| {
            w.parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| {
                    Error::corrupt(path, offset, format!("`{w}` is not a finite number"))
                })
        })
        .collect()
}

/// Lines with their byte offsets.
pub(crate) fn lines(text: &str) -> impl Iterator<Item = (u64, &str)> {
    let mut offset = 0u64;
    text.split_inclusive('\n').map(move |l| {
        let at = offset;
        offset += l.len() as u64;
        (at, l.trim_end_matches(['\n', '\r']))
    })
}

/// A row-major 3 x 3 rotation to a unit quaternion `[qx, qy, qz, qw]`.
pub fn quaternion_from_rotation(r: &[[f64; 3]; 3]) -> [f64; 4] {
    let trace = r[0][0] + r[1][1] + r[2][2];
    let q = if trace > 0.0 {
        let s = (trace + 1.0).sqrt() * 2.0;
        [
            (r[2][1] - r[1][2]) / s,
            (r[0][2] - r[2][0]) / s,
            (r[1][0] - r[0][1]) / s,
            0.25 * s,
        ]
    } else if r[0][0] > r[1][1] && r[0][0] > r[2][2] {
        let s = (1.0 + r[0][0] - r[1][1] - r[2][2]).sqrt() * 2.0;
        [
            0.25 * s,
            (r[0][1] + r[1][0]) / s,
            (r[0][2] + r[2][0]) / s,
            (r[2][1] - r[1][2]) / s,
        ]
    } else if r[1][1] > r[2][2] {
        let s = (1.0 + r[1][1] - r[0][0] - r[2][2]).sqrt() * 2.0;
        [
            (r[0][1] + r[1][0]) / s,
            0.25 * s,
            (r[1][2] + r[2][1]) / s,
            (r[0][2] - r[2][0]) / s,
        ]
    } else {
        let s = (1.0 + r[2][2] - r[0][0] - r[1][1]).sqrt() * 2.0;
        [
            (r[0][2] + r[2][0]) / s,
            (r[1][2] + r[2][1]) / s,
            0.25 * s,
            (r[1][0] - r[0][1]) / s,
        ]
    };
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    q.map(|v| v / n)
}
