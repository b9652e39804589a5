//! The packed scan file of one sequence (`scans.bin`): a header, the scans
//! one after another, and an index so that one scan can be read without
//! reading the rest. Layout in `docs/dataset-format.md`.
//!
//! Reading is strict and bounded: every size in the file is checked against
//! the file's length before anything is allocated from it.

use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use tdfa_radar::RadarScan;

use crate::error::{Error, Result};
use crate::fsutil::write_atomic;

/// The first eight bytes of a scan file.
pub const MAGIC: [u8; 8] = *b"TDFASCAN";
/// The format version this build reads and writes.
pub const VERSION: u32 = 1;
/// Header length in bytes.
pub const HEADER_LEN: u64 = 64;
/// Bytes of one index entry.
pub const INDEX_ENTRY_LEN: u64 = 16;
/// Bytes of a record before its points (timestamp, count, reserved).
pub const RECORD_HEADER_LEN: u64 = 16;
/// Flag bit: every point carries a label byte.
pub const FLAG_LABELS: u32 = 1;

fn record_len(points: u64, labels: bool) -> Option<u64> {
    let per_point = 20 + u64::from(labels);
    points
        .checked_mul(per_point)?
        .checked_add(RECORD_HEADER_LEN)
}

/// Writes scans (and optionally one label byte per point) to `path`,
/// atomically.
pub fn write_scan_file(path: &Path, scans: &[RadarScan], labels: Option<&[Vec<u8>]>) -> Result<()> {
    if let Some(labels) = labels {
        if labels.len() != scans.len() {
            return Err(Error::invalid(format!(
                "{} label arrays for {} scans",
                labels.len(),
                scans.len()
            )));
        }
        for (i, (l, s)) in labels.iter().zip(scans).enumerate() {
            if l.len() != s.len() {
                return Err(Error::invalid(format!(
                    "scan {i}: {} labels for {} points",
                    l.len(),
                    s.len()
                )));
            }
        }
    }
    let has_labels = labels.is_some();
    let body: u64 = scans
        .iter()
        .map(|s| record_len(s.len() as u64, has_labels).unwrap_or(u64::MAX))
        .fold(0u64, |a, b| a.saturating_add(b));
    let index_offset = HEADER_LEN + body;
    let total = index_offset + INDEX_ENTRY_LEN * scans.len() as u64;
    let mut out = Vec::with_capacity(
        usize::try_from(total).map_err(|_| Error::invalid("scan file too large"))?,
    );
    out.extend_from_slice(&MAGIC);
    out.extend_from_slice(&VERSION.to_le_bytes());
    out.extend_from_slice(&(if has_labels { FLAG_LABELS } else { 0 }).to_le_bytes());
    out.extend_from_slice(&(scans.len() as u64).to_le_bytes());
    out.extend_from_slice(&index_offset.to_le_bytes());
    out.resize(HEADER_LEN as usize, 0);
    let mut offsets = Vec::with_capacity(scans.len());
    for (i, scan) in scans.iter().enumerate() {
        if !scan.timestamp_secs().is_finite() {
            return Err(Error::invalid(format!("scan {i}: timestamp is not finite")));
        }
        let n = u32::try_from(scan.len())
            .map_err(|_| Error::invalid(format!("scan {i}: too many points")))?;
        offsets.push((out.len() as u64, n));
        out.extend_from_slice(&scan.timestamp_secs().to_le_bytes());
        out.extend_from_slice(&n.to_le_bytes());
        out.extend_from_slice(&0u32.to_le_bytes());
        for field in [scan.x(), scan.y(), scan.z(), scan.v_r(), scan.rcs()] {
            for v in field {
                out.extend_from_slice(&v.to_le_bytes());
            }
        }
        if let Some(labels) = labels {
            out.extend_from_slice(&labels[i]);
        }
    }
    debug_assert_eq!(out.len() as u64, index_offset);
    for (offset, n) in offsets {
        out.extend_from_slice(&offset.to_le_bytes());
        out.extend_from_slice(&n.to_le_bytes());
        out.extend_from_slice(&0u32.to_le_bytes());
    }
    write_atomic(path, &out)
}

/// One scan read back, with its labels if the file has them.
#[derive(Debug, Clone, PartialEq)]
pub struct StoredScan {
    /// The scan.
    pub scan: RadarScan,
    /// One label byte per point, if the file carries labels.
    pub labels: Option<Vec<u8>>,
}

#[derive(Debug, Clone, Copy)]
struct IndexEntry {
    offset: u64,
    points: u64,
}

/// An open scan file: header and index checked, scans read on demand.
#[derive(Debug)]
pub struct ScanFile {
    path: PathBuf,
    file: File,
    has_labels: bool,
    index: Vec<IndexEntry>,
}

fn u32_at(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}

fn u64_at(b: &[u8], at: usize) -> u64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[at..at + 8]);
    u64::from_le_bytes(a)
}

/// Header fields, checked against the file length.
struct Header {
    has_labels: bool,
    count: u64,
    index_offset: u64,
}

fn parse_header(path: &Path, head: &[u8], file_len: u64) -> Result<Header> {
    if file_len < HEADER_LEN || head.len() < HEADER_LEN as usize {
        return Err(Error::corrupt(
            path,
            0,
            format!("{file_len} bytes is shorter than the {HEADER_LEN}-byte header"),
        ));
    }
    if head[..8] != MAGIC {
        return Err(Error::corrupt(path, 0, "not a tdfa scan file (bad magic)"));
    }
    let version = u32_at(head, 8);
    if version != VERSION {
        return Err(Error::Version {
            path: path.to_path_buf(),
            found: version,
            supported: VERSION,
        });
    }
    let flags = u32_at(head, 12);
    if flags & !FLAG_LABELS != 0 {
        return Err(Error::corrupt(
            path,
            12,
            format!("unknown flags {flags:#x}"),
        ));
    }
    let count = u64_at(head, 16);
    let index_offset = u64_at(head, 24);
    if index_offset < HEADER_LEN || index_offset > file_len {
        return Err(Error::corrupt(
            path,
            24,
            format!("index offset {index_offset} outside the file's {file_len} bytes"),
        ));
    }
    let index_len = count.checked_mul(INDEX_ENTRY_LEN);
    if index_len != Some(file_len - index_offset) {
        return Err(Error::corrupt(
            path,
            16,
            format!(
                "header claims {count} scans, but the index at byte {index_offset} leaves {} bytes (need {})",
                file_len - index_offset,
                index_len.map_or_else(|| "more than u64".into(), |v| v.to_string())
            ),
        ));
    }
    Ok(Header {
        has_labels: flags & FLAG_LABELS != 0,
        count,
        index_offset,
    })
}

/// Checks the index: records are contiguous from the header to the index
/// and each fits. `bytes` is the index region, starting at `index_offset`.
fn parse_index(path: &Path, header: &Header, bytes: &[u8]) -> Result<Vec<IndexEntry>> {
    // count * 16 == bytes.len() <= file length, so this allocation is bounded by the file.
    let mut index = Vec::with_capacity(header.count as usize);
    let mut expected = HEADER_LEN;
    for i in 0..header.count as usize {
        let at = i * INDEX_ENTRY_LEN as usize;
        let offset = u64_at(bytes, at);
        let points = u64::from(u32_at(bytes, at + 8));
        let entry_pos = header.index_offset + at as u64;
        if offset != expected {
            return Err(Error::corrupt(
                path,
                entry_pos,
                format!("scan {i} starts at byte {offset}, expected {expected}"),
            ));
        }
        let end = record_len(points, header.has_labels).and_then(|l| offset.checked_add(l));
        match end {
            Some(end) if end <= header.index_offset => expected = end,
            _ => {
                return Err(Error::corrupt(
                    path,
                    entry_pos,
                    format!(
                        "scan {i} of {points} points runs past the index at byte {}",
                        header.index_offset
                    ),
                ));
            }
        }
        index.push(IndexEntry { offset, points });
    }
    if expected != header.index_offset {
        return Err(Error::corrupt(
            path,
            expected,
            format!(
                "{} unused bytes before the index",
                header.index_offset - expected
            ),
        ));
    }
    Ok(index)
}

/// Parses one record; `rec` holds exactly its bytes.
fn parse_record(
    path: &Path,
    entry: IndexEntry,
    has_labels: bool,
    rec: &[u8],
) -> Result<StoredScan> {
    let timestamp = f64::from_le_bytes(rec[0..8].try_into().unwrap_or_default());
    let n = u64::from(u32_at(rec, 8));
    if n != entry.points {
        return Err(Error::corrupt(
            path,
            entry.offset + 8,
            format!("record holds {n} points, the index says {}", entry.points),
        ));
    }
    if !timestamp.is_finite() {
        return Err(Error::corrupt(
            path,
            entry.offset,
            "timestamp is not finite",
        ));
    }
    let n = n as usize;
    let field = |k: usize| -> Vec<f32> {
        let start = RECORD_HEADER_LEN as usize + k * 4 * n;
        rec[start..start + 4 * n]
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect()
    };
    let scan = RadarScan::new(field(0), field(1), field(2), field(3), field(4), timestamp)?;
    let labels = has_labels.then(|| {
        let start = RECORD_HEADER_LEN as usize + 20 * n;
        rec[start..start + n].to_vec()
    });
    Ok(StoredScan { scan, labels })
}

impl ScanFile {
    /// Opens a scan file, reading and checking only its header and index.
    pub fn open(path: &Path) -> Result<Self> {
        let io = |e| Error::io(path, e);
        let mut file = File::open(path).map_err(io)?;
        let file_len = file.metadata().map_err(io)?.len();
        let mut head = vec![0u8; HEADER_LEN.min(file_len) as usize];
        file.read_exact(&mut head).map_err(io)?;
        let header = parse_header(path, &head, file_len)?;
        let mut idx = vec![0u8; (file_len - header.index_offset) as usize];
        file.seek(SeekFrom::Start(header.index_offset))
            .map_err(io)?;
        file.read_exact(&mut idx).map_err(io)?;
        let index = parse_index(path, &header, &idx)?;
        Ok(Self {
            path: path.to_path_buf(),
            file,
            has_labels: header.has_labels,
            index,
        })
    }

    /// Number of scans.
    pub fn len(&self) -> usize {
        self.index.len()
    }

    /// Whether the file holds no scans.
    pub fn is_empty(&self) -> bool {
        self.index.is_empty()
    }

    /// Whether points carry labels.
    pub fn has_labels(&self) -> bool {
        self.has_labels
    }

    /// Reads scan `i` alone.
    pub fn read_scan(&mut self, i: usize) -> Result<StoredScan> {
        let entry = *self.index.get(i).ok_or_else(|| {
            Error::invalid(format!(
                "{}: scan {i} of {}",
                self.path.display(),
                self.index.len()
            ))
        })?;
        let len = record_len(entry.points, self.has_labels).unwrap_or(0) as usize;
        let mut rec = vec![0u8; len];
        let io = |e| Error::io(&self.path, e);
        self.file.seek(SeekFrom::Start(entry.offset)).map_err(io)?;
        self.file.read_exact(&mut rec).map_err(io)?;
        parse_record(&self.path, entry, self.has_labels, &rec)
    }
}

/// Reads every scan of a file in one go (the fast path for loading a
/// sequence): one read of the file, then the same checks as [`ScanFile`].
pub fn read_scan_file(path: &Path) -> Result<Vec<StoredScan>> {
    let bytes = crate::fsutil::read(path)?;
    parse_scan_file(path, &bytes)
}

/// Parses a whole scan file held in memory; `path` names it in errors.
pub fn parse_scan_file(path: &Path, bytes: &[u8]) -> Result<Vec<StoredScan>> {
    let header = parse_header(path, bytes, bytes.len() as u64)?;
    let index = parse_index(path, &header, &bytes[header.index_offset as usize..])?;
    index
        .iter()
        .map(|&e| {
            let len = record_len(e.points, header.has_labels).unwrap_or(0) as usize;
            let start = e.offset as usize;
            parse_record(path, e, header.has_labels, &bytes[start..start + len])
        })
        .collect()
}
