//! Small filesystem helpers of the writers: files and their directories,
//! and moving finished output into place through [`distal_core::atomic`].

use std::fs::File;
use std::path::Path;

use distal_core::atomic::{self, PendingFile};

use crate::error::{Error, Result};

/// Creates `path` (and its directory).
pub(crate) fn create_file(path: &Path) -> Result<File> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    }
    File::create(path).map_err(|e| Error::io(path, e))
}

/// Writes `bytes` to `path` (creating its directory).
pub(crate) fn write_bytes(path: &Path, bytes: &[u8]) -> Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    }
    std::fs::write(path, bytes).map_err(|e| Error::io(path, e))
}

/// The error of an atomic move or write, naming the destination.
fn atomic_err(e: distal_core::Error) -> Error {
    match e {
        distal_core::Error::Io { path, source }
            if source.kind() == std::io::ErrorKind::AlreadyExists =>
        {
            Error::Exists { path }
        }
        distal_core::Error::Io { path, source } => Error::io(path, source),
        other => Error::Usage(other.to_string()),
    }
}

/// Moves the finished directory `tmp` onto `dst`, which must not exist or be
/// an empty directory ([`Error::Exists`] otherwise).
pub(crate) fn move_into_place(tmp: &Path, dst: &Path) -> Result<()> {
    atomic::move_dir(tmp, dst).map_err(atomic_err)
}

/// A temporary file beside `dest`, renamed onto it on commit (see
/// [`PendingFile`]).
pub(crate) fn pending_file(dest: &Path) -> Result<PendingFile> {
    PendingFile::new(dest).map_err(atomic_err)
}

/// Renames the written `pending` file onto its destination.
pub(crate) fn commit(pending: PendingFile) -> Result<()> {
    pending.commit().map_err(atomic_err)
}
