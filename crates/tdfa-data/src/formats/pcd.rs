//! PCD v0.7 point clouds (`DATA ascii`, `binary` and `binary_compressed`),
//! read with bounds: the header's point count and sizes are checked against
//! the bytes that follow before anything is allocated from them.
//!
//! A [`FieldMap`] says which fields hold the Doppler and the RCS; the
//! nuScenes radar layout gives `(vx, vy)` instead of a range rate, and the
//! range rate is their component along the point's direction.

use std::path::Path;

use tdfa_radar::RadarScan;

use crate::error::{Error, Result};

pub use super::FieldMap;

#[derive(Debug, Clone)]
struct Field {
    name: String,
    size: usize,
    kind: u8,
    count: usize,
    offset: usize,
}

#[derive(Debug)]
struct Header {
    fields: Vec<Field>,
    points: usize,
    point_size: usize,
    data: String,
    data_offset: usize,
}

fn parse_header(path: &Path, bytes: &[u8]) -> Result<Header> {
    let mut fields: Vec<Field> = Vec::new();
    let (mut sizes, mut types, mut counts) = (Vec::new(), Vec::new(), Vec::new());
    let (mut width, mut height, mut points) = (None, None, None);
    let mut at = 0usize;
    loop {
        let rest = &bytes[at..];
        let Some(nl) = rest.iter().position(|&b| b == b'\n') else {
            return Err(Error::corrupt(
                path,
                at as u64,
                "the header ends before DATA",
            ));
        };
        let line = std::str::from_utf8(&rest[..nl])
            .map_err(|_| Error::corrupt(path, at as u64, "a header line that is not UTF-8"))?
            .trim();
        let here = at as u64;
        at += nl + 1;
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let mut words = line.split_whitespace();
        let key = words.next().unwrap_or("");
        let vals: Vec<&str> = words.collect();
        let usizes = |v: &[&str]| -> Result<Vec<usize>> {
            v.iter()
                .map(|w| {
                    w.parse::<usize>().map_err(|_| {
                        Error::corrupt(path, here, format!("{key}: `{w}` is not a count"))
                    })
                })
                .collect()
        };
        match key {
            "VERSION" | "VIEWPOINT" => {}
            "FIELDS" => {
                fields = vals
                    .iter()
                    .map(|n| Field {
                        name: n.to_string(),
                        size: 0,
                        kind: b'F',
                        count: 1,
                        offset: 0,
                    })
                    .collect()
            }
            "SIZE" => sizes = usizes(&vals)?,
            "COUNT" => counts = usizes(&vals)?,
            "TYPE" => {
                types = vals
                    .iter()
                    .map(|t| t.bytes().next().unwrap_or(b'?'))
                    .collect()
            }
            "WIDTH" => width = usizes(&vals)?.first().copied(),
            "HEIGHT" => height = usizes(&vals)?.first().copied(),
            "POINTS" => points = usizes(&vals)?.first().copied(),
            "DATA" => {
                let data = vals.first().copied().unwrap_or("").to_string();
                if fields.is_empty() || sizes.len() != fields.len() || types.len() != fields.len() {
                    return Err(Error::corrupt(
                        path,
                        here,
                        "FIELDS, SIZE and TYPE do not agree",
                    ));
                }
                if counts.is_empty() {
                    counts = vec![1; fields.len()];
                }
                if counts.len() != fields.len() {
                    return Err(Error::corrupt(path, here, "COUNT does not match FIELDS"));
                }
                let mut offset = 0usize;
                for (k, f) in fields.iter_mut().enumerate() {
                    let ok = matches!(
                        (types[k], sizes[k]),
                        (b'F', 4 | 8) | (b'I' | b'U', 1 | 2 | 4 | 8)
                    );
                    if !ok || counts[k] == 0 || counts[k] > 4096 {
                        return Err(Error::corrupt(
                            path,
                            here,
                            format!("field {}: unsupported TYPE/SIZE/COUNT", f.name),
                        ));
                    }
                    f.size = sizes[k];
                    f.kind = types[k];
                    f.count = counts[k];
                    f.offset = offset;
                    offset += f.size * f.count;
                }
                let points = points
                    .or_else(|| width.zip(height).and_then(|(w, h)| w.checked_mul(h)))
                    .ok_or_else(|| Error::corrupt(path, here, "no POINTS (or WIDTH x HEIGHT)"))?;
                return Ok(Header {
                    fields,
                    points,
                    point_size: offset,
                    data,
                    data_offset: at,
                });
            }
            other => {
                return Err(Error::corrupt(
                    path,
                    here,
                    format!("unknown header key `{other}`"),
                ));
            }
        }
    }
}

fn value(f: &Field, b: &[u8]) -> f64 {
    let a = |n: usize| {
        let mut x = [0u8; 8];
        x[..n].copy_from_slice(&b[..n]);
        x
    };
    match (f.kind, f.size) {
        (b'F', 4) => f64::from(f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
        (b'F', _) => f64::from_le_bytes(a(8)),
        (b'I', 1) => f64::from(b[0] as i8),
        (b'I', 2) => f64::from(i16::from_le_bytes([b[0], b[1]])),
        (b'I', 4) => f64::from(i32::from_le_bytes([b[0], b[1], b[2], b[3]])),
        (b'I', _) => i64::from_le_bytes(a(8)) as f64,
        (_, 1) => f64::from(b[0]),
        (_, 2) => f64::from(u16::from_le_bytes([b[0], b[1]])),
        (_, 4) => f64::from(u32::from_le_bytes([b[0], b[1], b[2], b[3]])),
        _ => u64::from_le_bytes(a(8)) as f64,
    }
}

/// LZF decompression into exactly `out_len` bytes (PCD's binary_compressed).
fn lzf(path: &Path, at: u64, input: &[u8], out_len: usize) -> Result<Vec<u8>> {
    let bad = |what: &str| Error::corrupt(path, at, format!("LZF: {what}"));
    let mut out = Vec::with_capacity(out_len);
    let mut i = 0;
    while i < input.len() {
        let ctrl = usize::from(input[i]);
        i += 1;
        if ctrl < 32 {
            let n = ctrl + 1;
            let lit = input
                .get(i..i + n)
                .ok_or_else(|| bad("a literal runs past the input"))?;
            if out.len() + n > out_len {
                return Err(bad("output longer than declared"));
            }
            out.extend_from_slice(lit);
            i += n;
        } else {
            let mut len = ctrl >> 5;
            if len == 7 {
                len += usize::from(*input.get(i).ok_or_else(|| bad("a truncated length"))?);
                i += 1;
            }
            len += 2;
            let low = usize::from(*input.get(i).ok_or_else(|| bad("a truncated offset"))?);
            i += 1;
            let back = ((ctrl & 0x1f) << 8) + low + 1;
            if back > out.len() {
                return Err(bad("a reference before the start"));
            }
            if out.len() + len > out_len {
                return Err(bad("output longer than declared"));
            }
            let start = out.len() - back;
            for k in 0..len {
                let b = out[start + k];
                out.push(b);
            }
        }
    }
    if out.len() != out_len {
        return Err(bad("output shorter than declared"));
    }
    Ok(out)
}

/// Reads a PCD file into a scan at `timestamp_secs`.
pub fn read_pcd(path: &Path, map: &FieldMap, timestamp_secs: f64) -> Result<RadarScan> {
    let bytes = crate::fsutil::read(path)?;
    parse_pcd(path, &bytes, map, timestamp_secs)
}

/// Parses PCD bytes; `path` names them in errors.
pub fn parse_pcd(
    path: &Path,
    bytes: &[u8],
    map: &FieldMap,
    timestamp_secs: f64,
) -> Result<RadarScan> {
    let h = parse_header(path, bytes)?;
    let body = &bytes[h.data_offset..];
    let at = h.data_offset as u64;
    // Point-major values of the fields we use, whatever the encoding.
    let total = h
        .points
        .checked_mul(h.point_size)
        .ok_or_else(|| Error::corrupt(path, 0, "POINTS x point size overflows"))?;
    let get: Box<dyn Fn(usize, usize) -> f64> = match h.data.as_str() {
        "binary" => {
            if body.len() < total {
                return Err(Error::corrupt(
                    path,
                    at,
                    format!(
                        "{} points of {} bytes need {total} bytes, {} follow",
                        h.points,
                        h.point_size,
                        body.len()
                    ),
                ));
            }
            let body = body[..total].to_vec();
            let fields = h.fields.clone();
            let ps = h.point_size;
            Box::new(move |p, k| value(&fields[k], &body[p * ps + fields[k].offset..]))
        }
        "binary_compressed" => {
            let word = |o: usize| {
                body.get(o..o + 4)
                    .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize)
            };
            let (Some(csize), Some(usize_)) = (word(0), word(4)) else {
                return Err(Error::corrupt(path, at, "no compressed sizes"));
            };
            if usize_ != total {
                return Err(Error::corrupt(
                    path,
                    at + 4,
                    format!("uncompressed size {usize_}, the header implies {total}"),
                ));
            }
            let input = body.get(8..8 + csize).ok_or_else(|| {
                Error::corrupt(
                    path,
                    at,
                    format!("compressed size {csize} runs past the file"),
                )
            })?;
            // LZF expands at most ~ 88x (a 3-byte reference yields 264 bytes):
            // a larger claim cannot be true, and is refused before allocating.
            if total > input.len().saturating_mul(88) + 64 {
                return Err(Error::corrupt(
                    path,
                    at + 4,
                    "uncompressed size larger than LZF can produce",
                ));
            }
            let raw = lzf(path, at + 8, input, total)?;
            // Column-major: all of field 0 for every point, then field 1, ...
            let fields = h.fields.clone();
            let n = h.points;
            let starts: Vec<usize> = fields
                .iter()
                .scan(0usize, |acc, f| {
                    let s = *acc;
                    *acc += n * f.size * f.count;
                    Some(s)
                })
                .collect();
            Box::new(move |p, k| {
                value(
                    &fields[k],
                    &raw[starts[k] + p * fields[k].size * fields[k].count..],
                )
            })
        }
        "ascii" => {
            let text = std::str::from_utf8(body).map_err(|e| {
                Error::corrupt(path, at + e.valid_up_to() as u64, "ASCII data is not UTF-8")
            })?;
            let per_point: usize = h.fields.iter().map(|f| f.count).sum();
            let first_of: Vec<usize> = h
                .fields
                .iter()
                .scan(0usize, |acc, f| {
                    let s = *acc;
                    *acc += f.count;
                    Some(s)
                })
                .collect();
            let mut vals = Vec::new();
            let mut rows = 0usize;
            for (off, line) in super::lines(text) {
                if line.trim().is_empty() {
                    continue;
                }
                if rows == h.points {
                    return Err(Error::corrupt(path, at + off, "more rows than POINTS"));
                }
                let v: Vec<f64> = line
                    .split_whitespace()
                    .map(|w| {
                        w.parse::<f64>().map_err(|_| {
                            Error::corrupt(path, at + off, format!("`{w}` is not a number"))
                        })
                    })
                    .collect::<Result<_>>()?;
                if v.len() != per_point {
                    return Err(Error::corrupt(
                        path,
                        at + off,
                        format!("{} values, expected {per_point}", v.len()),
                    ));
                }
                vals.extend(v);
                rows += 1;
            }
            if rows != h.points {
                return Err(Error::corrupt(
                    path,
                    at + body.len() as u64,
                    format!("{rows} rows, POINTS says {}", h.points),
                ));
            }
            Box::new(move |p, k| vals[p * per_point + first_of[k]])
        }
        other => {
            return Err(Error::corrupt(
                path,
                at,
                format!("unsupported DATA `{other}`"),
            ));
        }
    };
    let names: Vec<&str> = h.fields.iter().map(|f| f.name.as_str()).collect();
    map.build_scan(path, 0, &names, h.points, timestamp_secs, get)
}

/// How [`encode_pcd`] stores the points.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PcdData {
    /// One text line a point (shortest round-trip float text).
    Ascii,
    /// Point-major little-endian f32.
    Binary,
    /// Field-major f32, LZF-compressed.
    BinaryCompressed,
}

/// LZF compression (the format [`lzf`] reads): literal runs of up to 32
/// bytes and back references of 3-264 bytes within 8 KiB, found with a
/// hash of the next three bytes.
fn lzf_compress(input: &[u8]) -> Vec<u8> {
    const MAX_OFF: usize = 1 << 13;
    const MAX_REF: usize = (1 << 8) + (1 << 3);
    let mut out = Vec::with_capacity(input.len() + input.len() / 32 + 8);
    let mut table = vec![usize::MAX; 1 << 14];
    let mut lit: Vec<u8> = Vec::with_capacity(32);
    let flush = |out: &mut Vec<u8>, lit: &mut Vec<u8>| {
        if !lit.is_empty() {
            out.push((lit.len() - 1) as u8);
            out.append(lit);
        }
    };
    let mut i = 0;
    while i < input.len() {
        let mut matched = 0;
        let mut back = 0;
        if i + 2 < input.len() {
            let h = ((usize::from(input[i]) << 16
                | usize::from(input[i + 1]) << 8
                | usize::from(input[i + 2]))
            .wrapping_mul(2_654_435_761)
                >> 18)
                & ((1 << 14) - 1);
            let cand = table[h];
            table[h] = i;
            if cand != usize::MAX && i - cand <= MAX_OFF && input[cand..cand + 3] == input[i..i + 3]
            {
                let limit = (input.len() - i).min(MAX_REF);
                matched = 3;
                while matched < limit && input[cand + matched] == input[i + matched] {
                    matched += 1;
                }
                back = i - cand - 1;
            }
        }
        if matched >= 3 {
            flush(&mut out, &mut lit);
            let len = matched - 2;
            if len < 7 {
                out.push(((len << 5) | (back >> 8)) as u8);
            } else {
                out.push(((7 << 5) | (back >> 8)) as u8);
                out.push((len - 7) as u8);
            }
            out.push((back & 0xff) as u8);
            i += matched;
        } else {
            lit.push(input[i]);
            if lit.len() == 32 {
                flush(&mut out, &mut lit);
            }
            i += 1;
        }
    }
    flush(&mut out, &mut lit);
    out
}

/// The bytes of a PCD v0.7 file of a scan: fields `x y z velocity rcs`
/// (f32), which [`parse_pcd`] with the default [`FieldMap`] reads back
/// exactly, in any of the three encodings.
pub fn encode_pcd(scan: &RadarScan, data: PcdData) -> Vec<u8> {
    let n = scan.len();
    let cols = [scan.x(), scan.y(), scan.z(), scan.v_r(), scan.rcs()];
    let name = match data {
        PcdData::Ascii => "ascii",
        PcdData::Binary => "binary",
        PcdData::BinaryCompressed => "binary_compressed",
    };
    let mut out = format!(
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z velocity rcs\nSIZE 4 4 4 4 4\nTYPE F F F F F\nCOUNT 1 1 1 1 1\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {name}\n"
    )
    .into_bytes();
    match data {
        PcdData::Ascii => {
            for i in 0..n {
                let line: Vec<String> = cols.iter().map(|c| c[i].to_string()).collect();
                out.extend_from_slice(line.join(" ").as_bytes());
                out.push(b'\n');
            }
        }
        PcdData::Binary => {
            for i in 0..n {
                for c in &cols {
                    out.extend_from_slice(&c[i].to_le_bytes());
                }
            }
        }
        PcdData::BinaryCompressed => {
            let raw: Vec<u8> = cols
                .iter()
                .flat_map(|c| c.iter().flat_map(|v| v.to_le_bytes()))
                .collect();
            let packed = lzf_compress(&raw);
            out.extend_from_slice(&(packed.len() as u32).to_le_bytes());
            out.extend_from_slice(&(raw.len() as u32).to_le_bytes());
            out.extend_from_slice(&packed);
        }
    }
    out
}

/// Writes a PCD file atomically (see [`encode_pcd`]).
pub fn write_pcd(path: &Path, scan: &RadarScan, data: PcdData) -> Result<()> {
    crate::fsutil::write_atomic(path, &encode_pcd(scan, data))
}

/// A time from a file name's last run of digits: 19 digits are
/// nanoseconds, 16 microseconds (nuScenes), 13 milliseconds, 10 seconds;
/// any other run is a frame number over `rate_hz`. `None` without digits.
pub fn time_from_name(stem: &str, rate_hz: f64) -> Option<f64> {
    let digits: String = stem
        .chars()
        .rev()
        .skip_while(|c| !c.is_ascii_digit())
        .take_while(char::is_ascii_digit)
        .collect::<Vec<_>>()
        .into_iter()
        .rev()
        .collect();
    let n: u64 = digits.parse().ok()?;
    Some(match digits.len() {
        19 => n as f64 * 1e-9,
        16 => n as f64 * 1e-6,
        13 => n as f64 * 1e-3,
        10 => n as f64,
        _ => n as f64 / rate_hz,
    })
}

/// Every `*.pcd` of a folder, in name order, timed by [`time_from_name`]
/// (a name without digits is an error: its time would be a guess).
pub fn read_dir(dir: &Path, map: &FieldMap, rate_hz: f64) -> Result<Vec<RadarScan>> {
    super::names_in(dir, "", ".pcd")?
        .iter()
        .map(|stem| {
            let path = dir.join(format!("{stem}.pcd"));
            let t = time_from_name(stem, rate_hz).ok_or_else(|| {
                Error::invalid(format!(
                    "{}: no number in the name to time the scan by",
                    path.display()
                ))
            })?;
            read_pcd(&path, map, t)
        })
        .collect()
}

/// Every `*.pcd` of a folder of numbered scans, in the order of the
/// number in each name (so that `2.pcd` comes before `10.pcd`), timed by
/// the lines of `times` ([`super::times::read_times`]): the k-th scan by
/// the k-th time. A name without a number, two files of one number, or a
/// count that differs from the times file's are errors naming the file.
pub fn read_dir_with_times(dir: &Path, map: &FieldMap, times: &Path) -> Result<Vec<RadarScan>> {
    let t = super::times::read_times(times)?;
    let mut numbered: Vec<(u64, String)> = Vec::new();
    for stem in super::names_in(dir, "", ".pcd")? {
        let n = last_number(&stem).ok_or_else(|| {
            Error::invalid(format!(
                "{}: no number in the name to order the scan by",
                dir.join(format!("{stem}.pcd")).display()
            ))
        })?;
        numbered.push((n, stem));
    }
    numbered.sort();
    if let Some(w) = numbered.windows(2).find(|w| w[0].0 == w[1].0) {
        return Err(Error::invalid(format!(
            "{}: {}.pcd and {}.pcd carry the same number {}",
            dir.display(),
            w[0].1,
            w[1].1,
            w[0].0
        )));
    }
    if numbered.len() != t.len() {
        return Err(Error::corrupt(
            times,
            0,
            format!(
                "{} times for {} PCD files in {} (one line per scan)",
                t.len(),
                numbered.len(),
                dir.display()
            ),
        ));
    }
    numbered
        .iter()
        .zip(t)
        .map(|((_, stem), t)| read_pcd(&dir.join(format!("{stem}.pcd")), map, t))
        .collect()
}

/// The last run of digits of a name, as a number.
fn last_number(stem: &str) -> Option<u64> {
    let end = stem.rfind(|c: char| c.is_ascii_digit())? + 1;
    let start = stem[..end]
        .rfind(|c: char| !c.is_ascii_digit())
        .map_or(0, |k| k + 1);
    stem[start..end].parse().ok()
}
