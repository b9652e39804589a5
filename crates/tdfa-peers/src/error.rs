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
