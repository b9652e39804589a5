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

/// The pose at time `t` from a trajectory sorted by time: position
/// linearly, orientation by spherical interpolation between the poses on
/// either side. `None` outside the trajectory's time span (no
/// extrapolation) or for an empty one.
pub fn pose_at(poses: &[Pose], t: f64) -> Option<Pose> {
    let first = poses.first()?;
    let last = poses.last()?;
    if !(t >= first.timestamp_secs && t <= last.timestamp_secs) {
        return None;
    }
    let k = poses.partition_point(|p| p.timestamp_secs <= t);
    if k == poses.len() {
        return Some(Pose {
            timestamp_secs: t,
            ..*last
        });
    }
    let (a, b) = (&poses[k.saturating_sub(1)], &poses[k]);
    let span = b.timestamp_secs - a.timestamp_secs;
    let u = if span > 0.0 {
        (t - a.timestamp_secs) / span
    } else {
        0.0
    };
    let position = [0, 1, 2].map(|i| a.position[i] + u * (b.position[i] - a.position[i]));
    Some(Pose {
        timestamp_secs: t,
        position,
        orientation: slerp(a.orientation, b.orientation, u),
    })
}

/// Spherical interpolation of unit quaternions, the short way round.
fn slerp(a: [f64; 4], b: [f64; 4], u: f64) -> [f64; 4] {
    let mut d: f64 = (0..4).map(|i| a[i] * b[i]).sum();
    let b = if d < 0.0 {
        d = -d;
        b.map(|v| -v)
    } else {
        b
    };
    let (wa, wb) = if d > 0.9995 {
        (1.0 - u, u)
    } else {
        let th = d.clamp(-1.0, 1.0).acos();
        let s = th.sin();
        (((1.0 - u) * th).sin() / s, (u * th).sin() / s)
    };
    let q = [0, 1, 2, 3].map(|i| wa * a[i] + wb * b[i]);
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    q.map(|v| v / n)
}

/// Poses from GPS fixes (as [`read_gps_csv`] gives them): the heading is
/// the direction of travel between the neighbouring fixes (a fix where the
/// receiver stood still keeps the previous heading), roll and pitch zero.
pub fn poses_from_gps(fixes: &[(f64, [f64; 3])]) -> Vec<Pose> {
    let mut yaw = 0.0;
    let n = fixes.len();
    let mut out = Vec::with_capacity(n);
    for k in 0..n {
        let (a, b) = (fixes[k.saturating_sub(1)].1, fixes[(k + 1).min(n - 1)].1);
        let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
        if dx.hypot(dy) > 0.05 {
            yaw = dy.atan2(dx);
        }
        let (t, p) = fixes[k];
        out.push(Pose::planar(t, p[0], p[1], p[2], yaw));
    }
    out
}
