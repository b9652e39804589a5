//! [`RadarScan`]: one 4D radar scan as a struct of arrays.

use crate::error::{Error, Result};

/// Points closer than this to the sensor (metres) have no usable direction
/// and count as "zero range".
pub const MIN_RANGE_M: f32 = 1e-3;

/// One detection of a 4D radar.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RadarPoint {
    /// Forward, metres (radar frame).
    pub x: f32,
    /// Left, metres.
    pub y: f32,
    /// Up, metres.
    pub z: f32,
    /// Range rate in m/s, positive moving away from the sensor.
    pub v_r: f32,
    /// Radar cross section (dBsm, or whatever power-like value the sensor gives).
    pub rcs: f32,
}

impl RadarPoint {
    /// Distance to the sensor in metres.
    pub fn range_m(&self) -> f32 {
        (self.x * self.x + self.y * self.y + self.z * self.z).sqrt()
    }

    /// Why this point is unusable, or `None` when it is usable.
    pub fn defect(&self) -> Option<PointDefect> {
        defect_of(self.x, self.y, self.z, self.v_r, self.rcs)
    }
}

/// The one usability test of the crate (sanitising, estimation and the
/// dynamic split all use it): every field finite and the range, computed
/// in f64 so that huge coordinates cannot overflow, at least [`MIN_RANGE_M`].
#[inline]
pub(crate) fn defect_of(x: f32, y: f32, z: f32, v_r: f32, rcs: f32) -> Option<PointDefect> {
    usable_range(x, y, z, v_r, rcs).err()
}

/// The f64 range of a usable point, or why it is not usable.
#[inline]
pub(crate) fn usable_range(x: f32, y: f32, z: f32, v_r: f32, rcs: f32) -> Result<f64, PointDefect> {
    if !(x.is_finite() && y.is_finite() && z.is_finite() && v_r.is_finite() && rcs.is_finite()) {
        return Err(PointDefect::NonFinite);
    }
    let (x, y, z) = (f64::from(x), f64::from(y), f64::from(z));
    let r = (x * x + y * y + z * z).sqrt();
    if r < f64::from(MIN_RANGE_M) {
        Err(PointDefect::ZeroRange)
    } else {
        Ok(r)
    }
}

/// Why a point cannot be used.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PointDefect {
    /// A field is NaN or infinite.
    NonFinite,
    /// The point is closer than [`MIN_RANGE_M`] to the sensor.
    ZeroRange,
}

/// What a point is, where ground truth says (simulated data, labelled
/// datasets). The values are the label bytes of the tdfa dataset format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum PointLabel {
    /// A static reflector of the scene.
    Static = 0,
    /// A moving road user.
    Dynamic = 1,
    /// A multipath ghost.
    Ghost = 2,
    /// Ground clutter or a false alarm.
    Clutter = 3,
}

impl PointLabel {
    /// The label of a stored byte, or `None` for an unknown value.
    pub fn from_u8(v: u8) -> Option<Self> {
        match v {
            0 => Some(Self::Static),
            1 => Some(Self::Dynamic),
            2 => Some(Self::Ghost),
            3 => Some(Self::Clutter),
            _ => None,
        }
    }
}

/// What [`RadarScan::sanitize`] dropped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SanitizeReport {
    /// Points kept.
    pub kept: usize,
    /// Points dropped because a field was NaN or infinite.
    pub non_finite: usize,
    /// Points dropped because they were at zero range.
    pub zero_range: usize,
}

impl SanitizeReport {
    /// Points dropped for any reason.
    pub fn dropped(&self) -> usize {
        self.non_finite + self.zero_range
    }
}

/// One 4D radar scan: per-point x, y, z (metres, radar frame: x forward,
/// y left, z up), range rate `v_r` (m/s, positive moving away) and RCS, as a
/// struct of arrays of one length; a timestamp in seconds; an optional sensor
/// name.
///
/// The arrays are private so that their lengths always agree.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct RadarScan {
    x: Vec<f32>,
    y: Vec<f32>,
    z: Vec<f32>,
    v_r: Vec<f32>,
    rcs: Vec<f32>,
    timestamp_secs: f64,
    sensor: Option<String>,
}

impl RadarScan {
    /// A scan from its per-point arrays; every array must be as long as `x`.
    pub fn new(
        x: Vec<f32>,
        y: Vec<f32>,
        z: Vec<f32>,
        v_r: Vec<f32>,
        rcs: Vec<f32>,
        timestamp_secs: f64,
    ) -> Result<Self> {
        let expected = x.len();
        for (field, len) in [
            ("y", y.len()),
            ("z", z.len()),
            ("v_r", v_r.len()),
            ("rcs", rcs.len()),
        ] {
            if len != expected {
                return Err(Error::LengthMismatch {
                    field,
                    len,
                    expected,
                });
            }
        }
        Ok(Self {
            x,
            y,
            z,
            v_r,
            rcs,
            timestamp_secs,
            sensor: None,
        })
    }

    /// An empty scan at `timestamp_secs`.
    pub fn empty(timestamp_secs: f64) -> Self {
        Self {
            timestamp_secs,
            ..Self::default()
        }
    }

    /// A scan from points.
    pub fn from_points(points: &[RadarPoint], timestamp_secs: f64) -> Self {
        let mut scan = Self::with_capacity(points.len(), timestamp_secs);
        for p in points {
            scan.push(*p);
        }
        scan
    }

    /// An empty scan with room for `n` points.
    pub fn with_capacity(n: usize, timestamp_secs: f64) -> Self {
        Self {
            x: Vec::with_capacity(n),
            y: Vec::with_capacity(n),
            z: Vec::with_capacity(n),
            v_r: Vec::with_capacity(n),
            rcs: Vec::with_capacity(n),
            timestamp_secs,
            sensor: None,
        }
    }

    /// The same scan, tagged with a sensor name.
    pub fn with_sensor(mut self, sensor: impl Into<String>) -> Self {
        self.sensor = Some(sensor.into());
        self
    }

    /// Appends a point.
    pub fn push(&mut self, p: RadarPoint) {
        self.x.push(p.x);
        self.y.push(p.y);
        self.z.push(p.z);
        self.v_r.push(p.v_r);
        self.rcs.push(p.rcs);
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.x.len()
    }

    /// Whether the scan has no points.
    pub fn is_empty(&self) -> bool {
        self.x.is_empty()
    }

    /// Forward coordinates (m).
    pub fn x(&self) -> &[f32] {
        &self.x
    }

    /// Left coordinates (m).
    pub fn y(&self) -> &[f32] {
        &self.y
    }

    /// Up coordinates (m).
    pub fn z(&self) -> &[f32] {
        &self.z
    }

    /// Range rates (m/s, positive moving away).
    pub fn v_r(&self) -> &[f32] {
        &self.v_r
    }

    /// Radar cross sections.
    pub fn rcs(&self) -> &[f32] {
        &self.rcs
    }

    /// Acquisition time in seconds.
    pub fn timestamp_secs(&self) -> f64 {
        self.timestamp_secs
    }

    /// Sets the acquisition time.
    pub fn set_timestamp_secs(&mut self, timestamp_secs: f64) {
        self.timestamp_secs = timestamp_secs;
    }

    /// The sensor's name, if known.
    pub fn sensor(&self) -> Option<&str> {
        self.sensor.as_deref()
    }

    /// Point `i`, or `None` past the end.
    pub fn point(&self, i: usize) -> Option<RadarPoint> {
        Some(RadarPoint {
            x: *self.x.get(i)?,
            y: *self.y.get(i)?,
            z: *self.z.get(i)?,
            v_r: *self.v_r.get(i)?,
            rcs: *self.rcs.get(i)?,
        })
    }

    /// The points in order.
    pub fn points(&self) -> impl ExactSizeIterator<Item = RadarPoint> + '_ {
        (0..self.len()).map(|i| self.at(i))
    }

    /// Point `i < len()` (the arrays share one length).
    fn at(&self, i: usize) -> RadarPoint {
        RadarPoint {
            x: self.x[i],
            y: self.y[i],
            z: self.z[i],
            v_r: self.v_r[i],
            rcs: self.rcs[i],
        }
    }

    /// A new scan of the points at `indices` (in that order), with this
    /// scan's timestamp and sensor.
    pub fn select(&self, indices: &[usize]) -> Result<Self> {
        let mut out = Self::with_capacity(indices.len(), self.timestamp_secs);
        out.sensor.clone_from(&self.sensor);
        for &index in indices {
            let p = self.point(index).ok_or(Error::IndexOutOfRange {
                index,
                len: self.len(),
            })?;
            out.push(p);
        }
        Ok(out)
    }

    /// Drops points with a non-finite field or at zero range (closer than
    /// [`MIN_RANGE_M`]), keeping the order of the rest, and says how many of
    /// each it dropped.
    pub fn sanitize(&mut self) -> SanitizeReport {
        let mut report = SanitizeReport::default();
        let mut keep = 0;
        for i in 0..self.len() {
            let p = self.at(i);
            match p.defect() {
                Some(PointDefect::NonFinite) => report.non_finite += 1,
                Some(PointDefect::ZeroRange) => report.zero_range += 1,
                None => {
                    self.x[keep] = p.x;
                    self.y[keep] = p.y;
                    self.z[keep] = p.z;
                    self.v_r[keep] = p.v_r;
                    self.rcs[keep] = p.rcs;
                    keep += 1;
                }
            }
        }
        for v in [
            &mut self.x,
            &mut self.y,
            &mut self.z,
            &mut self.v_r,
            &mut self.rcs,
        ] {
            v.truncate(keep);
        }
        report.kept = keep;
        report
    }

    /// The arrays, timestamp and sensor, by value.
    #[allow(clippy::type_complexity)] // a plain tuple is the point: no new type to learn
    pub fn into_parts(
        self,
    ) -> (
        Vec<f32>,
        Vec<f32>,
        Vec<f32>,
        Vec<f32>,
        Vec<f32>,
        f64,
        Option<String>,
    ) {
        (
            self.x,
            self.y,
            self.z,
            self.v_r,
            self.rcs,
            self.timestamp_secs,
            self.sensor,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn new_rejects_mismatched_lengths() {
        let err = RadarScan::new(
            vec![1.0; 3],
            vec![1.0; 3],
            vec![1.0; 2],
            vec![0.0; 3],
            vec![0.0; 3],
            0.0,
        )
        .unwrap_err();
        assert_eq!(
            err,
            Error::LengthMismatch {
                field: "z",
                len: 2,
                expected: 3
            }
        );
    }

    #[test]
    fn sanitize_counts_each_defect_and_keeps_order() {
        let p = |x: f32, v_r: f32| RadarPoint {
            x,
            y: 0.0,
            z: 0.0,
            v_r,
            rcs: 1.0,
        };
        let mut scan = RadarScan::from_points(
            &[
                p(1.0, 0.1),
                p(f32::NAN, 0.0),
                p(0.0, 0.0),
                p(2.0, f32::INFINITY),
                p(3.0, 0.3),
            ],
            1.5,
        );
        let report = scan.sanitize();
        assert_eq!(
            report,
            SanitizeReport {
                kept: 2,
                non_finite: 2,
                zero_range: 1
            }
        );
        assert_eq!(scan.x(), &[1.0, 3.0]);
        assert_eq!(scan.v_r(), &[0.1, 0.3]);
        assert_eq!(scan.timestamp_secs(), 1.5);
    }

    #[test]
    fn select_rejects_out_of_range_index() {
        let scan = RadarScan::from_points(&[RadarPoint::default()], 0.0);
        assert_eq!(
            scan.select(&[0, 1]).unwrap_err(),
            Error::IndexOutOfRange { index: 1, len: 1 }
        );
    }
}
