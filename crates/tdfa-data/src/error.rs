//! The crate's one error type.

use std::path::PathBuf;

/// Everything that can go wrong in `tdfa-data`. Parse errors name the file
/// and the byte offset where the problem was found.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An I/O error on a file.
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

    /// A file whose bytes do not follow its format.
    #[error("{path}: byte {offset}: {what}")]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// Where the problem was found.
        offset: u64,
        /// What is wrong.
        what: String,
    },

    /// A file written by another version of the format.
    #[error("{path}: format version {found}, this build reads version {supported}")]
    Version {
        /// The file.
        path: PathBuf,
        /// The version in the file.
        found: u32,
        /// The version this build reads.
        supported: u32,
    },

    /// A manifest that does not parse or does not make sense.
    #[error("{path}: {what}")]
    Manifest {
        /// The manifest file.
        path: PathBuf,
        /// What is wrong.
        what: String,
    },

    /// Data that is inconsistent in memory (before writing, or across files).
    #[error("{what}")]
    Invalid {
        /// What is wrong.
        what: String,
    },

    /// A named sequence that the dataset does not have.
    #[error("no sequence `{name}` in the dataset")]
    UnknownSequence {
        /// The name asked for.
        name: String,
    },

    /// A radar error from building a scan.
    #[error(transparent)]
    Radar(#[from] tdfa_radar::Error),
}

impl Error {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            source,
        }
    }

    pub(crate) fn corrupt(path: impl Into<PathBuf>, offset: u64, what: impl Into<String>) -> Self {
        Self::Corrupt {
            path: path.into(),
            offset,
            what: what.into(),
        }
    }

    pub(crate) fn invalid(what: impl Into<String>) -> Self {
        Self::Invalid { what: what.into() }
    }
}

/// `Result` with this crate's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
