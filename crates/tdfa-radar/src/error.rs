//! The crate's one error type.

/// Everything that can go wrong in `tdfa-radar`.
///
/// A RANSAC that finds no consensus, or a scan whose geometry hides the
/// ego-velocity, is a normal outcome of the algorithm: it comes back as a
/// variant here with the counts that explain it, never as a panic.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Error {
    /// The per-point arrays of a scan do not have one length.
    #[error("scan field `{field}` has {len} values, but `x` has {expected}")]
    LengthMismatch {
        /// The field whose length differs from `x`'s.
        field: &'static str,
        /// Its length.
        len: usize,
        /// The length of `x`.
        expected: usize,
    },

    /// A point index given to [`crate::RadarScan::select`] is past the end.
    #[error("point index {index} is out of range for a scan of {len} points")]
    IndexOutOfRange {
        /// The index asked for.
        index: usize,
        /// The scan's length.
        len: usize,
    },

    /// Too few usable points to estimate anything.
    #[error(
        "too few usable points: {valid} of {total} (the other {ignored} are non-finite or at zero range), need at least {required}"
    )]
    TooFewPoints {
        /// Points in the scan.
        total: usize,
        /// Points that are finite and not at zero range.
        valid: usize,
        /// Points that were skipped as non-finite or at zero range.
        ignored: usize,
        /// The minimum the estimator needs.
        required: usize,
    },

    /// No hypothesis reached the minimum inlier count or ratio.
    #[error(
        "no RANSAC consensus: the best hypothesis has {best_inliers} inliers of {valid} usable points after {iterations} iterations, need {required}"
    )]
    NoConsensus {
        /// Usable points.
        valid: usize,
        /// Inliers of the best hypothesis found.
        best_inliers: usize,
        /// Inliers needed (the larger of the configured count and ratio).
        required: usize,
        /// Iterations run.
        iterations: usize,
    },

    /// The point directions span fewer than two dimensions: not even a
    /// planar velocity is observable (all points in one direction, say).
    #[error(
        "degenerate geometry: the directions of {points} points determine the velocity in only {rank} dimension(s) (eigenvalue ratio {eigen_ratio:.3e}, noise gain {noise_gain:.1}); need at least 2"
    )]
    Degenerate {
        /// Points whose directions were examined.
        points: usize,
        /// Number of directions in which the velocity is observable.
        rank: usize,
        /// Eigenvalue ratio of the first direction that failed (to the largest).
        eigen_ratio: f64,
        /// Its noise gain `1 / sqrt(lambda)`.
        noise_gain: f64,
    },

    /// A configuration value is out of its range.
    #[error("invalid config `{key}`: {reason}")]
    InvalidConfig {
        /// The key.
        key: &'static str,
        /// What is wrong with it.
        reason: String,
    },

    /// A step of a track whose time is not finite or not after the
    /// previous step's.
    #[error(
        "track step at {timestamp_secs} s: times must be finite and increasing{}",
        .previous_secs.map_or(String::new(), |p| format!(" (the previous step was at {p} s)"))
    )]
    Timestamp {
        /// The step's time.
        timestamp_secs: f64,
        /// The previous step's time, if any.
        previous_secs: Option<f64>,
    },

    /// A rigid transform whose rotation part is not a rotation.
    #[error("not a rotation matrix: {reason}")]
    InvalidRotation {
        /// What is wrong with it.
        reason: String,
    },
}

/// `Result` with this crate's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// The error of a configuration value out of its range, for the configs'
/// `validate`.
pub(crate) fn bad_config(key: &'static str, reason: impl Into<String>) -> Result<()> {
    Err(Error::InvalidConfig {
        key,
        reason: reason.into(),
    })
}
