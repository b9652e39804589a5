//! aiMotive radar: per frame a JSON `{"targets": [{azimuth, elevation,
//! range, speed, rcs, ...}]}` (angles in radians, `speed` the range rate),
//! and `calibration.json` with each sensor's `RT_body_from_sensor`.

use std::collections::BTreeMap;
use std::path::Path;

use tdfa_radar::{RadarPoint, RadarScan};

use super::{json, text};
use crate::error::{Error, Result};

/// What a frame's elevation angles are taken to be.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Elevation {
    /// Measured: targets are placed in 3D.
    Measured,
    /// Noise, for a radar with no elevation field of view (the sample's
    /// Smartmicro long-range radars: `field_of_view_deg` is `[120, 0]` in
    /// the calibration): targets are placed in the horizontal plane at
    /// their range. A noisy elevation `e` would scale the modelled Doppler
    /// by `cos e` and, at 30 m/s, cost the ego-velocity fit up to 0.2 m/s a
    /// point; on the sample this choice brings the front and back radars'
    /// body-frame estimates within 0.3 m/s on 48 frames of 50 instead of 45
    /// (tdfa-radar's real-data test).
    Ignored,
}

/// Reads one radar frame, polar targets to Cartesian (sensor frame: x
/// forward, y left, z up), with measured elevations.
pub fn read_radar_frame(path: &Path, timestamp_secs: f64) -> Result<RadarScan> {
    read_radar_frame_with(path, timestamp_secs, Elevation::Measured)
}

/// [`read_radar_frame`] with a choice of what the elevations are.
pub fn read_radar_frame_with(
    path: &Path,
    timestamp_secs: f64,
    elevation: Elevation,
) -> Result<RadarScan> {
    let t = text(path)?;
    let doc = json(path, &t)?;
    let targets = doc
        .get("targets")
        .and_then(serde_json::Value::as_array)
        .ok_or_else(|| Error::corrupt(path, 0, "no `targets` array"))?;
    let mut scan = RadarScan::with_capacity(targets.len(), timestamp_secs);
    for (i, target) in targets.iter().enumerate() {
        let num = |key: &str| {
            target
                .get(key)
                .and_then(serde_json::Value::as_f64)
                .ok_or_else(|| Error::corrupt(path, 0, format!("target {i}: no number `{key}`")))
        };
        let (az, r) = (num("azimuth")?, num("range")?);
        let el = match elevation {
            Elevation::Measured => num("elevation")?,
            Elevation::Ignored => 0.0,
        };
        scan.push(RadarPoint {
            x: (r * el.cos() * az.cos()) as f32,
            y: (r * el.cos() * az.sin()) as f32,
            z: (r * el.sin()) as f32,
            v_r: num("speed")? as f32,
            rcs: num("rcs")? as f32,
        });
    }
    Ok(scan)
}

/// The calibration file's top-level object: one entry a sensor.
fn sensors(path: &Path) -> Result<serde_json::Map<String, serde_json::Value>> {
    let t = text(path)?;
    match json(path, &t)? {
        serde_json::Value::Object(obj) => Ok(obj),
        _ => Err(Error::corrupt(path, 0, "not a JSON object")),
    }
}

/// Each sensor's `RT_body_from_sensor` (row-major 4 x 4).
pub fn read_calibration(path: &Path) -> Result<BTreeMap<String, [[f64; 4]; 4]>> {
    let obj = sensors(path)?;
    let mut out = BTreeMap::new();
    for (sensor, v) in obj {
        let Some(rows) = v
            .get("RT_body_from_sensor")
            .and_then(serde_json::Value::as_array)
        else {
            continue;
        };
        let mut m = [[0.0; 4]; 4];
        let ok = rows.len() == 4
            && rows.iter().enumerate().all(|(r, row)| {
                row.as_array().is_some_and(|a| {
                    a.len() == 4
                        && a.iter().enumerate().all(|(c, x)| {
                            x.as_f64()
                                .filter(|x| x.is_finite())
                                .map(|x| m[r][c] = x)
                                .is_some()
                        })
                })
            });
        if !ok {
            return Err(Error::corrupt(
                path,
                0,
                format!("{sensor}: RT_body_from_sensor is not a 4 x 4 of numbers"),
            ));
        }
        out.insert(sensor.clone(), m);
    }
    Ok(out)
}

/// Each sensor's field of view `(azimuth, elevation)` in degrees, from
/// `custom_vars.field_of_view_deg` (a string such as `"[120, 0]"`) where
/// the calibration gives one.
pub fn read_fields_of_view(path: &Path) -> Result<BTreeMap<String, (f64, f64)>> {
    let obj = sensors(path)?;
    let mut out = BTreeMap::new();
    for (sensor, v) in obj {
        let Some(fov) = v
            .get("custom_vars")
            .and_then(|c| c.get("field_of_view_deg"))
        else {
            continue;
        };
        let text = match fov {
            serde_json::Value::String(s) => s.clone(),
            other => other.to_string(),
        };
        let nums: Vec<f64> = text
            .trim_matches(|c| c == '[' || c == ']' || char::is_whitespace(c))
            .split(',')
            .map(|w| w.trim().parse::<f64>())
            .collect::<std::result::Result<_, _>>()
            .map_err(|_| {
                Error::corrupt(
                    path,
                    0,
                    format!("{sensor}: field_of_view_deg `{text}` is not two numbers"),
                )
            })?;
        match nums.as_slice() {
            [az, el] if az.is_finite() && el.is_finite() => {
                out.insert(sensor.clone(), (*az, *el));
            }
            _ => {
                return Err(Error::corrupt(
                    path,
                    0,
                    format!("{sensor}: field_of_view_deg `{text}` is not two numbers"),
                ));
            }
        }
    }
    Ok(out)
}

/// [`Elevation::Ignored`] when the calibration file exists and gives
/// `radar` an elevation field of view of 0, else [`Elevation::Measured`].
fn elevation_of(calib: &Path, radar: &str) -> Result<Elevation> {
    let flat = calib.exists()
        && read_fields_of_view(calib)?
            .get(radar)
            .is_some_and(|&(_, el)| el == 0.0);
    Ok(if flat {
        Elevation::Ignored
    } else {
        Elevation::Measured
    })
}

/// What a frame file's elevations are, from the calibration of the
/// sequence it lies in (`sensor/radar/<RADAR>/<file>` beside
/// `sensor/calibration/calibration.json`; the radar is the folder's name):
/// as [`read_radar_sequence`] decides, and [`Elevation::Measured`] for a
/// file outside that layout.
pub fn elevation_for_frame(frame: &Path) -> Result<Elevation> {
    let radar_dir = frame.parent();
    let radar = radar_dir.and_then(Path::file_name).and_then(|n| n.to_str());
    let sensor = radar_dir.and_then(Path::parent).and_then(Path::parent);
    match (radar, sensor) {
        (Some(radar), Some(sensor)) => {
            elevation_of(&sensor.join("calibration/calibration.json"), radar)
        }
        _ => Ok(Elevation::Measured),
    }
}

/// A frame's time from `dynamic/box/3d_body/frame_<id>.json`'s `Timestamp`
/// (nanoseconds, a string or a number), in seconds.
pub fn read_frame_timestamp(path: &Path) -> Result<f64> {
    let t = text(path)?;
    let doc = json(path, &t)?;
    let ns = match doc.get("Timestamp") {
        Some(serde_json::Value::String(s)) => s.trim().parse::<f64>().ok(),
        Some(v) => v.as_f64(),
        None => None,
    };
    ns.filter(|v| v.is_finite() && *v >= 0.0)
        .map(|ns| ns * 1e-9)
        .ok_or_else(|| Error::corrupt(path, 0, "no `Timestamp` of nanoseconds"))
}

/// One radar's frames of an aiMotive sequence, as [`read_radar_sequence`] reads them.
#[derive(Debug, Clone, PartialEq)]
pub struct RadarSequence {
    /// The scans, in frame order, in the radar's own frame, named after it.
    pub scans: Vec<RadarScan>,
    /// Scans timed by their box file's `Timestamp`.
    pub timed_by_boxes: usize,
    /// Scans timed by their frame number over the rate (no box file).
    pub timed_by_number: usize,
    /// What the elevations were taken to be: [`Elevation::Ignored`] when
    /// the calibration gives the radar an elevation field of view of 0.
    pub elevation: Elevation,
}

/// One radar's frames of an aiMotive sequence folder, in frame order:
/// `sensor/radar/<radar>/<radar>_<id>.json`, each timed by its
/// `dynamic/box/3d_body/frame_<id>.json` when that exists, else by the
/// frame number over `rate_hz` (both counted). Elevations are ignored when
/// `sensor/calibration/calibration.json` gives the radar no elevation
/// field of view (see [`Elevation::Ignored`]).
pub fn read_radar_sequence(dir: &Path, radar: &str, rate_hz: f64) -> Result<RadarSequence> {
    let elevation = elevation_of(&dir.join("sensor/calibration/calibration.json"), radar)?;
    let folder = dir.join("sensor/radar").join(radar);
    let prefix = format!("{radar}_");
    let ids = super::names_in(&folder, &prefix, ".json")?;
    let (mut by_box, mut by_number) = (0, 0);
    let mut scans = Vec::with_capacity(ids.len());
    for id in &ids {
        let boxes = dir.join(format!("dynamic/box/3d_body/frame_{id}.json"));
        let t = if boxes.exists() {
            by_box += 1;
            read_frame_timestamp(&boxes)?
        } else {
            by_number += 1;
            let n: u64 = id.parse().map_err(|_| {
                Error::invalid(format!(
                    "{}: frame id `{id}` is not a number and has no box file for its time",
                    folder.display()
                ))
            })?;
            n as f64 / rate_hz
        };
        let path = folder.join(format!("{prefix}{id}.json"));
        scans.push(read_radar_frame_with(&path, t, elevation)?.with_sensor(radar));
    }
    Ok(RadarSequence {
        scans,
        timed_by_boxes: by_box,
        timed_by_number: by_number,
        elevation,
    })
}
