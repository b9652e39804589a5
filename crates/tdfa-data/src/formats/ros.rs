//! Decoders of the ROS messages that carry radar data, from ROS1's wire
//! format (little-endian, `u32`-prefixed strings and arrays) and ROS2's
//! CDR (the same fields, aligned, either byte order): `std_msgs/Header`,
//! `sensor_msgs/PointCloud2` (any fields, any `point_step`, either
//! endianness), `sensor_msgs/PointCloud` with channels (as NTU4DRadLM
//! stores its radar) and `sensor_msgs/Imu`.
//!
//! Every length is checked against the bytes that remain before anything
//! is allocated; a malformed message is an [`Error::Corrupt`] naming the
//! file and the byte offset of the message (`base`) plus the position
//! within it.

use std::path::Path;

use tdfa_radar::RadarScan;

use super::FieldMap;
use super::rosbag::RosTime;
use crate::error::{Error, Result};
use crate::pose::Pose;

/// How a message's bytes are laid out.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Encoding {
    /// ROS1: little-endian, packed.
    Ros1,
    /// ROS2's CDR: a 4-byte encapsulation header, then each primitive
    /// aligned to its size (relative to the end of that header).
    Cdr,
}

/// A bounded reader of one message.
struct Wire<'a> {
    path: &'a Path,
    base: u64,
    bytes: &'a [u8],
    at: usize,
    /// CDR: alignment origin and byte order; ROS1: packed little-endian.
    cdr: Option<(usize, bool)>,
}

impl<'a> Wire<'a> {
    fn new(path: &'a Path, base: u64, bytes: &'a [u8], encoding: Encoding) -> Result<Self> {
        let mut w = Self {
            path,
            base,
            bytes,
            at: 0,
            cdr: None,
        };
        if encoding == Encoding::Cdr {
            let head = w.take(4)?;
            let little = match head[1] {
                0 => false,
                1 => true,
                k => return Err(w.bad(0, format!("CDR encapsulation kind {k}"))),
            };
            w.cdr = Some((4, little));
        }
        Ok(w)
    }

    fn bad(&self, at: usize, what: impl Into<String>) -> Error {
        Error::corrupt(self.path, self.base + at as u64, what)
    }

    fn align(&mut self, n: usize) -> Result<()> {
        if let Some((origin, _)) = self.cdr {
            let rel = self.at - origin;
            let pad = (n - rel % n) % n;
            self.take(pad)?;
        }
        Ok(())
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        let at = self.at;
        let s = self
            .bytes
            .get(at..at.saturating_add(n))
            .ok_or_else(|| self.bad(at, format!("{n} bytes wanted, the message ends")))?;
        self.at += n;
        Ok(s)
    }

    fn fixed<const N: usize>(&mut self) -> Result<[u8; N]> {
        self.align(N)?;
        let s = self.take(N)?;
        let mut b = [0u8; N];
        b.copy_from_slice(s);
        if let Some((_, false)) = self.cdr {
            b.reverse();
        }
        Ok(b)
    }

    fn u8(&mut self) -> Result<u8> {
        Ok(self.take(1)?[0])
    }

    fn u32(&mut self) -> Result<u32> {
        self.fixed::<4>().map(u32::from_le_bytes)
    }

    fn i32(&mut self) -> Result<i32> {
        self.fixed::<4>().map(i32::from_le_bytes)
    }

    fn f32(&mut self) -> Result<f32> {
        self.fixed::<4>().map(f32::from_le_bytes)
    }

    fn f64(&mut self) -> Result<f64> {
        self.fixed::<8>().map(f64::from_le_bytes)
    }

    /// An array length, checked so that `len * min_elem` bytes remain.
    fn len(&mut self, min_elem: usize) -> Result<usize> {
        let at = self.at;
        let n = self.u32()? as usize;
        let left = self.bytes.len() - self.at;
        if n.saturating_mul(min_elem) > left {
            return Err(self.bad(
                at,
                format!("an array of {n} elements in {left} remaining bytes"),
            ));
        }
        Ok(n)
    }

    fn string(&mut self) -> Result<String> {
        let at = self.at;
        let n = self.len(1)?;
        let mut s = self.take(n)?;
        // CDR strings carry their terminating NUL in the length.
        if self.cdr.is_some() {
            s = s.strip_suffix(&[0]).unwrap_or(s);
        }
        String::from_utf8(s.to_vec()).map_err(|_| self.bad(at, "a string that is not UTF-8"))
    }

    fn header(&mut self) -> Result<Header> {
        // ROS2's std_msgs/Header has no `seq`, and its stamp's sec is an int32.
        let seq = if self.cdr.is_some() {
            None
        } else {
            Some(self.u32()?)
        };
        let sec = if self.cdr.is_some() {
            let at = self.at;
            u32::try_from(self.i32()?).map_err(|_| self.bad(at, "a negative stamp"))?
        } else {
            self.u32()?
        };
        let nsec = self.u32()?;
        let frame_id = self.string()?;
        Ok(Header {
            seq,
            stamp: RosTime { sec, nsec },
            frame_id,
        })
    }
}

/// `std_msgs/Header`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Header {
    /// ROS1's sequence number (ROS2 has none).
    pub seq: Option<u32>,
    /// The stamp.
    pub stamp: RosTime,
    /// The frame.
    pub frame_id: String,
}

/// Decodes a `std_msgs/Header` message (a trigger topic, say).
pub fn decode_header(path: &Path, base: u64, bytes: &[u8], enc: Encoding) -> Result<Header> {
    Wire::new(path, base, bytes, enc)?.header()
}

/// One `sensor_msgs/PointField`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PointField {
    /// The name, e.g. `x`, `velocity`.
    pub name: String,
    /// Byte offset within a point.
    pub offset: u32,
    /// ROS datatype: 1 INT8, 2 UINT8, 3 INT16, 4 UINT16, 5 INT32, 6 UINT32,
    /// 7 FLOAT32, 8 FLOAT64.
    pub datatype: u8,
    /// Elements (the first is read).
    pub count: u32,
}

impl PointField {
    fn size(&self) -> Option<usize> {
        Some(match self.datatype {
            1 | 2 => 1,
            3 | 4 => 2,
            5..=7 => 4,
            8 => 8,
            _ => return None,
        })
    }
}

/// A decoded `sensor_msgs/PointCloud2` or `sensor_msgs/PointCloud`: the
/// header, the field names, and the scan built by a [`FieldMap`].
#[derive(Debug, Clone, PartialEq)]
pub struct Cloud {
    /// The message header.
    pub header: Header,
    /// The fields (PointCloud2) or `x`, `y`, `z` and the channels (PointCloud).
    pub fields: Vec<String>,
    /// The points, at the header's stamp.
    pub scan: RadarScan,
}

/// Decodes a `sensor_msgs/PointCloud2` into a scan at its header's stamp.
pub fn decode_point_cloud2(
    path: &Path,
    base: u64,
    bytes: &[u8],
    enc: Encoding,
    map: &FieldMap,
) -> Result<Cloud> {
    let mut w = Wire::new(path, base, bytes, enc)?;
    let header = w.header()?;
    let height = w.u32()? as usize;
    let width = w.u32()? as usize;
    // A PointField is at least a 4-byte name length, 4 + 1 + 4 bytes.
    let nfields = w.len(13)?;
    let mut fields = Vec::with_capacity(nfields);
    for _ in 0..nfields {
        let name = w.string()?;
        let offset = w.u32()?;
        let datatype = w.u8()?;
        let count = w.u32()?;
        fields.push(PointField {
            name,
            offset,
            datatype,
            count,
        });
    }
    let big_endian = w.u8()? != 0;
    let point_step = w.u32()? as usize;
    let row_step = w.u32()? as usize;
    let data_at = w.at;
    let ndata = w.len(1)?;
    let data = w.take(ndata)?;
    let _is_dense = w.u8()?;
    let points = height
        .checked_mul(width)
        .ok_or_else(|| w.bad(data_at, "height x width overflows"))?;
    // Rows may be padded (row_step >= width * point_step); every point
    // must lie within the data.
    let fits = points == 0
        || (|| {
            let row = width.checked_mul(point_step)?;
            if height > 1 && row > row_step {
                return None;
            }
            let need = (height - 1).checked_mul(row_step)?.checked_add(row)?;
            (need <= data.len()).then_some(())
        })()
        .is_some();
    if !fits {
        return Err(w.bad(
            data_at,
            format!(
                "{height} x {width} points of {point_step} bytes (rows of {row_step}) do not fit {} data bytes",
                data.len()
            ),
        ));
    }
    for f in &fields {
        let size = f.size().ok_or_else(|| {
            w.bad(
                data_at,
                format!("field {}: unknown datatype {}", f.name, f.datatype),
            )
        })?;
        if f.offset as usize + size > point_step {
            return Err(w.bad(
                data_at,
                format!(
                    "field {} at {} does not fit a point of {point_step} bytes",
                    f.name, f.offset
                ),
            ));
        }
    }
    let names: Vec<&str> = fields.iter().map(|f| f.name.as_str()).collect();
    let get = |p: usize, k: usize| {
        let f = &fields[k];
        let (row, col) = (p / width.max(1), p % width.max(1));
        let at = row * row_step + col * point_step + f.offset as usize;
        let size = f.size().unwrap_or(1);
        let mut b = [0u8; 8];
        b[..size].copy_from_slice(&data[at..at + size]);
        if big_endian {
            b[..size].reverse();
        }
        value(f.datatype, b)
    };
    let scan = map.build_scan(path, base, &names, points, header.stamp.secs(), get)?;
    let fields = fields.into_iter().map(|f| f.name).collect();
    Ok(Cloud {
        header,
        fields,
        scan,
    })
}

fn value(datatype: u8, b: [u8; 8]) -> f64 {
    let w4 = [b[0], b[1], b[2], b[3]];
    match datatype {
        1 => f64::from(b[0] as i8),
        2 => f64::from(b[0]),
        3 => f64::from(i16::from_le_bytes([b[0], b[1]])),
        4 => f64::from(u16::from_le_bytes([b[0], b[1]])),
        5 => f64::from(i32::from_le_bytes(w4)),
        6 => f64::from(u32::from_le_bytes(w4)),
        7 => f64::from(f32::from_le_bytes(w4)),
        _ => f64::from_le_bytes(b),
    }
}

/// Decodes a `sensor_msgs/PointCloud` (points and named channels) into a
/// scan at its header's stamp; the [`FieldMap`] picks channels by name.
pub fn decode_point_cloud(
    path: &Path,
    base: u64,
    bytes: &[u8],
    enc: Encoding,
    map: &FieldMap,
) -> Result<Cloud> {
    let mut w = Wire::new(path, base, bytes, enc)?;
    let header = w.header()?;
    let n = w.len(12)?;
    let mut xyz = Vec::with_capacity(n);
    for _ in 0..n {
        xyz.push([w.f32()?, w.f32()?, w.f32()?]);
    }
    let nch = w.len(8)?;
    let mut names = vec!["x".to_string(), "y".to_string(), "z".to_string()];
    let mut channels = Vec::with_capacity(nch);
    for _ in 0..nch {
        let at = w.at;
        names.push(w.string()?);
        let m = w.len(4)?;
        if m != n {
            return Err(w.bad(at, format!("a channel of {m} values for {n} points")));
        }
        let mut v = Vec::with_capacity(m);
        for _ in 0..m {
            v.push(w.f32()?);
        }
        channels.push(v);
    }
    let refs: Vec<&str> = names.iter().map(String::as_str).collect();
    let get = |p: usize, k: usize| f64::from(if k < 3 { xyz[p][k] } else { channels[k - 3][p] });
    let scan = map.build_scan(path, base, &refs, n, header.stamp.secs(), get)?;
    Ok(Cloud {
        header,
        fields: names,
        scan,
    })
}

/// A pose message as a [`Pose`] at its header's stamp (or at `record_time`
/// where the stamp is zero): `nav_msgs/Odometry`,
/// `geometry_msgs/PoseStamped` or `geometry_msgs/PoseWithCovarianceStamped`
/// (ROS1 or ROS2 names). A quaternion that is not of unit length is an error.
pub fn decode_pose(
    path: &Path,
    base: u64,
    bytes: &[u8],
    enc: Encoding,
    msg_type: &str,
    record_time: RosTime,
) -> Result<Pose> {
    let mut w = Wire::new(path, base, bytes, enc)?;
    let header = w.header()?;
    match base_type(msg_type).as_str() {
        "nav_msgs/Odometry" => {
            w.string()?;
        }
        "geometry_msgs/PoseStamped" | "geometry_msgs/PoseWithCovarianceStamped" => {}
        other => {
            return Err(Error::invalid(format!(
                "{}: {other} is not a pose message (nav_msgs/Odometry, geometry_msgs/PoseStamped, geometry_msgs/PoseWithCovarianceStamped)",
                path.display()
            )));
        }
    }
    let at = w.at;
    let v: Vec<f64> = (0..7).map(|_| w.f64()).collect::<Result<_>>()?;
    let stamp = if header.stamp.is_zero() {
        record_time
    } else {
        header.stamp
    };
    let pose = Pose {
        timestamp_secs: stamp.secs(),
        position: [v[0], v[1], v[2]],
        orientation: [v[3], v[4], v[5], v[6]],
    };
    if !pose.is_valid() {
        return Err(w.bad(
            at,
            "a pose that is not finite or whose quaternion is not of unit length",
        ));
    }
    Ok(pose)
}

fn put_ros1_header(b: &mut Vec<u8>, seq: u32, stamp: RosTime, frame_id: &str) {
    b.extend_from_slice(&seq.to_le_bytes());
    b.extend_from_slice(&stamp.sec.to_le_bytes());
    b.extend_from_slice(&stamp.nsec.to_le_bytes());
    b.extend_from_slice(&(frame_id.len() as u32).to_le_bytes());
    b.extend_from_slice(frame_id.as_bytes());
}

/// A ROS1 `sensor_msgs/PointCloud2` of a scan: f32 fields `x y z velocity
/// rcs` (20-byte points, little-endian), for fixtures and re-packing;
/// [`decode_point_cloud2`] with the default [`FieldMap`] reads it back.
pub fn encode_point_cloud2(scan: &RadarScan, seq: u32, stamp: RosTime, frame_id: &str) -> Vec<u8> {
    let n = scan.len() as u32;
    let mut b = Vec::with_capacity(128 + 20 * scan.len());
    put_ros1_header(&mut b, seq, stamp, frame_id);
    for v in [1, n] {
        b.extend_from_slice(&v.to_le_bytes());
    }
    let names = ["x", "y", "z", "velocity", "rcs"];
    b.extend_from_slice(&(names.len() as u32).to_le_bytes());
    for (k, name) in names.iter().enumerate() {
        b.extend_from_slice(&(name.len() as u32).to_le_bytes());
        b.extend_from_slice(name.as_bytes());
        b.extend_from_slice(&(4 * k as u32).to_le_bytes());
        b.push(7);
        b.extend_from_slice(&1u32.to_le_bytes());
    }
    b.push(0);
    for v in [20, 20 * n, 20 * n] {
        b.extend_from_slice(&v.to_le_bytes());
    }
    let cols = [scan.x(), scan.y(), scan.z(), scan.v_r(), scan.rcs()];
    for i in 0..scan.len() {
        for c in &cols {
            b.extend_from_slice(&c[i].to_le_bytes());
        }
    }
    b.push(1);
    b
}

/// A ROS1 `nav_msgs/Odometry` of a pose (zero covariances and twist), for
/// fixtures; [`decode_pose`] reads it back.
pub fn encode_odometry(pose: &Pose, seq: u32, frame_id: &str, child_frame_id: &str) -> Vec<u8> {
    let t = pose.timestamp_secs.max(0.0);
    let stamp = RosTime {
        sec: t.floor() as u32,
        nsec: ((t - t.floor()) * 1e9).round().min(999_999_999.0) as u32,
    };
    let mut b = Vec::with_capacity(700);
    put_ros1_header(&mut b, seq, stamp, frame_id);
    b.extend_from_slice(&(child_frame_id.len() as u32).to_le_bytes());
    b.extend_from_slice(child_frame_id.as_bytes());
    for v in pose.position.iter().chain(&pose.orientation) {
        b.extend_from_slice(&v.to_le_bytes());
    }
    b.resize(b.len() + 8 * (36 + 6 + 36), 0);
    b
}

/// `sensor_msgs/Imu`, without its covariances.
#[derive(Debug, Clone, PartialEq)]
pub struct Imu {
    /// The message header.
    pub header: Header,
    /// Orientation quaternion `[x, y, z, w]`.
    pub orientation: [f64; 4],
    /// Angular velocity (rad/s).
    pub angular_velocity: [f64; 3],
    /// Linear acceleration (m/s^2).
    pub linear_acceleration: [f64; 3],
}

/// Decodes a `sensor_msgs/Imu`.
pub fn decode_imu(path: &Path, base: u64, bytes: &[u8], enc: Encoding) -> Result<Imu> {
    let mut w = Wire::new(path, base, bytes, enc)?;
    let header = w.header()?;
    let vec =
        |w: &mut Wire<'_>, n: usize| -> Result<Vec<f64>> { (0..n).map(|_| w.f64()).collect() };
    let o = vec(&mut w, 4)?;
    vec(&mut w, 9)?;
    let g = vec(&mut w, 3)?;
    vec(&mut w, 9)?;
    let a = vec(&mut w, 3)?;
    vec(&mut w, 9)?;
    Ok(Imu {
        header,
        orientation: [o[0], o[1], o[2], o[3]],
        angular_velocity: [g[0], g[1], g[2]],
        linear_acceleration: [a[0], a[1], a[2]],
    })
}

/// Which radar topic to read from a bag, and how.
#[derive(Debug, Clone, PartialEq)]
pub struct RadarTopic {
    /// The point-cloud topic (`sensor_msgs/PointCloud2` or `sensor_msgs/PointCloud`).
    pub topic: String,
    /// A `std_msgs/Header` topic whose stamps time the scans, matched by
    /// `seq` (as the TI sample's trigger topic, whose scans carry a zero
    /// stamp). ROS1 only: ROS2 headers have no `seq`.
    pub time_topic: Option<String>,
    /// Which fields hold the range rate and the RCS.
    pub field_map: FieldMap,
    /// A pose topic of the same recording (see [`decode_pose`]), collected
    /// into [`RadarScans::poses`].
    pub pose_topic: Option<String>,
}

impl RadarTopic {
    /// A topic with the default field names and no trigger topic.
    pub fn new(topic: impl Into<String>) -> Self {
        Self {
            topic: topic.into(),
            time_topic: None,
            field_map: FieldMap::default(),
            pose_topic: None,
        }
    }
}

/// Where each scan's time came from.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TimeSources {
    /// From the trigger topic's stamp with the same `seq`.
    pub trigger: usize,
    /// From the scan's own `header.stamp`.
    pub stamp: usize,
    /// From the recorder's receive time: the documented fallback when the
    /// stamp is zero and no trigger matches.
    pub record: usize,
}

/// The scans of a radar topic, in time order, and how they were timed.
#[derive(Debug, Clone, PartialEq)]
pub struct RadarScans {
    /// The scans (the topic's `frame_id` as the sensor name).
    pub scans: Vec<RadarScan>,
    /// The point fields of the first scan.
    pub fields: Vec<String>,
    /// The message type, e.g. `sensor_msgs/PointCloud2`.
    pub msg_type: String,
    /// How many scans each time source timed.
    pub times: TimeSources,
    /// Messages seen on the trigger topic.
    pub triggers: usize,
    /// Scans whose time went backwards in file order (they are sorted).
    pub reordered: usize,
    /// The pose topic's poses, in time order (empty without one).
    pub poses: Vec<Pose>,
}

/// A message type without ROS2's `/msg/` (`sensor_msgs/msg/Imu` -> `sensor_msgs/Imu`).
pub fn base_type(msg_type: &str) -> String {
    msg_type.replacen("/msg/", "/", 1)
}

/// Builds [`RadarScans`] from the messages of a bag or an MCAP file, fed
/// in file order.
#[derive(Debug)]
pub(crate) struct ScanCollector<'o> {
    opts: &'o RadarTopic,
    clouds: Vec<(Cloud, RosTime)>,
    triggers: std::collections::HashMap<u32, RosTime>,
    trigger_count: usize,
    msg_type: String,
    poses: Vec<Pose>,
}

impl<'o> ScanCollector<'o> {
    pub(crate) fn new(opts: &'o RadarTopic) -> Self {
        Self {
            opts,
            clouds: Vec::new(),
            triggers: Default::default(),
            trigger_count: 0,
            msg_type: String::new(),
            poses: Vec::new(),
        }
    }

    /// Topics the collector wants.
    pub(crate) fn topics(&self) -> Vec<&'o str> {
        let mut t = vec![self.opts.topic.as_str()];
        t.extend(self.opts.time_topic.as_deref());
        t.extend(self.opts.pose_topic.as_deref());
        t
    }

    #[allow(clippy::too_many_arguments)]
    pub(crate) fn message(
        &mut self,
        path: &Path,
        base: u64,
        topic: &str,
        msg_type: &str,
        record_time: RosTime,
        bytes: &[u8],
        enc: Encoding,
    ) -> Result<()> {
        let kind = base_type(msg_type);
        if self.opts.time_topic.as_deref() == Some(topic) {
            if kind != "std_msgs/Header" {
                return Err(Error::invalid(format!(
                    "{}: the time topic {topic} is {msg_type}, not std_msgs/Header",
                    path.display()
                )));
            }
            let h = decode_header(path, base, bytes, enc)?;
            self.trigger_count += 1;
            if let Some(seq) = h.seq {
                self.triggers.insert(seq, h.stamp);
            }
            return Ok(());
        }
        if self.opts.pose_topic.as_deref() == Some(topic) {
            self.poses
                .push(decode_pose(path, base, bytes, enc, msg_type, record_time)?);
            return Ok(());
        }
        if topic != self.opts.topic {
            return Ok(());
        }
        let cloud = match kind.as_str() {
            "sensor_msgs/PointCloud2" => {
                decode_point_cloud2(path, base, bytes, enc, &self.opts.field_map)?
            }
            "sensor_msgs/PointCloud" => {
                decode_point_cloud(path, base, bytes, enc, &self.opts.field_map)?
            }
            _ => {
                return Err(Error::invalid(format!(
                    "{}: topic {topic} is {msg_type}, not a sensor_msgs/PointCloud2 or PointCloud",
                    path.display()
                )));
            }
        };
        self.msg_type = kind;
        self.clouds.push((cloud, record_time));
        Ok(())
    }

    pub(crate) fn finish(self, path: &Path) -> Result<RadarScans> {
        if self.clouds.is_empty() {
            return Err(Error::invalid(format!(
                "{}: no messages on topic {}",
                path.display(),
                self.opts.topic
            )));
        }
        let mut times = TimeSources::default();
        let fields = self.clouds[0].0.fields.clone();
        let mut scans = Vec::with_capacity(self.clouds.len());
        for (cloud, record) in self.clouds {
            let trigger = cloud.header.seq.and_then(|s| self.triggers.get(&s));
            let t = if let Some(t) = trigger {
                times.trigger += 1;
                *t
            } else if !cloud.header.stamp.is_zero() {
                times.stamp += 1;
                cloud.header.stamp
            } else {
                times.record += 1;
                record
            };
            let mut scan = cloud.scan;
            scan.set_timestamp_secs(t.secs());
            if !cloud.header.frame_id.is_empty() {
                scan = scan.with_sensor(cloud.header.frame_id);
            }
            scans.push(scan);
        }
        let reordered = scans
            .windows(2)
            .filter(|w| w[1].timestamp_secs() < w[0].timestamp_secs())
            .count();
        scans.sort_by(|a, b| a.timestamp_secs().total_cmp(&b.timestamp_secs()));
        let mut poses = self.poses;
        poses.sort_by(|a, b| a.timestamp_secs.total_cmp(&b.timestamp_secs));
        Ok(RadarScans {
            poses,
            scans,
            fields,
            msg_type: self.msg_type,
            times,
            triggers: self.trigger_count,
            reordered,
        })
    }
}
