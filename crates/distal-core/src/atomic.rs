//! Atomic file output: write beside the destination, rename into place.
//!
//! Every file distal writes goes through [`PendingFile`], so a crash, an
//! error or a kill never leaves a partial output under the final name, and a
//! reader (or a memory map) of the old file is never disturbed.

use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

/// A temporary file beside `dest`, renamed onto it by [`commit`](Self::commit);
/// dropped without a commit, it is removed.
#[derive(Debug)]
pub struct PendingFile {
    tmp: PathBuf,
    dest: PathBuf,
    committed: bool,
}

impl PendingFile {
    /// Reserves a temporary path in `dest`'s directory (which must exist).
    pub fn new(dest: &Path) -> Result<Self> {
        let name = dest
            .file_name()
            .ok_or_else(|| Error::Format {
                path: dest.to_path_buf(),
                field: "path".into(),
                msg: "is not a file path".into(),
            })?
            .to_string_lossy()
            .into_owned();
        let dir = match dest.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        if !dir.is_dir() {
            return Err(Error::Io {
                path: dest.to_path_buf(),
                source: std::io::Error::new(
                    std::io::ErrorKind::NotFound,
                    format!("the directory {} does not exist", dir.display()),
                ),
            });
        }
        Ok(Self {
            tmp: dir.join(format!(".{name}.{}.tmp", std::process::id())),
            dest: dest.to_path_buf(),
            committed: false,
        })
    }

    /// Where to write the content.
    pub fn path(&self) -> &Path {
        &self.tmp
    }

    /// The final destination.
    pub fn dest(&self) -> &Path {
        &self.dest
    }

    /// Renames the written temporary file onto the destination.
    pub fn commit(mut self) -> Result<()> {
        std::fs::rename(&self.tmp, &self.dest).map_err(|source| Error::Io {
            path: self.dest.clone(),
            source,
        })?;
        self.committed = true;
        Ok(())
    }
}

impl Drop for PendingFile {
    fn drop(&mut self) {
        if !self.committed {
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

/// Writes `bytes` to `dest` atomically.
pub fn write(dest: &Path, bytes: &[u8]) -> Result<()> {
    let pending = PendingFile::new(dest)?;
    std::fs::write(pending.path(), bytes).map_err(|source| Error::Io {
        path: pending.path().to_path_buf(),
        source,
    })?;
    pending.commit()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn commits_or_leaves_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let dest = dir.path().join("out.bin");
        {
            let p = PendingFile::new(&dest).unwrap();
            std::fs::write(p.path(), b"partial").unwrap();
            // Dropped without commit.
        }
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
        write(&dest, b"done").unwrap();
        assert_eq!(std::fs::read(&dest).unwrap(), b"done");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
        assert!(PendingFile::new(&dir.path().join("missing/out.bin")).is_err());
    }
}
