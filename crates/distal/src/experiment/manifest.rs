//! Stage directories with manifests, so that `--resume` redoes only what
//! changed.
//!
//! Every stage writes into `<run>/<stage>.partial/` and, once everything is
//! written, adds `manifest.json` and moves the directory to `<run>/<stage>/`
//! (an older result is swapped out through `<run>/<stage>.old/`, see
//! [`distal_core::atomic::replace_dir`]). A stage directory therefore
//! either is complete or does not exist. The manifest's `key` hashes the stage's configuration and the
//! keys of the stages it read, so a changed knob upstream changes every key
//! downstream.
//!
//! One run at a time: [`RunDir::open`] first takes [`RunLock`], an
//! exclusive OS lock on `<run>/.distal.lock`, and the run holds it until
//! its outputs are dropped (the report is written under it). A second run
//! on the same directory fails at once, naming the lock and the holder's
//! pid; the lock dies with its process, so a killed run never blocks a
//! `--resume`.

use std::fs::{File, OpenOptions, TryLockError};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// The identity of a stage's result: a hash of what produced it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct StageKey(pub String);

impl StageKey {
    /// The key of stage `name` run with `config` on the results `inputs`.
    pub fn new(name: &str, config: &impl Serialize, inputs: &[&StageKey]) -> Self {
        let mut h = Sha256::new();
        h.update(name.as_bytes());
        h.update([0]);
        h.update(serde_json::to_vec(config).expect("stage configs serialise"));
        for k in inputs {
            h.update([0]);
            h.update(k.0.as_bytes());
        }
        h.update(env!("CARGO_PKG_VERSION").as_bytes());
        let hex: String = h.finalize().iter().map(|b| format!("{b:02x}")).collect();
        Self(hex)
    }
}

/// What a finished stage records about itself.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// Stage name.
    pub stage: String,
    /// Its key.
    pub key: StageKey,
    /// Wall-clock seconds it took.
    pub seconds: f64,
    /// The distal version that wrote it.
    pub version: String,
}

/// The lock file of a run directory.
pub const LOCK_FILE: &str = ".distal.lock";

/// The exclusive lock on a run directory: `<run>/.distal.lock`, locked with
/// the OS's advisory lock (`flock` on Unix, `LockFileEx` on Windows; std's
/// `File::try_lock`) and holding the holder's pid. It is released when
/// dropped, and by the OS when the process ends however it ends (a `kill
/// -9` included); the file itself stays.
#[derive(Debug)]
pub struct RunLock {
    path: PathBuf,
    _file: File,
}

impl RunLock {
    /// Takes the lock of the run directory `root` (created if missing), or
    /// fails at once if another process (or another open run in this one)
    /// holds it, naming the lock file and the holder's pid.
    pub fn acquire(root: &Path) -> Result<Self> {
        std::fs::create_dir_all(root)
            .with_context(|| format!("cannot create {}", root.display()))?;
        let path = root.join(LOCK_FILE);
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .with_context(|| format!("{}: cannot open the run lock", path.display()))?;
        match file.try_lock() {
            Ok(()) => {}
            Err(TryLockError::WouldBlock) => {
                let mut text = String::new();
                let holder = match file
                    .read_to_string(&mut text)
                    .ok()
                    .and(text.trim().parse::<u32>().ok())
                {
                    Some(pid) => format!("pid {pid}"),
                    None => "a process whose pid is not recorded yet".to_string(),
                };
                bail!(
                    "{}: the run directory {} is locked by another distal experiment ({holder}); \
                     wait for it to finish, or choose another --out",
                    path.display(),
                    root.display()
                );
            }
            Err(TryLockError::Error(e)) => {
                return Err(e).with_context(|| format!("{}: cannot lock", path.display()));
            }
        }
        // The holder's pid, for the error of a second run.
        let record = |f: &mut File| -> std::io::Result<()> {
            f.set_len(0)?;
            f.write_all(format!("{}\n", std::process::id()).as_bytes())?;
            f.flush()
        };
        record(&mut file).with_context(|| format!("{}: cannot write", path.display()))?;
        Ok(Self { path, _file: file })
    }

    /// The lock file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// A run directory, locked (see [`RunLock`]) while it is open.
pub struct RunDir {
    root: PathBuf,
    resume: bool,
    lock: Arc<RunLock>,
}

impl RunDir {
    /// Locks `root` (creating it), before anything in it is read or
    /// written. Without `resume`, `root` must not hold an earlier run.
    pub fn open(root: &Path, resume: bool) -> Result<Self> {
        let lock = Arc::new(RunLock::acquire(root)?);
        if !resume {
            let earlier = std::fs::read_dir(root)
                .with_context(|| format!("cannot read {}", root.display()))?
                .filter_map(|e| e.ok())
                .any(|e| e.path().join("manifest.json").is_file());
            if earlier {
                bail!(
                    "{} holds an earlier run: pass --resume to reuse its finished stages, or choose another --out",
                    root.display()
                );
            }
        }
        Ok(Self {
            root: root.to_path_buf(),
            resume,
            lock,
        })
    }

    /// The run's lock (shared with whatever must outlive this value and
    /// still write into the run, such as its outputs and their report).
    pub fn lock(&self) -> Arc<RunLock> {
        self.lock.clone()
    }

    /// The run's root.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The finished directory of `stage`.
    pub fn dir(&self, stage: &str) -> PathBuf {
        self.root.join(stage)
    }

    /// The manifest of `stage` when resuming and its key is `key`.
    pub fn cached(&self, stage: &str, key: &StageKey) -> Option<Manifest> {
        if !self.resume {
            return None;
        }
        let text = std::fs::read_to_string(self.dir(stage).join("manifest.json")).ok()?;
        let m: Manifest = serde_json::from_str(&text).ok()?;
        (m.key == *key && m.stage == stage).then_some(m)
    }

    /// A fresh, empty work directory for `stage`.
    pub fn begin(&self, stage: &str) -> Result<PathBuf> {
        let work = self.root.join(format!("{stage}.partial"));
        if work.exists() {
            std::fs::remove_dir_all(&work)
                .with_context(|| format!("cannot clear {}", work.display()))?;
        }
        std::fs::create_dir_all(&work)
            .with_context(|| format!("cannot create {}", work.display()))?;
        Ok(work)
    }

    /// Seals the work directory of `stage` with its manifest and moves it
    /// into place (replacing an older result).
    pub fn finish(&self, stage: &str, key: &StageKey, seconds: f64) -> Result<Manifest> {
        let work = self.root.join(format!("{stage}.partial"));
        let m = Manifest {
            stage: stage.to_string(),
            key: key.clone(),
            seconds,
            version: env!("CARGO_PKG_VERSION").to_string(),
        };
        distal_core::atomic::write(
            &work.join("manifest.json"),
            serde_json::to_string_pretty(&m)?.as_bytes(),
        )?;
        let dest = self.dir(stage);
        let old = self.root.join(format!("{stage}.old"));
        distal_core::atomic::replace_dir(&work, &dest, &old)
            .with_context(|| format!("cannot move {} into place", work.display()))?;
        Ok(m)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_follow_config_and_inputs() {
        let a = StageKey::new("s", &1, &[]);
        assert_eq!(a, StageKey::new("s", &1, &[]));
        assert_ne!(a, StageKey::new("s", &2, &[]));
        assert_ne!(a, StageKey::new("t", &1, &[]));
        assert_ne!(StageKey::new("s", &1, &[&a]), a);
    }

    #[test]
    fn stages_are_sealed_and_resumed_by_key() {
        let tmp = tempfile::tempdir().unwrap();
        let root = tmp.path().join("run");
        let run = RunDir::open(&root, false).unwrap();
        let key = StageKey::new("s", &1, &[]);
        let work = run.begin("s").unwrap();
        std::fs::write(work.join("x"), b"1").unwrap();
        assert!(!run.dir("s").exists(), "no result before finish");
        run.finish("s", &key, 0.5).unwrap();
        assert!(run.dir("s").join("x").is_file());
        assert!(run.cached("s", &key).is_none(), "not resuming");
        // While it is open, no second run opens the directory.
        let e = RunDir::open(&root, true).err().unwrap().to_string();
        assert!(e.contains(LOCK_FILE), "{e}");
        assert!(e.contains(&format!("pid {}", std::process::id())), "{e}");
        drop(run);
        let e = RunDir::open(&root, false).err().unwrap().to_string();
        assert!(
            e.contains("holds an earlier run"),
            "an earlier run is kept: {e}"
        );
        let run = RunDir::open(&root, true).unwrap();
        assert_eq!(run.cached("s", &key).unwrap().seconds, 0.5);
        assert!(run.cached("s", &StageKey::new("s", &2, &[])).is_none());
    }
}
