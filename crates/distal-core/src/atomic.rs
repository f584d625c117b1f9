//! Atomic output: write beside the destination, rename into place.
//!
//! Every file distal writes goes through [`PendingFile`] (or [`write`]), and
//! every directory it builds (a dataset, a stage of `distal experiment`, a
//! training checkpoint) is built under a temporary name and moved into place
//! by [`move_dir`] or [`replace_dir`]. A crash, an error or a kill therefore
//! never leaves a partial output under the final name, and a reader (or a
//! memory map) of the old file is never disturbed.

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

    /// Where to write the content. Report a failure to write it with
    /// [`error`](Self::error), which names the destination: the temporary
    /// name means nothing to a user.
    pub fn path(&self) -> &Path {
        &self.tmp
    }

    /// Creates (or truncates) the temporary file for writing; an error
    /// names the destination.
    pub fn create(&self) -> Result<std::fs::File> {
        std::fs::File::create(&self.tmp).map_err(|e| self.error(e))
    }

    /// `source`, an I/O error on the temporary file, as an error about the
    /// destination (the file being written).
    pub fn error(&self, source: std::io::Error) -> Error {
        Error::Io {
            path: self.dest.clone(),
            source,
        }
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

/// Writes `bytes` to `dest` atomically; an error names `dest`.
pub fn write(dest: &Path, bytes: &[u8]) -> Result<()> {
    use std::io::Write;
    let pending = PendingFile::new(dest)?;
    pending
        .create()?
        .write_all(bytes)
        .map_err(|e| pending.error(e))?;
    pending.commit()
}

/// Moves the finished directory `tmp` onto `dest`, which must not exist or
/// be an empty directory (an [`Error::Io`] of kind `AlreadyExists` naming
/// `dest` otherwise). `tmp` and `dest` must be on one filesystem (build
/// `tmp` beside `dest`).
pub fn move_dir(tmp: &Path, dest: &Path) -> Result<()> {
    let io = |source| Error::Io {
        path: dest.to_path_buf(),
        source,
    };
    match std::fs::remove_dir(dest) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(_) => {
            return Err(io(std::io::Error::new(
                std::io::ErrorKind::AlreadyExists,
                "exists and is not an empty directory",
            )));
        }
    }
    std::fs::rename(tmp, dest).map_err(io)
}

/// Moves the finished directory `tmp` onto `dest`, replacing the directory
/// there, if any: the old one is first renamed aside (`old`, beside `dest`,
/// removed once the new one is in place), so `dest` is at every moment
/// either the old directory or the new one.
pub fn replace_dir(tmp: &Path, dest: &Path, old: &Path) -> Result<()> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| Error::Io { path, source }
    };
    if !dest.exists() {
        return std::fs::rename(tmp, dest).map_err(io(dest));
    }
    if old.exists() {
        std::fs::remove_dir_all(old).map_err(io(old))?;
    }
    std::fs::rename(dest, old).map_err(io(dest))?;
    std::fs::rename(tmp, dest).map_err(io(dest))?;
    std::fs::remove_dir_all(old).map_err(io(old))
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

    /// The temporary of `dest` made unusable (a directory in its place, which
    /// fails for root too, as a read-only directory would for a user).
    fn block_temporary(dest: &Path) -> PathBuf {
        let tmp = PendingFile::new(dest).unwrap().path().to_path_buf();
        std::fs::create_dir(&tmp).unwrap();
        tmp
    }

    #[test]
    fn write_errors_name_the_destination_not_the_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let dest = dir.path().join("out.bin");
        let tmp = block_temporary(&dest);
        let hidden = tmp.file_name().unwrap().to_string_lossy().into_owned();
        let e = write(&dest, b"x").unwrap_err().to_string();
        assert!(e.starts_with(&format!("{}: ", dest.display())), "{e}");
        assert!(!e.contains(&hidden), "{e}");
        assert!(!dest.exists());
        let p = PendingFile::new(&dest).unwrap();
        assert_eq!(p.path(), tmp);
        let e = p.create().unwrap_err().to_string();
        assert!(e.starts_with(&format!("{}: ", dest.display())), "{e}");
        assert!(!e.contains(&hidden), "{e}");
    }

    #[test]
    fn directories_move_into_place_or_replace_the_old_one() {
        let dir = tempfile::tempdir().unwrap();
        let (tmp, dest, old) = (
            dir.path().join(".d.tmp"),
            dir.path().join("d"),
            dir.path().join(".d.old"),
        );
        let build = |text: &[u8]| {
            std::fs::create_dir(&tmp).unwrap();
            std::fs::write(tmp.join("f"), text).unwrap();
        };
        build(b"1");
        move_dir(&tmp, &dest).unwrap();
        assert_eq!(std::fs::read(dest.join("f")).unwrap(), b"1");
        // A non-empty destination is never overwritten by `move_dir`.
        build(b"2");
        let e = move_dir(&tmp, &dest).unwrap_err().to_string();
        assert!(e.contains("not an empty directory"), "{e}");
        assert_eq!(std::fs::read(dest.join("f")).unwrap(), b"1");
        // `replace_dir` swaps it, leaving no trace of the old one.
        replace_dir(&tmp, &dest, &old).unwrap();
        assert_eq!(std::fs::read(dest.join("f")).unwrap(), b"2");
        assert!(!tmp.exists() && !old.exists());
        // An empty destination counts as absent.
        std::fs::remove_dir_all(&dest).unwrap();
        std::fs::create_dir(&dest).unwrap();
        build(b"3");
        move_dir(&tmp, &dest).unwrap();
        assert_eq!(std::fs::read(dest.join("f")).unwrap(), b"3");
    }
}
