//! The crate's one error type.
//!
//! Every variant that comes from a file names the file (as given: the root
//! joined with the dataset-relative path); variants about a value name the
//! field (a feature name, an `info.json` key, an episode-metadata column).
//! Nothing in this crate panics on bad input: it returns one of these.

use std::path::{Path, PathBuf};

/// Result alias for the crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Everything that can go wrong reading or writing a LeRobot dataset.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// A file or directory the format requires is not there.
    #[error("{}: missing ({what})", path.display())]
    Missing {
        /// The path that was looked for.
        path: PathBuf,
        /// What it should have held, e.g. "dataset info".
        what: &'static str,
    },

    /// An operating-system error on a path.
    #[error("{}: {source}", path.display())]
    Io {
        /// The path being read or written.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },

    /// A JSON file (or JSONL line) that does not parse.
    #[error("{}{}: invalid JSON: {source}", path.display(), line.map(|l| format!(" line {l}")).unwrap_or_default())]
    Json {
        /// The file.
        path: PathBuf,
        /// 1-based line for JSONL files.
        line: Option<usize>,
        /// The parser's error.
        #[source]
        source: serde_json::Error,
    },

    /// A parquet file that cannot be read or written.
    #[error("{}: parquet: {source}", path.display())]
    Parquet {
        /// The file.
        path: PathBuf,
        /// The parquet/arrow error.
        #[source]
        source: parquet::errors::ParquetError,
    },

    /// A file that parses but whose content breaks the format: a wrong
    /// `codebase_version`, a missing key, a column of the wrong type or
    /// shape, metadata that disagrees with the data, a task that is not
    /// UTF-8, an image that does not decode.
    #[error("{}: field `{field}`: {message}", path.display())]
    Format {
        /// The file.
        path: PathBuf,
        /// The key, feature or column.
        field: String,
        /// What is wrong.
        message: String,
    },

    /// Something the format allows but this crate does not (yet) handle,
    /// e.g. decoding `video` features (issue #6) or 2-D numeric features.
    #[error("{}: field `{field}`: unsupported: {message}", path.display())]
    Unsupported {
        /// The file (or dataset root).
        path: PathBuf,
        /// The feature or key.
        field: String,
        /// What is not supported.
        message: String,
    },

    /// A frame or feature given to the writer that does not match the
    /// declared features (nothing was written).
    #[error("feature `{feature}`: {message}")]
    Input {
        /// The feature name.
        feature: String,
        /// What is wrong.
        message: String,
    },

    /// The writer's destination already holds files.
    #[error("{}: already exists and is not an empty directory", path.display())]
    Exists {
        /// The dataset root.
        path: PathBuf,
    },

    /// An API call out of order or out of range (e.g. saving an empty
    /// episode, an episode index past the end, a writer that failed before).
    #[error("{0}")]
    Usage(String),
}

impl Error {
    pub(crate) fn io(path: impl AsRef<Path>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.as_ref().to_path_buf(),
            source,
        }
    }

    /// An error opening a required file or directory: [`Error::Missing`]
    /// (`what` names it) when it does not exist, else [`Error::Io`].
    pub(crate) fn open(path: impl AsRef<Path>, what: &'static str, source: std::io::Error) -> Self {
        let path = path.as_ref().to_path_buf();
        if source.kind() == std::io::ErrorKind::NotFound {
            Error::Missing { path, what }
        } else {
            Error::Io { path, source }
        }
    }

    pub(crate) fn parquet(path: impl AsRef<Path>, source: parquet::errors::ParquetError) -> Self {
        Error::Parquet {
            path: path.as_ref().to_path_buf(),
            source,
        }
    }

    pub(crate) fn format(
        path: impl AsRef<Path>,
        field: impl Into<String>,
        message: impl Into<String>,
    ) -> Self {
        Error::Format {
            path: path.as_ref().to_path_buf(),
            field: field.into(),
            message: message.into(),
        }
    }

    pub(crate) fn unsupported(
        path: impl AsRef<Path>,
        field: impl Into<String>,
        message: impl Into<String>,
    ) -> Self {
        Error::Unsupported {
            path: path.as_ref().to_path_buf(),
            field: field.into(),
            message: message.into(),
        }
    }

    pub(crate) fn input(feature: impl Into<String>, message: impl Into<String>) -> Self {
        Error::Input {
            feature: feature.into(),
            message: message.into(),
        }
    }
}
