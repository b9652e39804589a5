//! View-of-Delft radar: `.bin` scans of N x 7 little-endian f32 (x, y, z,
//! RCS, v_r, v_r_compensated, time), KITTI-style `calib/*.txt`
//! (`Tr_velo_to_cam` is radar to camera) and `pose/*.json` (one JSON object
//! a line: `odomToCamera`, `mapToCamera`, `UTMToCamera`, each a row-major 4x4).

use std::collections::BTreeMap;
use std::path::Path;

use tdfa_radar::{RadarPoint, RadarScan};

use super::{json, lines, numbers, text};
use crate::error::{Error, Result};

/// Bytes of one VoD radar point.
pub const RECORD_LEN: usize = 28;

/// One VoD radar scan with the fields a [`RadarScan`] does not hold.
#[derive(Debug, Clone, PartialEq)]
pub struct VodRadarScan {
    /// x, y, z, v_r and RCS.
    pub scan: RadarScan,
    /// Range rate with the radar's own motion removed (m/s).
    pub v_r_compensated: Vec<f32>,
    /// Per-point time field.
    pub time: Vec<f32>,
}

impl VodRadarScan {
    /// `v_r - v_r_compensated`: the Doppler of the radar's own motion, whose
    /// least-squares fit is the ground-truth ego-velocity.
    pub fn ego_doppler(&self) -> Vec<f32> {
        self.scan
            .v_r()
            .iter()
            .zip(&self.v_r_compensated)
            .map(|(v, c)| v - c)
            .collect()
    }
}

/// Reads a VoD radar `.bin`; `timestamp_secs` becomes the scan's time.
pub fn read_radar_bin(path: &Path, timestamp_secs: f64) -> Result<VodRadarScan> {
    let bytes = crate::fsutil::read(path)?;
    parse_radar_bin(path, &bytes, timestamp_secs)
}

/// Parses the bytes of a VoD radar `.bin`; `path` names it in errors.
pub fn parse_radar_bin(path: &Path, bytes: &[u8], timestamp_secs: f64) -> Result<VodRadarScan> {
    if !bytes.len().is_multiple_of(RECORD_LEN) {
        let at = bytes.len() - bytes.len() % RECORD_LEN;
        return Err(Error::corrupt(
            path,
            at as u64,
            format!(
                "{} trailing bytes: not a whole {RECORD_LEN}-byte point",
                bytes.len() - at
            ),
        ));
    }
    let n = bytes.len() / RECORD_LEN;
    let mut scan = RadarScan::with_capacity(n, timestamp_secs);
    let mut comp = Vec::with_capacity(n);
    let mut time = Vec::with_capacity(n);
    for rec in bytes.chunks_exact(RECORD_LEN) {
        let f = |k: usize| {
            f32::from_le_bytes([rec[4 * k], rec[4 * k + 1], rec[4 * k + 2], rec[4 * k + 3]])
        };
        scan.push(RadarPoint {
            x: f(0),
            y: f(1),
            z: f(2),
            v_r: f(4),
            rcs: f(3),
        });
        comp.push(f(5));
        time.push(f(6));
    }
    Ok(VodRadarScan {
        scan,
        v_r_compensated: comp,
        time,
    })
}

/// The bytes of a VoD radar `.bin` of a scan: `v_r_compensated` and the
/// per-point time from `vod` when given (they must match the scan's
/// length), else 0.
pub fn encode_radar_bin(vod: &VodRadarScan) -> Result<Vec<u8>> {
    let n = vod.scan.len();
    let extra = |v: &[f32], name: &str| {
        if v.is_empty() || v.len() == n {
            Ok(())
        } else {
            Err(Error::invalid(format!(
                "{name} has {} values for {n} points",
                v.len()
            )))
        }
    };
    extra(&vod.v_r_compensated, "v_r_compensated")?;
    extra(&vod.time, "time")?;
    let s = &vod.scan;
    let mut out = Vec::with_capacity(n * RECORD_LEN);
    for i in 0..n {
        let at = |v: &[f32]| v.get(i).copied().unwrap_or(0.0);
        for v in [
            s.x()[i],
            s.y()[i],
            s.z()[i],
            s.rcs()[i],
            s.v_r()[i],
            at(&vod.v_r_compensated),
            at(&vod.time),
        ] {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    Ok(out)
}

/// Writes a VoD radar `.bin` atomically (see [`encode_radar_bin`]).
pub fn write_radar_bin(path: &Path, vod: &VodRadarScan) -> Result<()> {
    crate::fsutil::write_atomic(path, &encode_radar_bin(vod)?)
}

/// A KITTI calibration file: each `key: numbers` line.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct KittiCalib {
    /// The values under each key (possibly none).
    pub entries: BTreeMap<String, Vec<f64>>,
}

impl KittiCalib {
    /// `Tr_velo_to_cam` (VoD: radar to camera) as a row-major 4 x 4.
    pub fn radar_to_camera(&self) -> Option<[[f64; 4]; 4]> {
        let v = self.entries.get("Tr_velo_to_cam")?;
        (v.len() == 12).then(|| {
            let mut m = [
                [0.0, 0.0, 0.0, 0.0],
                [0.0; 4],
                [0.0; 4],
                [0.0, 0.0, 0.0, 1.0],
            ];
            for r in 0..3 {
                m[r].copy_from_slice(&v[4 * r..4 * r + 4]);
            }
            m
        })
    }
}

/// Reads a KITTI calibration file.
pub fn read_kitti_calib(path: &Path) -> Result<KittiCalib> {
    let t = text(path)?;
    let mut out = KittiCalib::default();
    for (at, line) in lines(&t) {
        if line.trim().is_empty() {
            continue;
        }
        let Some((key, rest)) = line.split_once(':') else {
            return Err(Error::corrupt(path, at, "a line without `key:`"));
        };
        out.entries
            .insert(key.trim().to_string(), numbers(path, at, rest)?);
    }
    Ok(out)
}

/// A VoD pose file: named row-major 4 x 4 matrices.
pub fn read_pose_json(path: &Path) -> Result<BTreeMap<String, [[f64; 4]; 4]>> {
    let t = text(path)?;
    let mut out = BTreeMap::new();
    for (at, line) in lines(&t) {
        if line.trim().is_empty() {
            continue;
        }
        let v = json(path, line).map_err(|e| match e {
            Error::Corrupt { path, offset, what } => Error::Corrupt {
                path,
                offset: offset + at,
                what,
            },
            e => e,
        })?;
        let obj = v
            .as_object()
            .ok_or_else(|| Error::corrupt(path, at, "a line that is not a JSON object"))?;
        for (key, value) in obj {
            let nums: Option<Vec<f64>> = value
                .as_array()
                .map(|a| a.iter().filter_map(serde_json::Value::as_f64).collect());
            match nums {
                Some(n) if n.len() == 16 && n.iter().all(|x| x.is_finite()) => {
                    let mut m = [[0.0; 4]; 4];
                    for r in 0..4 {
                        m[r].copy_from_slice(&n[4 * r..4 * r + 4]);
                    }
                    out.insert(key.clone(), m);
                }
                _ => {
                    return Err(Error::corrupt(
                        path,
                        at,
                        format!("`{key}` is not 16 finite numbers"),
                    ));
                }
            }
        }
    }
    Ok(out)
}

fn rigid_inverse(m: &[[f64; 4]; 4]) -> [[f64; 4]; 4] {
    let mut out = [[0.0; 4]; 4];
    for r in 0..3 {
        for c in 0..3 {
            out[r][c] = m[c][r];
        }
        out[r][3] = -(0..3).map(|k| m[k][r] * m[k][3]).sum::<f64>();
    }
    out[3][3] = 1.0;
    out
}

fn mul(a: &[[f64; 4]; 4], b: &[[f64; 4]; 4]) -> [[f64; 4]; 4] {
    let mut out = [[0.0; 4]; 4];
    for (r, row) in out.iter_mut().enumerate() {
        for (c, v) in row.iter_mut().enumerate() {
            *v = (0..4).map(|k| a[r][k] * b[k][c]).sum();
        }
    }
    out
}

/// A VoD `radar/training`-style folder (`velodyne/`, `calib/`, `pose/`) as
/// one sequence: scans in frame order, and the radar's pose in the odometry
/// frame, `inverse(odomToCamera) * Tr_velo_to_cam`. VoD gives no scan
/// times here: a frame's time is its number over `rate_hz` (frames need not
/// be consecutive). Labels: none; ego-velocity: none (it can be fitted from
/// `v_r - v_r_compensated`, see [`VodRadarScan::ego_doppler`]). The poses
/// stay in VoD's odometry frame as given: on the sample its third axis,
/// not its second, carries most of the drive (a camera-style frame), so
/// "up" is not z there until the frame's convention is pinned down.
pub fn read_sequence(
    dir: &Path,
    info: crate::SequenceInfo,
    rate_hz: f64,
) -> Result<crate::Sequence> {
    let velodyne = dir.join("velodyne");
    let frames = super::names_in(&velodyne, "", ".bin")?;
    let mut scans = Vec::with_capacity(frames.len());
    let mut poses = Vec::with_capacity(frames.len());
    for frame in &frames {
        let number: f64 = frame.parse::<u64>().map_err(|_| {
            Error::invalid(format!(
                "{}: frame name `{frame}` is not a number",
                velodyne.display()
            ))
        })? as f64;
        let t = number / rate_hz;
        scans.push(read_radar_bin(&velodyne.join(format!("{frame}.bin")), t)?.scan);
        let calib_path = dir.join("calib").join(format!("{frame}.txt"));
        let camera_from_radar = read_kitti_calib(&calib_path)?
            .radar_to_camera()
            .ok_or_else(|| Error::corrupt(&calib_path, 0, "no 12-value Tr_velo_to_cam"))?;
        let pose_path = dir.join("pose").join(format!("{frame}.json"));
        let camera_from_odom = *read_pose_json(&pose_path)?
            .get("odomToCamera")
            .ok_or_else(|| Error::corrupt(&pose_path, 0, "no odomToCamera"))?;
        let odom_from_radar = mul(&rigid_inverse(&camera_from_odom), &camera_from_radar);
        let r = [0, 1, 2].map(|i| {
            [
                odom_from_radar[i][0],
                odom_from_radar[i][1],
                odom_from_radar[i][2],
            ]
        });
        let pose = crate::Pose {
            timestamp_secs: t,
            position: [
                odom_from_radar[0][3],
                odom_from_radar[1][3],
                odom_from_radar[2][3],
            ],
            orientation: super::quaternion_from_rotation(&r),
        };
        if !pose.is_valid() {
            return Err(Error::corrupt(
                &pose_path,
                0,
                "the pose is not a rigid transform",
            ));
        }
        poses.push(pose);
    }
    let mut info = info;
    info.scans = scans.len();
    info.ego_velocity = false;
    info.labels = false;
    Ok(crate::Sequence {
        info,
        scans,
        poses,
        ego_velocity: None,
        labels: None,
    })
}
