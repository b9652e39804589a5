//! The small CSV files of a sequence: `poses.csv` (timestamp, x, y, z, qx,
//! qy, qz, qw) and `ego_velocity.csv` (timestamp, vx, vy, vz). Strict: the
//! header must match, every row has the right number of finite numbers.

use std::fmt::Write as _;
use std::path::Path;

use crate::error::{Error, Result};
use crate::fsutil::{read, write_atomic};
use crate::pose::Pose;

/// Header line of `poses.csv`.
pub const POSES_HEADER: &str = "timestamp,x,y,z,qx,qy,qz,qw";
/// Header line of `ego_velocity.csv`.
pub const EGO_HEADER: &str = "timestamp,vx,vy,vz";

/// Rows of `N` finite numbers under `header`.
/// Each row comes with the byte offset of its line.
fn parse_rows<const N: usize>(
    path: &Path,
    text: &str,
    header: &str,
) -> Result<Vec<(u64, [f64; N])>> {
    let mut rows = Vec::new();
    let mut offset = 0u64;
    let mut lines = text.split_inclusive('\n');
    match lines.next() {
        Some(first) if first.trim_end() == header => offset += first.len() as u64,
        _ => {
            return Err(Error::corrupt(
                path,
                0,
                format!("expected the header `{header}`"),
            ));
        }
    }
    for line in lines {
        let here = offset;
        offset += line.len() as u64;
        let line = line.trim_end();
        if line.is_empty() {
            continue;
        }
        let mut row = [0.0; N];
        let mut fields = line.split(',');
        for (k, v) in row.iter_mut().enumerate() {
            let field = fields
                .next()
                .ok_or_else(|| Error::corrupt(path, here, format!("{} fields, expected {N}", k)))?;
            *v = field.trim().parse::<f64>().map_err(|_| {
                Error::corrupt(
                    path,
                    here,
                    format!("field {} `{field}` is not a number", k + 1),
                )
            })?;
            if !v.is_finite() {
                return Err(Error::corrupt(
                    path,
                    here,
                    format!("field {} is not finite", k + 1),
                ));
            }
        }
        if fields.next().is_some() {
            return Err(Error::corrupt(path, here, format!("more than {N} fields")));
        }
        rows.push((here, row));
    }
    Ok(rows)
}

/// Reads `poses.csv`.
pub fn read_poses(path: &Path) -> Result<Vec<Pose>> {
    let bytes = read(path)?;
    let text = std::str::from_utf8(&bytes)
        .map_err(|e| Error::corrupt(path, e.valid_up_to() as u64, "not UTF-8"))?;
    let rows = parse_rows::<8>(path, text, POSES_HEADER)?;
    rows.into_iter()
        .map(|(at, r)| {
            let pose = Pose {
                timestamp_secs: r[0],
                position: [r[1], r[2], r[3]],
                orientation: [r[4], r[5], r[6], r[7]],
            };
            if pose.is_valid() {
                Ok(pose)
            } else {
                Err(Error::corrupt(
                    path,
                    at,
                    "the quaternion is not of unit length",
                ))
            }
        })
        .collect()
}

/// Writes `poses.csv` atomically.
pub fn write_poses(path: &Path, poses: &[Pose]) -> Result<()> {
    let mut s = String::with_capacity(64 * (poses.len() + 1));
    s.push_str(POSES_HEADER);
    s.push('\n');
    for (i, p) in poses.iter().enumerate() {
        if !p.is_valid() {
            return Err(Error::invalid(format!(
                "pose {i} is not finite or not a unit quaternion"
            )));
        }
        // `{}` prints the shortest string that parses back to the same f64.
        let _ = writeln!(
            s,
            "{},{},{},{},{},{},{},{}",
            p.timestamp_secs,
            p.position[0],
            p.position[1],
            p.position[2],
            p.orientation[0],
            p.orientation[1],
            p.orientation[2],
            p.orientation[3]
        );
    }
    write_atomic(path, s.as_bytes())
}

/// Reads `ego_velocity.csv`: per scan the timestamp and the radar's velocity.
pub fn read_ego_velocities(path: &Path) -> Result<Vec<(f64, [f64; 3])>> {
    let bytes = read(path)?;
    let text = std::str::from_utf8(&bytes)
        .map_err(|e| Error::corrupt(path, e.valid_up_to() as u64, "not UTF-8"))?;
    Ok(parse_rows::<4>(path, text, EGO_HEADER)?
        .into_iter()
        .map(|(_, r)| (r[0], [r[1], r[2], r[3]]))
        .collect())
}

/// Writes `ego_velocity.csv` atomically.
pub fn write_ego_velocities(path: &Path, rows: &[(f64, [f64; 3])]) -> Result<()> {
    let mut s = String::with_capacity(48 * (rows.len() + 1));
    s.push_str(EGO_HEADER);
    s.push('\n');
    for (i, (t, v)) in rows.iter().enumerate() {
        if !(t.is_finite() && v.iter().all(|x| x.is_finite())) {
            return Err(Error::invalid(format!("ego-velocity {i} is not finite")));
        }
        let _ = writeln!(s, "{t},{},{},{}", v[0], v[1], v[2]);
    }
    write_atomic(path, s.as_bytes())
}
