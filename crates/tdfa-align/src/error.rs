//! The crate's error type.

/// Errors of the alignment.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A configuration value out of range.
    #[error("invalid alignment config `{key}`: {reason}")]
    InvalidConfig {
        /// The key.
        key: &'static str,
        /// What is wrong.
        reason: String,
    },
    /// A motion sample that cannot be integrated.
    #[error("motion of frame {frame}: {reason}")]
    InvalidMotion {
        /// The frame's index in the window, oldest first.
        frame: usize,
        /// What is wrong.
        reason: String,
    },
    /// Inputs that do not fit together.
    #[error("alignment input mismatch: {0}")]
    Mismatch(String),
    /// A tensor operation failed.
    #[error(transparent)]
    Candle(#[from] candle::Error),
}

/// `Result` with this crate's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
