//! The one error type of `distal-core`.

use std::path::PathBuf;

/// Everything that can go wrong in the core. Messages name the offending
/// input (a file, a field, an argument) so that a user can fix it.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An argument or an input array is unusable (wrong shape, empty, bad value).
    #[error("{0}")]
    Invalid(String),

    /// An input holds NaN or infinity.
    #[error("{what} holds a non-finite value ({value}) at position {index}")]
    NonFinite {
        /// The input.
        what: String,
        /// The position of the value.
        index: usize,
        /// The value.
        value: f64,
    },

    /// A file could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },

    /// A file exists but its content is not what it should be.
    #[error("{}: field `{field}`: {msg}", path.display())]
    Format {
        /// The file.
        path: PathBuf,
        /// The field concerned.
        field: String,
        /// What is wrong.
        msg: String,
    },
}

/// `Result` with the core's [`Error`].
pub type Result<T> = std::result::Result<T, Error>;

/// Shorthand for an [`Error::Invalid`].
pub(crate) fn invalid(msg: impl Into<String>) -> Error {
    Error::Invalid(msg.into())
}

/// Fails with [`Error::NonFinite`] on the first NaN or infinity in `values`.
pub fn check_finite<T: Copy + Into<f64>>(what: &str, values: &[T]) -> Result<()> {
    match values.iter().position(|v| !(*v).into().is_finite()) {
        None => Ok(()),
        Some(index) => Err(Error::NonFinite {
            what: what.to_string(),
            index,
            value: values[index].into(),
        }),
    }
}
