//! The crate's error type.

/// Errors of the peer models.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A configuration value out of range.
    #[error("invalid peer config `{key}`: {reason}")]
    InvalidConfig {
        /// The key.
        key: &'static str,
        /// What is wrong.
        reason: String,
    },
    /// Inputs that do not fit the model (a window of another length).
    #[error("peer input mismatch: {0}")]
    Mismatch(String),
    /// A tensor operation failed.
    #[error(transparent)]
    Candle(#[from] candle::Error),
    /// A layer of tdfa-stpdfa failed.
    #[error(transparent)]
    Stpdfa(#[from] tdfa_stpdfa::Error),
}

/// `Result` with this crate's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// `Ok` when `r` is a finite interval `[lo, hi)` with `lo < hi`, else the
/// error naming `key`.
pub(crate) fn check_interval<T>(key: &'static str, r: [T; 2]) -> Result<()>
where
    T: Into<f64> + Copy + std::fmt::Debug,
{
    let [lo, hi] = r.map(Into::into);
    if lo.is_finite() && hi.is_finite() && lo < hi {
        Ok(())
    } else {
        Err(Error::InvalidConfig {
            key,
            reason: format!("{r:?} is not an interval"),
        })
    }
}

/// `Ok` when `v` is finite and above zero, else the error naming `key`
/// and calling `v` a positive `what` (size, width, exponent).
pub(crate) fn check_positive<T>(key: &'static str, v: T, what: &str) -> Result<()>
where
    T: Into<f64> + Copy + std::fmt::Display,
{
    let x: f64 = v.into();
    if x.is_finite() && x > 0.0 {
        Ok(())
    } else {
        Err(Error::InvalidConfig {
            key,
            reason: format!("{v} is not a positive {what}"),
        })
    }
}
