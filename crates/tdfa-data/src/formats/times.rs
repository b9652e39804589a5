//! Scan times kept beside a folder of numbered scans: `times.txt`, one
//! time in seconds a line, the k-th line timing the k-th scan (the KITTI
//! convention; a line's first number counts, so `frame time` pairs read
//! too). Blank lines and `#` comments are skipped. Strictly increasing:
//! two scans at one time, or a time going back, are errors naming the
//! line.

use std::path::Path;

use crate::error::{Error, Result};

/// The file name looked for beside the scans when no times file is given.
pub const TIMES_FILE: &str = "times.txt";

/// Reads a times file: finite, strictly increasing seconds.
pub fn read_times(path: &Path) -> Result<Vec<f64>> {
    let text = super::text(path)?;
    let mut out: Vec<f64> = Vec::new();
    for (line_no, (at, line)) in super::lines(&text).enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let n = line_no + 1;
        let first = line.split([' ', '\t', ',']).next().unwrap_or("");
        let t = first
            .parse::<f64>()
            .ok()
            .filter(|t| t.is_finite())
            .ok_or_else(|| {
                Error::corrupt(
                    path,
                    at,
                    format!("line {n}: `{first}` is not a time in seconds"),
                )
            })?;
        if let Some(&prev) = out.last()
            && t <= prev
        {
            return Err(Error::corrupt(
                path,
                at,
                format!(
                    "line {n}: time {t} s is not after the previous line's {prev} s (times must increase)"
                ),
            ));
        }
        out.push(t);
    }
    if out.is_empty() {
        return Err(Error::corrupt(path, 0, "no times"));
    }
    Ok(out)
}
