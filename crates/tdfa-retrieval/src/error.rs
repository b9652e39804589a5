//! The crate's one error type.

use std::path::PathBuf;

/// Everything that can go wrong in `tdfa-retrieval`.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A descriptor of the wrong length.
    #[error("descriptor of dimension {got}, the index holds dimension {expected}")]
    Dimension {
        /// The index's dimension.
        expected: usize,
        /// The descriptor's.
        got: usize,
    },
    /// A descriptor with a NaN or infinite component.
    #[error("descriptor {index} has a non-finite component at {component}")]
    NonFinite {
        /// Which descriptor (in the batch given).
        index: usize,
        /// Which component.
        component: usize,
    },
    /// A search in an index with no entries.
    #[error("the index is empty")]
    Empty,
    /// A parameter out of range.
    #[error("invalid {what}")]
    Invalid {
        /// What is wrong.
        what: String,
    },
    /// An I/O error.
    // The OS error is the source, not in the message, so that a chain
    // printed as `{e:#}` names it once.
    #[error("{path}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The error.
        #[source]
        source: std::io::Error,
    },
    /// A saved index whose bytes do not follow the format.
    #[error("{path}: byte {offset}: {what}")]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// Where.
        offset: u64,
        /// What.
        what: String,
    },
}

/// `Result` with this crate's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
