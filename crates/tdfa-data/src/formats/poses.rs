//! Trajectory formats: TUM (`t x y z qx qy qz qw`), KITTI (a row-major 3 x 4
//! per line, no time), GPS CSV (time, latitude, longitude, altitude) to
//! local east-north-up metres.

use std::path::Path;

use super::{lines, numbers, quaternion_from_rotation, text};
use crate::error::{Error, Result};
use crate::pose::Pose;

/// Reads a TUM trajectory; `#` starts a comment line.
pub fn read_tum(path: &Path) -> Result<Vec<Pose>> {
    let t = text(path)?;
    let mut out = Vec::new();
    for (at, line) in lines(&t) {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let v = numbers(path, at, line)?;
        if v.len() != 8 {
            return Err(Error::corrupt(
                path,
                at,
                format!("{} values, a TUM pose has 8", v.len()),
            ));
        }
        let pose = Pose {
            timestamp_secs: v[0],
            position: [v[1], v[2], v[3]],
            orientation: [v[4], v[5], v[6], v[7]],
        };
        if !pose.is_valid() {
            return Err(Error::corrupt(
                path,
                at,
                "the quaternion is not of unit length",
            ));
        }
        out.push(pose);
    }
    Ok(out)
}

/// Reads a KITTI trajectory (12 numbers a line); the timestamps come from
/// `timestamps` (one per line) or are the line index over `rate_hz`.
pub fn read_kitti(path: &Path, timestamps: Option<&[f64]>, rate_hz: f64) -> Result<Vec<Pose>> {
    let t = text(path)?;
    let mut out = Vec::new();
    for (at, line) in lines(&t) {
        if line.trim().is_empty() {
            continue;
        }
        let v = numbers(path, at, line)?;
        if v.len() != 12 {
            return Err(Error::corrupt(
                path,
                at,
                format!("{} values, a KITTI pose has 12", v.len()),
            ));
        }
        let r = [[v[0], v[1], v[2]], [v[4], v[5], v[6]], [v[8], v[9], v[10]]];
        let orthonormal = (0..3).all(|a| {
            (0..3).all(|b| {
                let d: f64 = (0..3).map(|k| r[a][k] * r[b][k]).sum();
                (d - if a == b { 1.0 } else { 0.0 }).abs() < 1e-3
            })
        });
        if !orthonormal {
            return Err(Error::corrupt(path, at, "the 3 x 3 part is not a rotation"));
        }
        let i = out.len();
        let time = match timestamps {
            Some(ts) => *ts
                .get(i)
                .ok_or_else(|| Error::corrupt(path, at, format!("pose {i} has no timestamp")))?,
            None => i as f64 / rate_hz,
        };
        let pose = Pose {
            timestamp_secs: time,
            position: [v[3], v[7], v[11]],
            orientation: quaternion_from_rotation(&r),
        };
        if !pose.is_valid() {
            return Err(Error::corrupt(path, at, "the rotation is not a rotation"));
        }
        out.push(pose);
    }
    Ok(out)
}

/// WGS84 geodetic to Earth-centred Earth-fixed metres.
fn ecef(lat_deg: f64, lon_deg: f64, alt_m: f64) -> [f64; 3] {
    const A: f64 = 6_378_137.0;
    const E2: f64 = 6.694_379_990_14e-3;
    let (lat, lon) = (lat_deg.to_radians(), lon_deg.to_radians());
    let n = A / (1.0 - E2 * lat.sin().powi(2)).sqrt();
    [
        (n + alt_m) * lat.cos() * lon.cos(),
        (n + alt_m) * lat.cos() * lon.sin(),
        (n * (1.0 - E2) + alt_m) * lat.sin(),
    ]
}

/// Reads a GPS CSV with a header naming `time` (or `timestamp`), `lat`,
/// `lon` and `alt` columns (any order, extra columns ignored); positions
/// become east-north-up metres about the first fix.
pub fn read_gps_csv(path: &Path) -> Result<Vec<(f64, [f64; 3])>> {
    let t = text(path)?;
    let mut it = lines(&t);
    let (_, header) = it
        .next()
        .ok_or_else(|| Error::corrupt(path, 0, "empty file"))?;
    let names: Vec<String> = header
        .split(',')
        .map(|h| h.trim().to_ascii_lowercase())
        .collect();
    let col = |want: &[&str]| {
        names
            .iter()
            .position(|n| want.contains(&n.as_str()))
            .ok_or_else(|| Error::corrupt(path, 0, format!("no column {}", want.join(" or "))))
    };
    let (ct, clat, clon, calt) = (
        col(&["time", "timestamp", "t"])?,
        col(&["lat", "latitude"])?,
        col(&["lon", "longitude", "lng"])?,
        col(&["alt", "altitude", "height"])?,
    );
    let mut origin: Option<([f64; 3], f64, f64)> = None;
    let mut out = Vec::new();
    for (at, line) in it {
        if line.trim().is_empty() {
            continue;
        }
        let fields: Vec<&str> = line.split(',').collect();
        let get = |c: usize| {
            fields
                .get(c)
                .and_then(|f| f.trim().parse::<f64>().ok())
                .filter(|v| v.is_finite())
                .ok_or_else(|| {
                    Error::corrupt(path, at, format!("column {} is not a finite number", c + 1))
                })
        };
        let (time, lat, lon, alt) = (get(ct)?, get(clat)?, get(clon)?, get(calt)?);
        if lat.abs() > 90.0 || lon.abs() > 180.0 {
            return Err(Error::corrupt(
                path,
                at,
                "latitude or longitude out of range",
            ));
        }
        let p = ecef(lat, lon, alt);
        let (o, olat, olon) = *origin.get_or_insert((p, lat.to_radians(), lon.to_radians()));
        let d = [p[0] - o[0], p[1] - o[1], p[2] - o[2]];
        let (sl, cl) = olat.sin_cos();
        let (so, co) = olon.sin_cos();
        let east = -so * d[0] + co * d[1];
        let north = -sl * co * d[0] - sl * so * d[1] + cl * d[2];
        let up = cl * co * d[0] + cl * so * d[1] + sl * d[2];
        out.push((time, [east, north, up]));
    }
    Ok(out)
}
