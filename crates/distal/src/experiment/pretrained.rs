//! Pretrained base policies: the `base` stage's result saved as an
//! artifact, shipped under the crate's `assets/base/<name>/`, and loaded by
//! `distal experiment` instead of training when it was made from the same
//! configuration and the same demonstrations.
//!
//! An artifact directory holds the base stage's files (`policy.safetensors`,
//! `policy.json`, `tokenizer.json`, `train.json`, with the loss curve) and
//! `manifest.json` ([`BaseManifest`]): the base stage's key (which hashes
//! the policy, prompt length, behaviour cloning, perception and
//! observation settings and, through the demonstrations' key, the seed,
//! tasks, image size and demonstration counts), the SHA-256 of the
//! demonstration dataset it was trained on, the settings in clear, the
//! steps, wall time and machine, and the code commit.
//!
//! `base_artifact` in the configuration chooses: `"auto"` (the default)
//! loads the shipped artifact whose key and demonstration hash both match
//! and trains otherwise; `"none"` always trains; a directory loads that
//! artifact and fails, naming what differs, if it does not match.
//! `distal experiment pretrain --out DIR` makes one.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::manifest::StageKey;
use super::outputs::TrainSummary;
use crate::json::{read_json, write_json};

/// The manifest's format version.
pub const FORMAT: u32 = 1;

/// The files of an artifact besides its manifest (the base stage's).
pub const FILES: [&str; 4] = [
    "policy.safetensors",
    "policy.json",
    "tokenizer.json",
    "train.json",
];

/// What an artifact records about itself.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BaseManifest {
    /// [`FORMAT`].
    pub format: u32,
    /// The key of the base stage it is the result of.
    pub stage_key: StageKey,
    /// SHA-256 of the demonstration dataset's files ([`demo_set_hash`]).
    pub demo_set_sha256: String,
    /// The preset it was made from.
    pub preset: String,
    /// The settings the key hashes, in clear (for people; the key decides).
    pub config: serde_json::Value,
    /// Optimiser steps of behaviour cloning.
    pub steps: usize,
    /// Frames trained on.
    pub frames: usize,
    /// Wall-clock seconds of the base stage.
    pub seconds: f64,
    /// Mean loss of the first and the last 10% of steps.
    pub loss: [f64; 2],
    /// The machine and thread count it was trained on.
    pub machine: String,
    /// `git rev-parse HEAD` of the code that trained it, if known.
    pub git_commit: Option<String>,
    /// The distal version that trained it.
    pub distal_version: String,
}

/// The directory shipped artifacts are looked up in: `$DISTAL_ASSETS/base`
/// if set, else the crate's own `assets/base`.
pub fn assets_dir() -> PathBuf {
    match std::env::var_os("DISTAL_ASSETS") {
        Some(d) => PathBuf::from(d).join("base"),
        None => Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/base"),
    }
}

/// SHA-256 over the files of a dataset directory (relative paths and
/// contents, in path order): the identity of the demonstrations a base was
/// trained on.
pub fn demo_set_hash(data: &Path) -> Result<String> {
    let mut files = Vec::new();
    let mut stack = vec![data.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).with_context(|| format!("reading {}", d.display()))? {
            let p = e?.path();
            if p.is_dir() {
                stack.push(p);
            } else {
                files.push(p);
            }
        }
    }
    files.sort();
    let mut h = Sha256::new();
    for f in &files {
        let rel = f.strip_prefix(data).unwrap_or(f);
        h.update(rel.to_string_lossy().as_bytes());
        h.update([0]);
        h.update(std::fs::read(f).with_context(|| format!("reading {}", f.display()))?);
        h.update([0]);
    }
    Ok(h.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

/// Reads the manifest of the artifact `dir` and checks its files exist.
pub fn read(dir: &Path) -> Result<BaseManifest> {
    let path = dir.join("manifest.json");
    let m: BaseManifest = read_json(&path)?;
    if m.format != FORMAT {
        bail!(
            "{}: format {} is not this distal's {FORMAT}",
            path.display(),
            m.format
        );
    }
    for f in FILES {
        if !dir.join(f).is_file() {
            bail!("pretrained base {}: `{f}` is missing", dir.display());
        }
    }
    Ok(m)
}

/// Why the artifact `m` is not the result of the base stage `key` on the
/// demonstrations `demo_hash`, or None when it is.
pub fn mismatch(m: &BaseManifest, key: &StageKey, demo_hash: &str) -> Option<String> {
    if &m.stage_key != key {
        return Some(format!(
            "it was trained with other settings (base stage key {} against this run's {}; its manifest lists them)",
            short(&m.stage_key.0),
            short(&key.0)
        ));
    }
    if m.demo_set_sha256 != demo_hash {
        return Some(format!(
            "it was trained on other demonstrations (SHA-256 {} against this run's {})",
            short(&m.demo_set_sha256),
            short(demo_hash)
        ));
    }
    None
}

fn short(hex: &str) -> &str {
    &hex[..hex.len().min(12)]
}

/// The artifact `base_artifact` selects for the base stage `key` on the
/// demonstrations `demo_hash` (see the module docs), with a line for the
/// log saying why when there is none.
pub fn select(
    base_artifact: &str,
    key: &StageKey,
    demo_hash: &str,
) -> Result<(Option<(PathBuf, BaseManifest)>, String)> {
    match base_artifact {
        "none" => Ok((None, "base_artifact = \"none\"".into())),
        "auto" => {
            let root = assets_dir();
            let Ok(entries) = std::fs::read_dir(&root) else {
                return Ok((None, format!("no pretrained bases in {}", root.display())));
            };
            let mut dirs: Vec<PathBuf> = entries
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.join("manifest.json").is_file())
                .collect();
            dirs.sort();
            let mut why = Vec::new();
            for d in dirs {
                let m = read(&d)?;
                match mismatch(&m, key, demo_hash) {
                    None => return Ok((Some((d, m)), String::new())),
                    Some(w) => why.push(format!("{}: {w}", d.display())),
                }
            }
            if why.is_empty() {
                Ok((None, format!("no pretrained bases in {}", root.display())))
            } else {
                Ok((
                    None,
                    format!("no pretrained base matches ({})", why.join("; ")),
                ))
            }
        }
        path => {
            let d = PathBuf::from(path);
            let m = read(&d).with_context(|| format!("config `base_artifact` = {path:?}"))?;
            if let Some(w) = mismatch(&m, key, demo_hash) {
                bail!(
                    "config `base_artifact`: the pretrained base {path} does not fit this run: {w}"
                );
            }
            Ok((Some((d, m)), String::new()))
        }
    }
}

/// The file a base stage loaded from an artifact keeps its manifest in.
pub const LOADED: &str = "pretrained.json";

/// Copies the artifact `dir`'s files into the base stage's directory, and
/// its manifest as [`LOADED`] (the report names the artifact).
pub fn install(dir: &Path, work: &Path) -> Result<()> {
    copy_files(dir, work)?;
    let m = dir.join("manifest.json");
    std::fs::copy(&m, work.join(LOADED))
        .with_context(|| format!("copying {} into {}", m.display(), work.display()))?;
    Ok(())
}

/// The manifest of the artifact a finished base stage `base_dir` was
/// loaded from, or None when it was trained.
pub fn loaded(base_dir: &Path) -> Result<Option<BaseManifest>> {
    let p = base_dir.join(LOADED);
    if p.is_file() {
        Ok(Some(read_json(&p)?))
    } else {
        Ok(None)
    }
}

/// Copies [`FILES`] from `dir` into `work`.
fn copy_files(dir: &Path, work: &Path) -> Result<()> {
    for f in FILES {
        std::fs::copy(dir.join(f), work.join(f)).with_context(|| {
            format!("copying {} into {}", dir.join(f).display(), work.display())
        })?;
    }
    Ok(())
}

/// Writes the artifact of the finished base stage `base_dir` to `out`
/// (through `<out>.partial`, then renamed: `out` is complete or absent).
pub fn export(base_dir: &Path, manifest: &BaseManifest, out: &Path) -> Result<()> {
    let name = out
        .file_name()
        .with_context(|| format!("{} has no directory name", out.display()))?;
    let partial = out.with_file_name(format!("{}.partial", name.to_string_lossy()));
    if partial.exists() {
        std::fs::remove_dir_all(&partial)
            .with_context(|| format!("removing {}", partial.display()))?;
    }
    std::fs::create_dir_all(&partial).with_context(|| format!("creating {}", partial.display()))?;
    copy_files(base_dir, &partial)?;
    write_json(&partial.join("manifest.json"), manifest)?;
    if out.exists() {
        std::fs::remove_dir_all(out).with_context(|| format!("replacing {}", out.display()))?;
    }
    std::fs::rename(&partial, out)
        .with_context(|| format!("moving {} to {}", partial.display(), out.display()))?;
    Ok(())
}

/// The manifest of the base stage `base_dir` (key `key`, demonstrations
/// `demo_hash`, settings `config`) as trained by this process.
pub fn manifest_of(
    base_dir: &Path,
    key: &StageKey,
    demo_hash: &str,
    preset: &str,
    config: serde_json::Value,
    seconds: f64,
) -> Result<BaseManifest> {
    let t: TrainSummary = read_json(&base_dir.join("train.json"))?;
    Ok(BaseManifest {
        format: FORMAT,
        stage_key: key.clone(),
        demo_set_sha256: demo_hash.into(),
        preset: preset.into(),
        config,
        steps: t.steps,
        frames: t.frames,
        seconds,
        loss: [t.loss_start, t.loss_end],
        machine: machine(),
        git_commit: super::report::git_commit(),
        distal_version: env!("CARGO_PKG_VERSION").into(),
    })
}

/// The CPU model and the thread count, for the manifest.
fn machine() -> String {
    let cpu = distal_core::knn::cpu_model().unwrap_or_else(|| std::env::consts::ARCH.to_string());
    format!("{cpu}, {} thread(s)", rayon::current_num_threads())
}
