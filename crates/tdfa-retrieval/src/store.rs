//! Saving and loading an index: a versioned file, read with every size
//! checked against the file's length. The tree is rebuilt on load.
//!
//! Layout (little-endian): magic `TDFAIDX\0`, version u32 = 1, dimension
//! u32, count u64, then `count x dimension` f32 descriptors, then `count` f64
//! timestamps; the file ends there.

use std::path::Path;

use crate::error::{Error, Result};
use crate::index::{Backend, DescriptorIndex, parts};

const MAGIC: [u8; 8] = *b"TDFAIDX\0";
const VERSION: u32 = 1;
const HEADER: u64 = 24;

impl DescriptorIndex {
    /// Writes the index to `path` atomically (temporary file, fsync, rename).
    pub fn save(&self, path: &Path) -> Result<()> {
        let (data, times) = parts(self);
        let mut out = Vec::with_capacity(HEADER as usize + data.len() * 4 + times.len() * 8);
        out.extend_from_slice(&MAGIC);
        out.extend_from_slice(&VERSION.to_le_bytes());
        out.extend_from_slice(&(self.dim() as u32).to_le_bytes());
        out.extend_from_slice(&(self.len() as u64).to_le_bytes());
        for v in data {
            out.extend_from_slice(&v.to_le_bytes());
        }
        for t in times {
            out.extend_from_slice(&t.to_le_bytes());
        }
        let io = |source| Error::Io {
            path: path.to_path_buf(),
            source,
        };
        let tmp = path.with_extension(format!("tmp-{}", std::process::id()));
        {
            use std::io::Write;
            let mut f = std::fs::File::create(&tmp).map_err(io)?;
            f.write_all(&out).map_err(io)?;
            f.sync_all().map_err(io)?;
        }
        std::fs::rename(&tmp, path).map_err(io)
    }

    /// Reads an index written by [`Self::save`], with the given backend.
    pub fn load(path: &Path, backend: Backend) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|source| Error::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let corrupt = |offset: u64, what: String| Error::Corrupt {
            path: path.to_path_buf(),
            offset,
            what,
        };
        let len = bytes.len() as u64;
        if len < HEADER {
            return Err(corrupt(
                0,
                format!("{len} bytes is shorter than the header"),
            ));
        }
        if bytes[..8] != MAGIC {
            return Err(corrupt(0, "not a tdfa index (bad magic)".into()));
        }
        let u32_at = |at: usize| {
            u32::from_le_bytes([bytes[at], bytes[at + 1], bytes[at + 2], bytes[at + 3]])
        };
        let version = u32_at(8);
        if version != VERSION {
            return Err(corrupt(
                8,
                format!("version {version}, this build reads {VERSION}"),
            ));
        }
        let dim = u32_at(12) as u64;
        let mut c = [0u8; 8];
        c.copy_from_slice(&bytes[16..24]);
        let count = u64::from_le_bytes(c);
        let need = count
            .checked_mul(
                dim.checked_mul(4)
                    .and_then(|b| b.checked_add(8))
                    .unwrap_or(u64::MAX),
            )
            .and_then(|b| b.checked_add(HEADER));
        if dim == 0 || need != Some(len) {
            return Err(corrupt(
                12,
                format!("dimension {dim} and count {count} do not match the file's {len} bytes"),
            ));
        }
        let (dim, count) = (dim as usize, count as usize);
        let body = &bytes[HEADER as usize..];
        let data: Vec<f32> = body[..count * dim * 4]
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        let times: Vec<f64> = body[count * dim * 4..]
            .chunks_exact(8)
            .map(|b| {
                let mut a = [0u8; 8];
                a.copy_from_slice(b);
                f64::from_le_bytes(a)
            })
            .collect();
        if let Some(at) = data.iter().position(|v| !v.is_finite()) {
            return Err(corrupt(
                HEADER + 4 * at as u64,
                "non-finite descriptor value".into(),
            ));
        }
        Self::from_batch(dim, &data, Some(&times), backend)
    }
}
