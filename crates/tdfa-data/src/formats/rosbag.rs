//! ROS1 bags (format v2.0), read by our own code: the records, the
//! connections, the chunks (uncompressed, `bz2`, `lz4`) and the index.
//!
//! Every length is checked against the bytes that remain before anything
//! is allocated from it, and a chunk's uncompressed size against
//! [`BagLimits::max_chunk_bytes`]; a malformed bag is an [`Error::Corrupt`]
//! naming the file and the byte offset, never a panic. (The `rosbag` crate
//! panics on malformed index entries, which is why this reader is ours.)
//!
//! [`Bag::open`] walks the top-level records once, seeking over chunk
//! data, so opening costs little memory whatever the bag's size;
//! [`Bag::for_each_message`] then decompresses one chunk at a time, only
//! the chunks that hold a wanted connection, and checks each chunk against
//! the index records that follow it. The message payloads are decoded by
//! [`super::ros`].
//!
//! ```no_run
//! use tdfa_data::formats::rosbag::Bag;
//!
//! let mut bag = Bag::open("demo.bag".as_ref())?;
//! for c in bag.connections() {
//!     println!("{} {} ({} messages)", c.topic, c.msg_type, bag.message_count(c.id));
//! }
//! bag.for_each_message(Some(&["/radar"]), |m| {
//!     println!("{} bytes at {:.3} s", m.data.len(), m.time.secs());
//!     Ok(())
//! })?;
//! # Ok::<(), tdfa_data::Error>(())
//! ```

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use super::ros::{Encoding, RadarScans, RadarTopic, ScanCollector};
use crate::error::{Error, Result};

const MAGIC: &[u8] = b"#ROSBAG V2.0\n";

const OP_MESSAGE: u8 = 0x02;
const OP_BAG_HEADER: u8 = 0x03;
const OP_INDEX: u8 = 0x04;
const OP_CHUNK: u8 = 0x05;
const OP_CHUNK_INFO: u8 = 0x06;
const OP_CONNECTION: u8 = 0x07;

/// A ROS time: seconds and nanoseconds since the epoch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Default, Hash)]
pub struct RosTime {
    /// Whole seconds.
    pub sec: u32,
    /// Nanoseconds within the second.
    pub nsec: u32,
}

impl RosTime {
    /// Seconds as a float.
    pub fn secs(self) -> f64 {
        f64::from(self.sec) + 1e-9 * f64::from(self.nsec)
    }

    /// Whether both parts are zero (an unset `header.stamp`).
    pub fn is_zero(self) -> bool {
        self.sec == 0 && self.nsec == 0
    }

    fn from_le(b: [u8; 8]) -> Self {
        Self {
            sec: u32::from_le_bytes([b[0], b[1], b[2], b[3]]),
            nsec: u32::from_le_bytes([b[4], b[5], b[6], b[7]]),
        }
    }
}

/// A topic's connection: its name, message type and definition.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Connection {
    /// The connection id that message records refer to.
    pub id: u32,
    /// The topic, e.g. `/ti_mmwave/radar_scan_pcl`.
    pub topic: String,
    /// The message type, e.g. `sensor_msgs/PointCloud2`.
    pub msg_type: String,
    /// The type's MD5 sum.
    pub md5sum: String,
    /// The full message definition text.
    pub message_definition: String,
}

/// One message, borrowed from the chunk being read.
#[derive(Debug, Clone, Copy)]
pub struct Message<'a> {
    /// Its connection.
    pub connection: &'a Connection,
    /// The time the recorder received it.
    pub time: RosTime,
    /// The serialised message.
    pub data: &'a [u8],
    /// The file offset of the chunk that holds it (for error messages).
    pub chunk_offset: u64,
}

impl Message<'_> {
    /// An owned copy, as [`encode_bag`] takes it (for re-packing a bag).
    pub fn to_owned(&self) -> BagMessage {
        BagMessage {
            conn: self.connection.id,
            topic: self.connection.topic.clone(),
            msg_type: self.connection.msg_type.clone(),
            time: self.time,
            data: self.data.to_vec(),
        }
    }
}

/// Bounds on what a bag may make the reader allocate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BagLimits {
    /// The largest uncompressed chunk accepted (bytes). rosbag's default
    /// chunk threshold is 768 KiB; the default here allows 256 MiB.
    pub max_chunk_bytes: u64,
    /// The largest record header accepted (bytes).
    pub max_header_bytes: u64,
}

impl Default for BagLimits {
    fn default() -> Self {
        Self {
            max_chunk_bytes: 256 << 20,
            max_header_bytes: 1 << 20,
        }
    }
}

/// How a chunk's data is stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Compression {
    /// Stored as is.
    None,
    /// bzip2.
    Bz2,
    /// LZ4 frames (roslz4).
    Lz4,
}

impl Compression {
    /// The name a bag uses for it.
    pub fn name(self) -> &'static str {
        match self {
            Self::None => "none",
            Self::Bz2 => "bz2",
            Self::Lz4 => "lz4",
        }
    }
}

#[derive(Debug, Clone)]
struct Chunk {
    /// Offset of the chunk record.
    offset: u64,
    /// Offset and length of its (compressed) data.
    data_offset: u64,
    data_len: u64,
    compression: Compression,
    uncompressed: u64,
    /// `(connection, time, offset in the uncompressed data, index record offset)`
    /// from the index records that follow the chunk.
    index: Vec<(u32, RosTime, u32, u64)>,
}

/// What the bag header and the index say, for a summary.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct BagSummary {
    /// Chunk records found.
    pub chunks: usize,
    /// Chunks by compression name.
    pub compression: BTreeMap<&'static str, usize>,
    /// Messages listed in the index, by connection id.
    pub messages: BTreeMap<u32, u64>,
    /// Earliest and latest message time in the index.
    pub time_span: Option<(RosTime, RosTime)>,
    /// Whether the bag header points at an index (0 in a bag whose
    /// recording was cut off).
    pub indexed: bool,
}

/// An open ROS1 bag.
pub struct Bag<R = BufReader<File>> {
    path: PathBuf,
    src: R,
    len: u64,
    limits: BagLimits,
    connections: BTreeMap<u32, Connection>,
    chunks: Vec<Chunk>,
    summary: BagSummary,
}

impl<R> std::fmt::Debug for Bag<R> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Bag")
            .field("path", &self.path)
            .field("len", &self.len)
            .field("connections", &self.connections.len())
            .field("chunks", &self.chunks.len())
            .finish()
    }
}

impl Bag {
    /// Opens a bag file with the default [`BagLimits`].
    pub fn open(path: &Path) -> Result<Self> {
        let file = File::open(path).map_err(|e| Error::io(path, e))?;
        let len = file.metadata().map_err(|e| Error::io(path, e))?.len();
        Bag::from_reader(path, BufReader::new(file), len, BagLimits::default())
    }
}

impl<'b> Bag<std::io::Cursor<&'b [u8]>> {
    /// A bag in memory; `path` names it in errors.
    pub fn from_bytes(path: &Path, bytes: &'b [u8], limits: BagLimits) -> Result<Self> {
        Bag::from_reader(
            path,
            std::io::Cursor::new(bytes),
            bytes.len() as u64,
            limits,
        )
    }
}

/// A record header's fields, `name=value`, with the header's offset.
struct Fields<'a> {
    fields: Vec<(&'a [u8], &'a [u8])>,
    offset: u64,
}

impl<'a> Fields<'a> {
    fn parse(path: &Path, offset: u64, bytes: &'a [u8]) -> Result<Self> {
        let mut fields = Vec::new();
        let mut at = 0usize;
        while at < bytes.len() {
            let here = offset + at as u64;
            let len = bytes
                .get(at..at + 4)
                .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize)
                .ok_or_else(|| Error::corrupt(path, here, "a truncated header field length"))?;
            at += 4;
            let field = bytes
                .get(at..at.saturating_add(len))
                .ok_or_else(|| Error::corrupt(path, here, "a header field runs past its header"))?;
            let eq = field
                .iter()
                .position(|&b| b == b'=')
                .ok_or_else(|| Error::corrupt(path, here, "a header field without `=`"))?;
            fields.push((&field[..eq], &field[eq + 1..]));
            at += len;
        }
        Ok(Self { fields, offset })
    }

    fn get(&self, name: &str) -> Option<&'a [u8]> {
        self.fields
            .iter()
            .find(|(n, _)| *n == name.as_bytes())
            .map(|(_, v)| *v)
    }

    fn need(&self, path: &Path, name: &str) -> Result<&'a [u8]> {
        self.get(name).ok_or_else(|| {
            Error::corrupt(path, self.offset, format!("record header without `{name}`"))
        })
    }

    fn fixed<const N: usize>(&self, path: &Path, name: &str) -> Result<[u8; N]> {
        self.need(path, name)?
            .try_into()
            .map_err(|_| Error::corrupt(path, self.offset, format!("`{name}` is not {N} bytes")))
    }

    fn u32(&self, path: &Path, name: &str) -> Result<u32> {
        self.fixed::<4>(path, name).map(u32::from_le_bytes)
    }

    fn u64(&self, path: &Path, name: &str) -> Result<u64> {
        self.fixed::<8>(path, name).map(u64::from_le_bytes)
    }

    fn op(&self, path: &Path) -> Result<u8> {
        self.fixed::<1>(path, "op").map(|b| b[0])
    }

    fn text(&self, path: &Path, name: &str) -> Result<String> {
        String::from_utf8(self.need(path, name)?.to_vec())
            .map_err(|_| Error::corrupt(path, self.offset, format!("`{name}` is not UTF-8")))
    }
}

/// A record: its header bytes and where its data lies.
struct RawRecord {
    offset: u64,
    header: Vec<u8>,
    data_offset: u64,
    data_len: u64,
}

impl<R: Read + Seek> Bag<R> {
    /// Reads the magic and every top-level record header; seeks over
    /// chunk data. `len` is the source's length in bytes.
    pub fn from_reader(path: &Path, mut src: R, len: u64, limits: BagLimits) -> Result<Self> {
        let path = path.to_path_buf();
        let mut magic = [0u8; 13];
        read_exact_at(&path, &mut src, 0, &mut magic, len)?;
        if magic != MAGIC {
            return Err(Error::corrupt(&path, 0, "not a ROS bag v2.0 (bad magic)"));
        }
        let mut bag = Self {
            path,
            src,
            len,
            limits,
            connections: BTreeMap::new(),
            chunks: Vec::new(),
            summary: BagSummary::default(),
        };
        let mut at = MAGIC.len() as u64;
        let mut header: Option<(u64, u32, u32)> = None;
        let mut chunk_infos = Vec::new();
        while at < len {
            let rec = bag.record_at(at)?;
            let fields = Fields::parse(&bag.path, rec.offset + 4, &rec.header)?;
            let op = fields.op(&bag.path)?;
            match op {
                OP_BAG_HEADER => {
                    header = Some((
                        fields.u64(&bag.path, "index_pos")?,
                        fields.u32(&bag.path, "conn_count")?,
                        fields.u32(&bag.path, "chunk_count")?,
                    ));
                }
                OP_CHUNK => {
                    let name = fields.need(&bag.path, "compression")?;
                    let compression = match name {
                        b"none" => Compression::None,
                        b"bz2" => Compression::Bz2,
                        b"lz4" => Compression::Lz4,
                        other => {
                            return Err(Error::corrupt(
                                &bag.path,
                                fields.offset,
                                format!(
                                    "unknown chunk compression `{}`",
                                    String::from_utf8_lossy(other)
                                ),
                            ));
                        }
                    };
                    let uncompressed = u64::from(fields.u32(&bag.path, "size")?);
                    if uncompressed > bag.limits.max_chunk_bytes {
                        return Err(Error::corrupt(
                            &bag.path,
                            fields.offset,
                            format!(
                                "a chunk of {uncompressed} bytes uncompressed, over the limit of {}",
                                bag.limits.max_chunk_bytes
                            ),
                        ));
                    }
                    if compression == Compression::None && uncompressed != rec.data_len {
                        return Err(Error::corrupt(
                            &bag.path,
                            fields.offset,
                            format!(
                                "an uncompressed chunk of {} bytes that says {uncompressed}",
                                rec.data_len
                            ),
                        ));
                    }
                    *bag.summary
                        .compression
                        .entry(compression.name())
                        .or_default() += 1;
                    bag.chunks.push(Chunk {
                        offset: rec.offset,
                        data_offset: rec.data_offset,
                        data_len: rec.data_len,
                        compression,
                        uncompressed,
                        index: Vec::new(),
                    });
                }
                OP_CONNECTION => {
                    let c = bag.connection(&fields, &rec)?;
                    bag.add_connection(c, fields.offset)?;
                }
                OP_INDEX => bag.index_record(&fields, &rec)?,
                OP_CHUNK_INFO => {
                    chunk_infos.push((fields.u64(&bag.path, "chunk_pos")?, fields.offset));
                }
                OP_MESSAGE => {
                    return Err(Error::corrupt(
                        &bag.path,
                        rec.offset,
                        "a message record outside a chunk (a v1.2 bag?)",
                    ));
                }
                other => {
                    return Err(Error::corrupt(
                        &bag.path,
                        fields.offset,
                        format!("unknown record op {other:#04x}"),
                    ));
                }
            }
            at = rec.data_offset + rec.data_len;
        }
        let Some((index_pos, conn_count, chunk_count)) = header else {
            return Err(Error::corrupt(&bag.path, 13, "no bag header record"));
        };
        bag.summary.chunks = bag.chunks.len();
        bag.summary.indexed = index_pos != 0;
        if index_pos != 0 {
            if index_pos >= len {
                return Err(Error::corrupt(
                    &bag.path,
                    13,
                    format!("index_pos {index_pos} is past the end ({len} bytes)"),
                ));
            }
            if bag.chunks.len() != chunk_count as usize
                || bag.connections.len() != conn_count as usize
            {
                return Err(Error::corrupt(
                    &bag.path,
                    13,
                    format!(
                        "the bag header says {chunk_count} chunks and {conn_count} connections, the file has {} and {}",
                        bag.chunks.len(),
                        bag.connections.len()
                    ),
                ));
            }
            if chunk_infos.len() != bag.chunks.len() {
                return Err(Error::corrupt(
                    &bag.path,
                    index_pos,
                    format!(
                        "{} chunk info records for {} chunks",
                        chunk_infos.len(),
                        bag.chunks.len()
                    ),
                ));
            }
            for (pos, at) in chunk_infos {
                if !bag.chunks.iter().any(|c| c.offset == pos) {
                    return Err(Error::corrupt(
                        &bag.path,
                        at,
                        format!("a chunk info points at {pos}, where no chunk starts"),
                    ));
                }
            }
        }
        Ok(bag)
    }

    fn record_at(&mut self, at: u64) -> Result<RawRecord> {
        let header_len = self.u32_at(at)?;
        if u64::from(header_len) > self.limits.max_header_bytes {
            return Err(Error::corrupt(
                &self.path,
                at,
                format!("a record header of {header_len} bytes"),
            ));
        }
        let mut header = vec![0u8; header_len as usize];
        read_exact_at(&self.path, &mut self.src, at + 4, &mut header, self.len)?;
        let data_len_at = at + 4 + u64::from(header_len);
        let data_len = u64::from(self.u32_at(data_len_at)?);
        let data_offset = data_len_at + 4;
        if data_offset + data_len > self.len {
            return Err(Error::corrupt(
                &self.path,
                data_len_at,
                format!(
                    "record data of {data_len} bytes runs past the end ({} bytes)",
                    self.len
                ),
            ));
        }
        Ok(RawRecord {
            offset: at,
            header,
            data_offset,
            data_len,
        })
    }

    fn u32_at(&mut self, at: u64) -> Result<u32> {
        let mut b = [0u8; 4];
        read_exact_at(&self.path, &mut self.src, at, &mut b, self.len)?;
        Ok(u32::from_le_bytes(b))
    }

    fn data(&mut self, rec: &RawRecord) -> Result<Vec<u8>> {
        // Bounded: record_at checked data_len against the source's length.
        let mut data = vec![0u8; rec.data_len as usize];
        read_exact_at(
            &self.path,
            &mut self.src,
            rec.data_offset,
            &mut data,
            self.len,
        )?;
        Ok(data)
    }

    fn connection(&mut self, fields: &Fields<'_>, rec: &RawRecord) -> Result<Connection> {
        let data = self.data(rec)?;
        connection_from(&self.path, fields, &data, rec.data_offset)
    }

    fn add_connection(&mut self, c: Connection, at: u64) -> Result<()> {
        match self.connections.get(&c.id) {
            Some(old) if old.topic != c.topic || old.msg_type != c.msg_type => Err(Error::corrupt(
                &self.path,
                at,
                format!(
                    "connection {} is {} ({}) here and {} ({}) before",
                    c.id, c.topic, c.msg_type, old.topic, old.msg_type
                ),
            )),
            Some(_) => Ok(()),
            None => {
                self.connections.insert(c.id, c);
                Ok(())
            }
        }
    }

    fn index_record(&mut self, fields: &Fields<'_>, rec: &RawRecord) -> Result<()> {
        let ver = fields.u32(&self.path, "ver")?;
        let conn = fields.u32(&self.path, "conn")?;
        let count = u64::from(fields.u32(&self.path, "count")?);
        if ver != 1 {
            return Err(Error::corrupt(
                &self.path,
                fields.offset,
                format!("index data version {ver}"),
            ));
        }
        if count * 12 != rec.data_len {
            return Err(Error::corrupt(
                &self.path,
                rec.data_offset,
                format!(
                    "an index of {count} entries in {} bytes (12 each)",
                    rec.data_len
                ),
            ));
        }
        let Some(chunk) = self.chunks.last() else {
            return Err(Error::corrupt(
                &self.path,
                rec.offset,
                "an index record before any chunk",
            ));
        };
        let uncompressed = chunk.uncompressed;
        let data = self.data(rec)?;
        let mut entries = Vec::with_capacity(count as usize);
        for (k, e) in data.chunks_exact(12).enumerate() {
            let time = RosTime::from_le(e[..8].try_into().unwrap_or([0; 8]));
            let offset = u32::from_le_bytes([e[8], e[9], e[10], e[11]]);
            let at = rec.data_offset + 12 * k as u64;
            if u64::from(offset) >= uncompressed {
                return Err(Error::corrupt(
                    &self.path,
                    at,
                    format!("an index entry at {offset}, past its chunk's {uncompressed} bytes"),
                ));
            }
            entries.push((conn, time, offset, at));
            let span = self.summary.time_span.get_or_insert((time, time));
            span.0 = span.0.min(time);
            span.1 = span.1.max(time);
        }
        *self.summary.messages.entry(conn).or_default() += count;
        if let Some(chunk) = self.chunks.last_mut() {
            chunk.index.extend(entries);
        }
        Ok(())
    }

    /// The connections, by id.
    pub fn connections(&self) -> impl Iterator<Item = &Connection> {
        self.connections.values()
    }

    /// The messages the index lists for a connection (0 for an unindexed bag).
    pub fn message_count(&self, conn: u32) -> u64 {
        self.summary.messages.get(&conn).copied().unwrap_or(0)
    }

    /// What the header and the index say.
    pub fn summary(&self) -> &BagSummary {
        &self.summary
    }

    /// The file name used in errors.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Calls `f` on every message of the given topics (all when `None`),
    /// in file order, decompressing one chunk at a time. Each chunk is
    /// checked against its index records: every entry must point at a
    /// message record of its connection and time, and every message must
    /// be listed. `f`'s error stops the walk and is returned.
    pub fn for_each_message(
        &mut self,
        topics: Option<&[&str]>,
        mut f: impl FnMut(Message<'_>) -> Result<()>,
    ) -> Result<()> {
        let wanted: Vec<u32> = self
            .connections
            .values()
            .filter(|c| topics.is_none_or(|t| t.contains(&c.topic.as_str())))
            .map(|c| c.id)
            .collect();
        let chunks = std::mem::take(&mut self.chunks);
        let result = (|| {
            for chunk in &chunks {
                let indexed = !chunk.index.is_empty();
                if indexed && !chunk.index.iter().any(|e| wanted.contains(&e.0)) {
                    continue;
                }
                let data = self.chunk_data(chunk)?;
                self.walk_chunk(chunk, &data, &wanted, &mut f)?;
            }
            Ok(())
        })();
        self.chunks = chunks;
        result
    }

    fn chunk_data(&mut self, chunk: &Chunk) -> Result<Vec<u8>> {
        let rec = RawRecord {
            offset: chunk.offset,
            header: Vec::new(),
            data_offset: chunk.data_offset,
            data_len: chunk.data_len,
        };
        let raw = self.data(&rec)?;
        let want = chunk.uncompressed;
        let at = chunk.data_offset;
        let decoded = match chunk.compression {
            Compression::None => return Ok(raw),
            Compression::Bz2 => {
                super::bounded_decode(bzip2::read::BzDecoder::new(raw.as_slice()), want)
            }
            Compression::Lz4 => {
                super::bounded_decode(lz4_flex::frame::FrameDecoder::new(raw.as_slice()), want)
            }
        };
        let out = decoded.map_err(|e| {
            Error::corrupt(
                &self.path,
                at,
                format!("{} chunk: {e}", chunk.compression.name()),
            )
        })?;
        if out.len() as u64 != want {
            return Err(Error::corrupt(
                &self.path,
                at,
                format!(
                    "{} chunk decompresses to {}{} bytes, its header says {want}",
                    chunk.compression.name(),
                    if out.len() as u64 > want {
                        "more than "
                    } else {
                        ""
                    },
                    out.len().min(want as usize)
                ),
            ));
        }
        Ok(out)
    }

    fn walk_chunk(
        &self,
        chunk: &Chunk,
        data: &[u8],
        wanted: &[u32],
        f: &mut impl FnMut(Message<'_>) -> Result<()>,
    ) -> Result<()> {
        // Offsets in errors: the chunk's data offset plus the position in
        // the uncompressed data (exact for uncompressed chunks).
        let base = chunk.data_offset;
        let bad = |at: usize, what: String| Error::corrupt(&self.path, base + at as u64, what);
        let word = |at: usize| {
            data.get(at..at + 4)
                .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize)
        };
        // Pass 1: every record's bounds, and the messages' (offset, conn,
        // time, data range), before anything is handed out.
        let mut found: Vec<(usize, u32, RosTime, std::ops::Range<usize>)> = Vec::new();
        let mut at = 0usize;
        while at < data.len() {
            let hlen = word(at).ok_or_else(|| bad(at, "a truncated record in a chunk".into()))?;
            let header = data
                .get(at + 4..(at + 4).saturating_add(hlen))
                .ok_or_else(|| bad(at, "a record header runs past its chunk".into()))?;
            let dl_at = at + 4 + hlen;
            let dlen = word(dl_at)
                .ok_or_else(|| bad(dl_at, "a truncated record length in a chunk".into()))?;
            let body = (dl_at + 4)..(dl_at + 4).saturating_add(dlen);
            if body.end > data.len() {
                return Err(bad(dl_at, "record data runs past its chunk".into()));
            }
            let fields = Fields::parse(&self.path, base + at as u64 + 4, header)?;
            match fields.op(&self.path)? {
                OP_MESSAGE => {
                    let conn = fields.u32(&self.path, "conn")?;
                    let time = RosTime::from_le(fields.fixed::<8>(&self.path, "time")?);
                    if !self.connections.contains_key(&conn) {
                        return Err(bad(
                            at,
                            format!("a message on connection {conn}, never declared"),
                        ));
                    }
                    found.push((at, conn, time, body.clone()));
                }
                OP_CONNECTION => {
                    // Declared again at the end of the bag, parsed there;
                    // here only its id must be one the bag declares.
                    let id = fields.u32(&self.path, "conn")?;
                    if !self.connections.contains_key(&id) {
                        return Err(bad(
                            at,
                            format!("connection {id} is missing from the bag's index"),
                        ));
                    }
                }
                other => {
                    return Err(bad(at, format!("record op {other:#04x} inside a chunk")));
                }
            }
            at = body.end;
        }
        // The index that follows the chunk must list exactly its messages.
        if !chunk.index.is_empty() {
            for &(conn, time, offset, rec_at) in &chunk.index {
                let hit = found
                    .binary_search_by_key(&(offset as usize), |m| m.0)
                    .ok()
                    .map(|k| &found[k]);
                if !hit.is_some_and(|m| m.1 == conn && m.2 == time) {
                    return Err(Error::corrupt(
                        &self.path,
                        rec_at,
                        format!(
                            "an index entry (connection {conn}) points at {offset}, where its chunk has no such message"
                        ),
                    ));
                }
            }
            if chunk.index.len() != found.len() {
                return Err(bad(
                    0,
                    format!(
                        "a chunk of {} messages whose index lists {}",
                        found.len(),
                        chunk.index.len()
                    ),
                ));
            }
        }
        for (_, conn, time, body) in found {
            if wanted.contains(&conn)
                && let Some(connection) = self.connections.get(&conn)
            {
                f(Message {
                    connection,
                    time,
                    data: &data[body],
                    chunk_offset: chunk.offset,
                })?;
            }
        }
        Ok(())
    }
}

fn connection_from(
    path: &Path,
    fields: &Fields<'_>,
    data: &[u8],
    data_at: u64,
) -> Result<Connection> {
    let id = fields.u32(path, "conn")?;
    let topic = fields.text(path, "topic")?;
    let inner = Fields::parse(path, data_at, data)?;
    let opt = |name: &str| -> Result<String> {
        match inner.get(name) {
            Some(_) => inner.text(path, name),
            None => Ok(String::new()),
        }
    };
    Ok(Connection {
        id,
        topic,
        msg_type: inner.text(path, "type")?,
        md5sum: opt("md5sum")?,
        message_definition: opt("message_definition")?,
    })
}

fn read_exact_at<R: Read + Seek>(
    path: &Path,
    src: &mut R,
    at: u64,
    buf: &mut [u8],
    len: u64,
) -> Result<()> {
    if at + buf.len() as u64 > len {
        return Err(Error::corrupt(
            path,
            at,
            format!("{} bytes wanted, the file ends at {len}", buf.len()),
        ));
    }
    src.seek(SeekFrom::Start(at))
        .and_then(|_| src.read_exact(buf))
        .map_err(|e| Error::io(path, e))
}

/// A ROS1 bag's radar topic as scans (see [`RadarTopic`] for the timing).
///
/// ```no_run
/// use tdfa_data::formats::{ros::RadarTopic, rosbag};
///
/// let mut topic = RadarTopic::new("/ti_mmwave/radar_scan_pcl");
/// topic.time_topic = Some("/sensor_platform/radar_right/trigger".into());
/// let got = rosbag::read_radar_scans("demo.bag".as_ref(), &topic)?;
/// println!("{} scans, {} timed by the trigger", got.scans.len(), got.times.trigger);
/// # Ok::<(), tdfa_data::Error>(())
/// ```
pub fn read_radar_scans(path: &Path, topic: &RadarTopic) -> Result<RadarScans> {
    radar_scans(&mut Bag::open(path)?, topic)
}

/// [`read_radar_scans`] on an open bag.
pub fn radar_scans<R: Read + Seek>(bag: &mut Bag<R>, topic: &RadarTopic) -> Result<RadarScans> {
    radar_scans_with_progress(bag, topic, |_, _| {})
}

/// [`radar_scans`], calling `progress(messages read, messages indexed)` on
/// the wanted topics after each message (the total is 0 for an unindexed
/// bag).
pub fn radar_scans_with_progress<R: Read + Seek>(
    bag: &mut Bag<R>,
    topic: &RadarTopic,
    mut progress: impl FnMut(u64, u64),
) -> Result<RadarScans> {
    let path = bag.path().to_path_buf();
    let mut c = ScanCollector::new(topic);
    let topics = c.topics();
    let total: u64 = bag
        .connections()
        .filter(|k| topics.contains(&k.topic.as_str()))
        .map(|k| bag.message_count(k.id))
        .sum();
    let mut done = 0u64;
    bag.for_each_message(Some(&topics), |m| {
        done += 1;
        progress(done, total);
        c.message(
            &path,
            m.chunk_offset,
            &m.connection.topic,
            &m.connection.msg_type,
            m.time,
            m.data,
            Encoding::Ros1,
        )
    })?;
    c.finish(&path)
}

/// A message as [`encode_bag`] takes it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BagMessage {
    /// The connection id (one per topic).
    pub conn: u32,
    /// The topic.
    pub topic: String,
    /// The message type, e.g. `sensor_msgs/PointCloud2`.
    pub msg_type: String,
    /// The record time.
    pub time: RosTime,
    /// The serialised message.
    pub data: Vec<u8>,
}

fn field(out: &mut Vec<u8>, name: &str, value: &[u8]) {
    out.extend_from_slice(&((name.len() + 1 + value.len()) as u32).to_le_bytes());
    out.extend_from_slice(name.as_bytes());
    out.push(b'=');
    out.extend_from_slice(value);
}

fn record(out: &mut Vec<u8>, header: &[(&str, Vec<u8>)], data: &[u8]) {
    // Lengths are u32: encode_bag keeps chunks, and so records, under 4 GiB.
    let mut h = Vec::new();
    for (n, v) in header {
        field(&mut h, n, v);
    }
    out.extend_from_slice(&(h.len() as u32).to_le_bytes());
    out.extend_from_slice(&h);
    out.extend_from_slice(&(data.len() as u32).to_le_bytes());
    out.extend_from_slice(data);
}

fn time_bytes(t: RosTime) -> Vec<u8> {
    let mut b = t.sec.to_le_bytes().to_vec();
    b.extend_from_slice(&t.nsec.to_le_bytes());
    b
}

fn connection_record(out: &mut Vec<u8>, m: &BagMessage) {
    let mut data = Vec::new();
    field(&mut data, "topic", m.topic.as_bytes());
    field(&mut data, "type", m.msg_type.as_bytes());
    field(&mut data, "md5sum", b"*");
    field(&mut data, "message_definition", b"");
    record(
        out,
        &[
            ("op", vec![0x07]),
            ("conn", m.conn.to_le_bytes().to_vec()),
            ("topic", m.topic.as_bytes().to_vec()),
        ],
        &data,
    );
}

/// A ROS1 bag v2.0 of `msgs` in chunks of about `chunk_bytes`, as rosbag
/// lays it out: the bag header padded to 4096 bytes, each chunk followed by
/// its index records, then the connections and the chunk infos. For
/// fixtures, round trips and re-packing (a bag's chunks in another
/// compression); a record over 4 GiB is an error.
pub fn encode_bag(
    msgs: &[BagMessage],
    compression: Compression,
    chunk_bytes: usize,
) -> Result<Vec<u8>> {
    use std::io::Write;
    let mut out = b"#ROSBAG V2.0\n".to_vec();
    let header_at = out.len();
    let mut conns: BTreeMap<u32, &BagMessage> = BTreeMap::new();
    let mut body = Vec::new();
    let mut chunk_positions = Vec::new();
    let mut k = 0;
    while k < msgs.len() {
        let mut raw = Vec::new();
        let mut index: BTreeMap<u32, Vec<(RosTime, u32)>> = BTreeMap::new();
        let mut seen = Vec::new();
        while k < msgs.len() && (raw.is_empty() || raw.len() < chunk_bytes) {
            let m = &msgs[k];
            if !seen.contains(&m.conn) {
                connection_record(&mut raw, m);
                seen.push(m.conn);
            }
            conns.entry(m.conn).or_insert(m);
            index
                .entry(m.conn)
                .or_default()
                .push((m.time, raw.len() as u32));
            record(
                &mut raw,
                &[
                    ("op", vec![0x02]),
                    ("conn", m.conn.to_le_bytes().to_vec()),
                    ("time", time_bytes(m.time)),
                ],
                &m.data,
            );
            k += 1;
        }
        if raw.len() > u32::MAX as usize {
            return Err(Error::invalid(format!(
                "a bag chunk of {} bytes: over 4 GiB",
                raw.len()
            )));
        }
        let packed = match compression {
            Compression::None => raw.clone(),
            Compression::Bz2 => {
                let mut e = bzip2::write::BzEncoder::new(Vec::new(), bzip2::Compression::default());
                e.write_all(&raw)
                    .and_then(|_| e.finish())
                    .map_err(|e| Error::invalid(format!("bz2: {e}")))?
            }
            Compression::Lz4 => {
                let mut e = lz4_flex::frame::FrameEncoder::new(Vec::new());
                e.write_all(&raw)
                    .map_err(|e| Error::invalid(format!("lz4: {e}")))?;
                e.finish()
                    .map_err(|e| Error::invalid(format!("lz4: {e}")))?
            }
        };
        chunk_positions.push(body.len());
        record(
            &mut body,
            &[
                ("op", vec![0x05]),
                ("compression", compression.name().as_bytes().to_vec()),
                ("size", (raw.len() as u32).to_le_bytes().to_vec()),
            ],
            &packed,
        );
        for (conn, entries) in index {
            let mut data = Vec::new();
            for (t, o) in &entries {
                data.extend_from_slice(&time_bytes(*t));
                data.extend_from_slice(&o.to_le_bytes());
            }
            record(
                &mut body,
                &[
                    ("op", vec![0x04]),
                    ("ver", 1u32.to_le_bytes().to_vec()),
                    ("conn", conn.to_le_bytes().to_vec()),
                    ("count", (entries.len() as u32).to_le_bytes().to_vec()),
                ],
                &data,
            );
        }
    }
    // The bag header record is padded to 4096 bytes, as rosbag writes it.
    let header_len = 4096;
    let index_pos = (header_at + header_len + body.len()) as u64;
    let mut tail = Vec::new();
    for m in conns.values() {
        connection_record(&mut tail, m);
    }
    for &pos in &chunk_positions {
        let chunk_pos = (header_at + header_len + pos) as u64;
        record(
            &mut tail,
            &[
                ("op", vec![0x06]),
                ("ver", 1u32.to_le_bytes().to_vec()),
                ("chunk_pos", chunk_pos.to_le_bytes().to_vec()),
                ("start_time", vec![0; 8]),
                ("end_time", vec![0; 8]),
                ("count", 0u32.to_le_bytes().to_vec()),
            ],
            &[],
        );
    }
    let mut head = Vec::new();
    let fields = [
        ("op", vec![0x03]),
        ("index_pos", index_pos.to_le_bytes().to_vec()),
        ("conn_count", (conns.len() as u32).to_le_bytes().to_vec()),
        (
            "chunk_count",
            (chunk_positions.len() as u32).to_le_bytes().to_vec(),
        ),
    ];
    record(&mut head, &fields, &[]);
    let pad = header_len - head.len();
    head.clear();
    record(&mut head, &fields, &vec![b' '; pad]);
    out.extend_from_slice(&head);
    out.extend_from_slice(&body);
    out.extend_from_slice(&tail);
    Ok(out)
}
