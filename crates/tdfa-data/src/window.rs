//! K-frame windows: the newest scan and the K-1 before it, consecutive in
//! one sequence, never across a gap in time larger than a bound.

/// How windows are formed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WindowConfig {
    /// Frames per window (K; 3 in the paper).
    pub frames: usize,
    /// The largest allowed time between consecutive frames (s).
    pub max_gap_secs: f64,
}

impl Default for WindowConfig {
    fn default() -> Self {
        Self {
            frames: 3,
            max_gap_secs: 0.5,
        }
    }
}

/// The scans of a window, oldest first: `newest + 1 - K ..= newest`.
pub fn window_frames(newest: usize, frames: usize) -> std::ops::RangeInclusive<usize> {
    (newest + 1).saturating_sub(frames.max(1))..=newest
}

/// Every scan index that ends a complete window, given the scans' timestamps.
/// A gap larger than the bound (or a timestamp going backwards) starts over.
pub fn windows(timestamps: &[f64], cfg: WindowConfig) -> Vec<usize> {
    let k = cfg.frames.max(1);
    let mut out = Vec::new();
    let mut run = 0usize;
    for (i, &t) in timestamps.iter().enumerate() {
        let continues = i > 0 && {
            let dt = t - timestamps[i - 1];
            dt.is_finite() && dt > 0.0 && dt <= cfg.max_gap_secs
        };
        run = if continues { run + 1 } else { 1 };
        if run >= k {
            out.push(i);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn windows_never_cross_a_gap() {
        let t = [0.0, 0.1, 0.2, 0.3, 1.5, 1.6, 1.7, 1.8];
        assert_eq!(windows(&t, WindowConfig::default()), vec![2, 3, 6, 7]);
        assert_eq!(window_frames(6, 3), 4..=6);
        let one = WindowConfig {
            frames: 1,
            ..Default::default()
        };
        assert_eq!(windows(&t, one).len(), t.len());
        assert!(windows(&[0.0, 0.1, 0.05, 0.15], WindowConfig::default()).is_empty());
    }
}
