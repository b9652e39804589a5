//! aiMotive radar: per frame a JSON `{"targets": [{azimuth, elevation,
//! range, speed, rcs, ...}]}` (angles in radians, `speed` the range rate),
//! and `calibration.json` with each sensor's `RT_body_from_sensor`.

use std::collections::BTreeMap;
use std::path::Path;

use tdfa_radar::{RadarPoint, RadarScan};

use super::{json, text};
use crate::error::{Error, Result};

/// Reads one radar frame, polar targets to Cartesian (sensor frame: x
/// forward, y left, z up).
pub fn read_radar_frame(path: &Path, timestamp_secs: f64) -> Result<RadarScan> {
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
        let (az, el, r) = (num("azimuth")?, num("elevation")?, num("range")?);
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

/// Each sensor's `RT_body_from_sensor` (row-major 4 x 4).
pub fn read_calibration(path: &Path) -> Result<BTreeMap<String, [[f64; 4]; 4]>> {
    let t = text(path)?;
    let doc = json(path, &t)?;
    let obj = doc
        .as_object()
        .ok_or_else(|| Error::corrupt(path, 0, "not a JSON object"))?;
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
