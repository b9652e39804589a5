//! ROS2 bags as MCAP, through the `mcap` crate's sans-io reader: it checks
//! the magic and frames the top-level records, with a record length limit
//! ([`McapLimits`]) so that no record can make it allocate more. Chunks come
//! whole and are walked here: `zstd` and `lz4` decompressed to at most the
//! declared size (itself within the limit), the CRC checked, every inner
//! record's length checked against its chunk. The three records we use
//! (schema, channel, message) are parsed here too, every string length
//! checked against its record; message payloads are decoded by
//! [`super::ros`] (`cdr` and `ros1` message encodings).
//!
//! Errors name the file and the byte offset that the reader had reached
//! (MCAP's framing errors carry no position of their own).

use std::collections::BTreeMap;
use std::fs::File;
use std::io::Read;
use std::path::Path;

use ::mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};

use super::ros::{Encoding, RadarScans, RadarTopic, ScanCollector};
use super::rosbag::RosTime;
use crate::error::{Error, Result};

const OP_SCHEMA: u8 = 0x03;
const OP_CHANNEL: u8 = 0x04;
const OP_MESSAGE: u8 = 0x05;
const OP_CHUNK: u8 = 0x06;

/// Bounds on what an MCAP file may make the reader allocate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct McapLimits {
    /// The largest record (and decompressed chunk record) accepted, bytes.
    pub record_length_limit: usize,
}

impl Default for McapLimits {
    fn default() -> Self {
        Self {
            record_length_limit: 256 << 20,
        }
    }
}

/// A channel with its schema's name.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct McapChannel {
    /// The channel id.
    pub id: u16,
    /// The topic.
    pub topic: String,
    /// `cdr` (ROS2), `ros1`, ...
    pub message_encoding: String,
    /// The schema's name: the message type, e.g. `sensor_msgs/msg/PointCloud2`.
    pub schema_name: String,
}

impl McapChannel {
    /// The message layout, or an error for an encoding we do not decode.
    pub fn encoding(&self, path: &Path) -> Result<Encoding> {
        match self.message_encoding.as_str() {
            "cdr" => Ok(Encoding::Cdr),
            "ros1" => Ok(Encoding::Ros1),
            other => Err(Error::invalid(format!(
                "{}: topic {} has message encoding `{other}` (cdr and ros1 are read)",
                path.display(),
                self.topic
            ))),
        }
    }
}

/// One message, borrowed from the reader.
#[derive(Debug, Clone, Copy)]
pub struct McapMessage<'a> {
    /// Its channel.
    pub channel: &'a McapChannel,
    /// The publisher's sequence number.
    pub sequence: u32,
    /// The log time.
    pub log_time: RosTime,
    /// The payload.
    pub data: &'a [u8],
    /// How far into the file the reader was (for error messages).
    pub offset: u64,
}

/// The channels and message counts an MCAP file holds.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct McapSummary {
    /// Channels by id.
    pub channels: BTreeMap<u16, McapChannel>,
    /// Messages seen, by channel id.
    pub messages: BTreeMap<u16, u64>,
    /// Earliest and latest log time.
    pub time_span: Option<(RosTime, RosTime)>,
}

/// A bounded little-endian reader of one record.
struct Rec<'a> {
    path: &'a Path,
    offset: u64,
    b: &'a [u8],
    at: usize,
}

impl<'a> Rec<'a> {
    fn new(path: &'a Path, offset: u64, b: &'a [u8]) -> Self {
        Self {
            path,
            offset,
            b,
            at: 0,
        }
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        let s = self
            .b
            .get(self.at..self.at.saturating_add(n))
            .ok_or_else(|| {
                Error::corrupt(
                    self.path,
                    self.offset,
                    format!("a record of {} bytes ends inside a field", self.b.len()),
                )
            })?;
        self.at += n;
        Ok(s)
    }

    fn u16(&mut self) -> Result<u16> {
        let b = self.take(2)?;
        Ok(u16::from_le_bytes([b[0], b[1]]))
    }

    fn u32(&mut self) -> Result<u32> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }

    fn u64(&mut self) -> Result<u64> {
        let b = self.take(8)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(b);
        Ok(u64::from_le_bytes(a))
    }

    fn string(&mut self) -> Result<String> {
        let n = self.u32()? as usize;
        let s = self.take(n)?;
        String::from_utf8(s.to_vec())
            .map_err(|_| Error::corrupt(self.path, self.offset, "a string that is not UTF-8"))
    }
}

fn ros_time(ns: u64) -> RosTime {
    RosTime {
        sec: u32::try_from(ns / 1_000_000_000).unwrap_or(u32::MAX),
        nsec: (ns % 1_000_000_000) as u32,
    }
}

/// Calls `f` on every message of the given topics (all when `None`) of
/// the MCAP file at `path`, in file order; returns what the file holds.
pub fn for_each_message(
    path: &Path,
    topics: Option<&[&str]>,
    limits: McapLimits,
    f: impl FnMut(McapMessage<'_>) -> Result<()>,
) -> Result<McapSummary> {
    let file = File::open(path).map_err(|e| Error::io(path, e))?;
    for_each_message_in(path, file, topics, limits, f)
}

/// [`for_each_message`] over any reader (`path` names it in errors).
pub fn for_each_message_in(
    path: &Path,
    mut src: impl Read,
    topics: Option<&[&str]>,
    limits: McapLimits,
    mut f: impl FnMut(McapMessage<'_>) -> Result<()>,
) -> Result<McapSummary> {
    // The crate frames the top-level records; chunks come whole and are
    // walked here (its in-chunk walk underflows on an inner record longer
    // than its chunk: found by fuzz/ mcap, mcap 0.26.0).
    let mut reader = LinearReader::new_with_options(
        LinearReaderOptions::default()
            .with_record_length_limit(limits.record_length_limit)
            .with_emit_chunks(true),
    );
    let mut state = State {
        path,
        topics,
        limits,
        schemas: BTreeMap::new(),
        summary: McapSummary::default(),
    };
    let mut offset = 0u64;
    while let Some(event) = reader.next_event() {
        let event = event.map_err(|e| Error::corrupt(path, offset, format!("MCAP: {e}")))?;
        match event {
            LinearReadEvent::ReadRequest(n) => {
                let buf = reader.insert(n);
                let got = src.read(buf).map_err(|e| Error::io(path, e))?;
                reader.notify_read(got);
                offset += got as u64;
            }
            LinearReadEvent::Record { data, opcode } => {
                if opcode == OP_CHUNK {
                    let records = state.chunk(offset, data)?;
                    walk_records(path, offset, &records, |op, rec| {
                        state.record(op, rec, offset, &mut f)
                    })?;
                } else {
                    state.record(opcode, data, offset, &mut f)?;
                }
            }
        }
    }
    Ok(state.summary)
}

/// Inner records of a chunk: opcode (1 byte), length (u64), data.
fn walk_records(
    path: &Path,
    offset: u64,
    b: &[u8],
    mut each: impl FnMut(u8, &[u8]) -> Result<()>,
) -> Result<()> {
    let mut at = 0usize;
    while at < b.len() {
        let head = b.get(at..at + 9).ok_or_else(|| {
            Error::corrupt(
                path,
                offset,
                "a chunk ends inside a record's opcode and length",
            )
        })?;
        let mut len = [0u8; 8];
        len.copy_from_slice(&head[1..]);
        let len = u64::from_le_bytes(len);
        let data = usize::try_from(len)
            .ok()
            .and_then(|n| b.get(at + 9..(at + 9).checked_add(n)?))
            .ok_or_else(|| {
                Error::corrupt(
                    path,
                    offset,
                    format!(
                        "a record of {len} bytes in a chunk with {} left",
                        b.len() - at - 9
                    ),
                )
            })?;
        each(head[0], data)?;
        at += 9 + data.len();
    }
    Ok(())
}

struct State<'p, 't> {
    path: &'p Path,
    topics: Option<&'t [&'t str]>,
    limits: McapLimits,
    schemas: BTreeMap<u16, String>,
    summary: McapSummary,
}

impl State<'_, '_> {
    /// A chunk record's inner records, decompressed within the limit and
    /// checked against the chunk's CRC (when it has one).
    fn chunk(&self, offset: u64, data: &[u8]) -> Result<Vec<u8>> {
        let path = self.path;
        let mut r = Rec::new(path, offset, data);
        let _start = r.u64()?;
        let _end = r.u64()?;
        let size = r.u64()?;
        let crc = r.u32()?;
        let compression = r.string()?;
        let len = r.u64()?;
        let records = usize::try_from(len)
            .ok()
            .and_then(|n| r.take(n).ok())
            .ok_or_else(|| {
                Error::corrupt(
                    path,
                    offset,
                    format!("chunk records of {len} bytes run past the chunk"),
                )
            })?;
        if size > self.limits.record_length_limit as u64 {
            return Err(Error::corrupt(
                path,
                offset,
                format!(
                    "a chunk of {size} bytes uncompressed, over the limit of {}",
                    self.limits.record_length_limit
                ),
            ));
        }
        let out = match compression.as_str() {
            "" => records.to_vec(),
            "zstd" => zstd::stream::read::Decoder::new(records)
                .and_then(|d| super::bounded_decode(d, size))
                .map_err(|e| Error::corrupt(path, offset, format!("zstd chunk: {e}")))?,
            "lz4" => super::bounded_decode(lz4_flex::frame::FrameDecoder::new(records), size)
                .map_err(|e| Error::corrupt(path, offset, format!("lz4 chunk: {e}")))?,
            other => {
                return Err(Error::corrupt(
                    path,
                    offset,
                    format!("unsupported chunk compression `{other}`"),
                ));
            }
        };
        if out.len() as u64 != size {
            return Err(Error::corrupt(
                path,
                offset,
                format!(
                    "a chunk that decompresses to {}{} bytes, its header says {size}",
                    if out.len() as u64 > size {
                        "more than "
                    } else {
                        ""
                    },
                    out.len().min(size as usize)
                ),
            ));
        }
        if crc != 0 && crc32fast::hash(&out) != crc {
            return Err(Error::corrupt(path, offset, "chunk CRC mismatch"));
        }
        Ok(out)
    }

    fn record(
        &mut self,
        opcode: u8,
        data: &[u8],
        offset: u64,
        f: &mut impl FnMut(McapMessage<'_>) -> Result<()>,
    ) -> Result<()> {
        let path = self.path;
        let mut r = Rec::new(path, offset, data);
        match opcode {
            OP_SCHEMA => {
                let id = r.u16()?;
                let name = r.string()?;
                self.schemas.insert(id, name);
            }
            OP_CHANNEL => {
                let id = r.u16()?;
                let schema_id = r.u16()?;
                let topic = r.string()?;
                let message_encoding = r.string()?;
                // Schema 0 means "no schema"; a missing one is an error.
                let schema_name = match schema_id {
                    0 => String::new(),
                    s => self.schemas.get(&s).cloned().ok_or_else(|| {
                        Error::corrupt(
                            path,
                            offset,
                            format!("channel {id} ({topic}) names schema {s}, not yet defined"),
                        )
                    })?,
                };
                self.summary.channels.insert(
                    id,
                    McapChannel {
                        id,
                        topic,
                        message_encoding,
                        schema_name,
                    },
                );
            }
            OP_MESSAGE => {
                let channel_id = r.u16()?;
                let sequence = r.u32()?;
                let log_time = ros_time(r.u64()?);
                let _publish = r.u64()?;
                let payload = &data[r.at..];
                let channel = self.summary.channels.get(&channel_id).ok_or_else(|| {
                    Error::corrupt(
                        path,
                        offset,
                        format!("a message on channel {channel_id}, never defined"),
                    )
                })?;
                *self.summary.messages.entry(channel_id).or_default() += 1;
                let span = self.summary.time_span.get_or_insert((log_time, log_time));
                span.0 = span.0.min(log_time);
                span.1 = span.1.max(log_time);
                if self
                    .topics
                    .is_none_or(|t| t.contains(&channel.topic.as_str()))
                {
                    f(McapMessage {
                        channel,
                        sequence,
                        log_time,
                        data: payload,
                        offset,
                    })?;
                }
            }
            // Header, footer, indexes, statistics, attachments, metadata.
            _ => {}
        }
        Ok(())
    }
}

/// An MCAP file's radar topic as scans (see [`RadarTopic`]; ROS2 headers
/// carry no `seq`, so scans are timed by their stamps, or by the log time
/// where a stamp is zero).
pub fn read_radar_scans(path: &Path, topic: &RadarTopic) -> Result<RadarScans> {
    let file = File::open(path).map_err(|e| Error::io(path, e))?;
    radar_scans_in(path, file, topic, McapLimits::default())
}

/// [`read_radar_scans`] over any reader.
pub fn radar_scans_in(
    path: &Path,
    src: impl Read,
    topic: &RadarTopic,
    limits: McapLimits,
) -> Result<RadarScans> {
    radar_scans_with_progress(path, src, topic, limits, |_| {})
}

/// [`radar_scans_in`], calling `progress(bytes read)` after each wanted message.
pub fn radar_scans_with_progress(
    path: &Path,
    src: impl Read,
    topic: &RadarTopic,
    limits: McapLimits,
    mut progress: impl FnMut(u64),
) -> Result<RadarScans> {
    let mut c = ScanCollector::new(topic);
    let topics = c.topics();
    for_each_message_in(path, src, Some(&topics), limits, |m| {
        progress(m.offset);
        let enc = m.channel.encoding(path)?;
        c.message(
            path,
            m.offset,
            &m.channel.topic,
            &m.channel.schema_name,
            m.log_time,
            m.data,
            enc,
        )
    })?;
    c.finish(path)
}
