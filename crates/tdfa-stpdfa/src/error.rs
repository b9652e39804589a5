//! The crate's error type.

/// Errors of the aggregator.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A configuration value out of range.
    #[error("invalid STPDFA config `{key}`: {reason}")]
    InvalidConfig {
        /// The key.
        key: &'static str,
        /// What is wrong.
        reason: String,
    },
    /// Inputs of the wrong shapes or kinds.
    #[error("STPDFA input mismatch: {0}")]
    Mismatch(String),
    /// A tensor operation failed.
    #[error(transparent)]
    Candle(#[from] candle::Error),
}

/// `Result` with this crate's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
