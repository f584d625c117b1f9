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

use std::path::{Path, PathBuf};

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

/// A run directory.
pub struct RunDir {
    root: PathBuf,
    resume: bool,
}

impl RunDir {
    /// Opens `root`. Without `resume`, `root` must not hold an earlier run.
    pub fn open(root: &Path, resume: bool) -> Result<Self> {
        if root.exists() && !resume {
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
        std::fs::create_dir_all(root)
            .with_context(|| format!("cannot create {}", root.display()))?;
        Ok(Self {
            root: root.to_path_buf(),
            resume,
        })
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
        assert!(
            RunDir::open(&root, false).is_err(),
            "an earlier run is kept"
        );
        let run = RunDir::open(&root, true).unwrap();
        assert_eq!(run.cached("s", &key).unwrap().seconds, 0.5);
        assert!(run.cached("s", &StageKey::new("s", &2, &[])).is_none());
    }
}
