//! Atomic writes: a temporary file in the same folder, fsync, rename; a
//! reader never sees half a file.

use std::io::Write;
use std::path::Path;

use crate::error::{Error, Result};

/// Writes `bytes` to `path` atomically.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomic_impl(path, bytes, None)
}

/// The same code path as [`write_atomic`], stopped as a crash would stop
/// it: after writing the first `written` bytes of the temporary file, it
/// returns an I/O error and leaves the temporary file behind. For testing
/// that an interrupted save loses nothing.
pub fn write_atomic_interrupted(path: &Path, bytes: &[u8], written: usize) -> Result<()> {
    write_atomic_impl(path, bytes, Some(written.min(bytes.len())))
}

/// The temporary file beside `path` that an atomic write fills before
/// the rename, its folder created.
fn temp_beside(path: &Path) -> Result<std::path::PathBuf> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    Ok(dir.join(format!(".{name}.tmp-{}", std::process::id())))
}

fn write_atomic_impl(path: &Path, bytes: &[u8], stop: Option<usize>) -> Result<()> {
    let tmp = temp_beside(path)?;
    let result = (|| {
        let mut f = std::fs::File::create(&tmp).map_err(|e| Error::io(&tmp, e))?;
        if let Some(n) = stop {
            f.write_all(&bytes[..n]).map_err(|e| Error::io(&tmp, e))?;
            let crash = std::io::Error::other("write interrupted (injected)");
            return Err(Error::io(&tmp, crash));
        }
        f.write_all(bytes).map_err(|e| Error::io(&tmp, e))?;
        f.sync_all().map_err(|e| Error::io(&tmp, e))?;
        drop(f);
        std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
    })();
    if result.is_err() && stop.is_none() {
        // Best effort: the error that matters is the one returned.
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// Reads a whole file.
pub fn read(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| Error::io(path, e))
}

/// Copies `src` to `dst` atomically (a temporary file beside `dst`,
/// fsync, rename), creating `dst`'s folder.
pub fn copy_atomic(src: &Path, dst: &Path) -> Result<()> {
    let tmp = temp_beside(dst)?;
    let result = (|| {
        std::fs::copy(src, &tmp).map_err(|e| Error::io(src, e))?;
        std::fs::File::open(&tmp)
            .and_then(|f| f.sync_all())
            .map_err(|e| Error::io(&tmp, e))?;
        std::fs::rename(&tmp, dst).map_err(|e| Error::io(dst, e))
    })();
    if result.is_err() {
        // Best effort: the error that matters is the one returned.
        let _ = std::fs::remove_file(&tmp);
    }
    result
}
