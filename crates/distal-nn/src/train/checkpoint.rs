//! The checkpoint directory: layout, atomic writing, verified reading.
//!
//! A checkpoint is a directory holding
//! - [`MODEL_FILE`]: every var of the model's VarMap, frozen ones included;
//! - [`OPTIMIZER_FILE`]: AdamW's moments, `m.<var>` and `v.<var>`;
//! - [`EMA_FILE`]: the EMA shadow of the trainable vars (only with EMA);
//! - [`TRAINER_FILE`]: the config, the freeze prefixes, the step, the
//!   optimizer's step count, the data-order position, the noise RNG state,
//!   every loss so far, the distal version, and the byte size and SHA-256 of
//!   each tensor file.
//!
//! It is written into a hidden temporary directory beside its final name,
//! every file flushed to disk, and then renamed into place in one step; a
//! crash at any point leaves either the previous state or the complete new
//! checkpoint, never a mix. Reading checks every file's size and hash
//! against `trainer.json`, so files copied together from two checkpoints, or
//! truncated, are refused with an error naming the file.
//!
//! Under a checkpoint *root*, [`Trainer::run`](super::Trainer::run) names
//! them `step-00000100`, … and [`latest_checkpoint`] finds the newest.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::data::RngState;
use super::io::{sha256_hex, write_synced};
use super::{Result, TrainConfig, ckpt_err, io_err};

/// The model's weights (all vars).
pub const MODEL_FILE: &str = "model.safetensors";
/// AdamW's moments.
pub const OPTIMIZER_FILE: &str = "optimizer.safetensors";
/// The EMA weights of the trainable vars.
pub const EMA_FILE: &str = "ema.safetensors";
/// The trainer's state and the files' digests (written last).
pub const TRAINER_FILE: &str = "trainer.json";

const FORMAT: &str = "distal-trainer-checkpoint";
const FORMAT_VERSION: u32 = 1;
const STEP_PREFIX: &str = "step-";

/// Size and hash of one tensor file.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct FileDigest {
    pub bytes: u64,
    pub sha256: String,
}

/// The data order's place.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct DataCursor {
    pub epoch: u64,
    pub position: usize,
}

/// The content of `trainer.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct TrainerState {
    pub format: String,
    pub format_version: u32,
    pub distal_version: String,
    pub config: TrainConfig,
    pub freeze_prefixes: Vec<String>,
    pub dataset_len: usize,
    pub step: usize,
    pub optimizer_step: usize,
    pub data: DataCursor,
    pub noise_rng: RngState,
    pub trainable: Vec<String>,
    pub losses: Vec<f64>,
    pub files: BTreeMap<String, FileDigest>,
}

impl TrainerState {
    /// A state with the format fields filled in and no files yet.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        config: TrainConfig,
        freeze_prefixes: Vec<String>,
        dataset_len: usize,
        step: usize,
        optimizer_step: usize,
        data: DataCursor,
        noise_rng: RngState,
        trainable: Vec<String>,
        losses: Vec<f64>,
    ) -> Self {
        Self {
            format: FORMAT.into(),
            format_version: FORMAT_VERSION,
            distal_version: env!("CARGO_PKG_VERSION").into(),
            config,
            freeze_prefixes,
            dataset_len,
            step,
            optimizer_step,
            data,
            noise_rng,
            trainable,
            losses,
            files: BTreeMap::new(),
        }
    }
}

fn sync_dir(dir: &Path) -> Result<()> {
    // A directory fsync makes the renames durable (power loss); kill -9
    // needs only the rename itself.
    std::fs::File::open(dir)
        .and_then(|f| f.sync_all())
        .map_err(io_err(dir))
}

fn split_dir(dir: &Path) -> Result<(PathBuf, String)> {
    let name = dir
        .file_name()
        .ok_or_else(|| ckpt_err(dir, "path", "is not a directory name"))?
        .to_string_lossy()
        .into_owned();
    let parent = match dir.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    Ok((parent, name))
}

/// Writes a checkpoint directory at `dir` atomically: `files` (name, bytes)
/// and then `state` (with their digests) as `trainer.json`. An existing
/// checkpoint at `dir` is replaced.
pub(crate) fn write_checkpoint(
    dir: &Path,
    files: &[(&str, Vec<u8>)],
    mut state: TrainerState,
) -> Result<()> {
    let (parent, name) = split_dir(dir)?;
    std::fs::create_dir_all(&parent).map_err(io_err(&parent))?;
    let pid = std::process::id();
    let tmp = parent.join(format!(".{name}.tmp-{pid}"));
    // Errors here name the checkpoint, not its hidden temporary.
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(io_err(dir))?;
    }
    std::fs::create_dir(&tmp).map_err(io_err(dir))?;
    let result = (|| {
        for (fname, bytes) in files {
            write_synced(&tmp.join(fname), bytes)?;
            state.files.insert(
                (*fname).to_string(),
                FileDigest {
                    bytes: bytes.len() as u64,
                    sha256: sha256_hex(bytes),
                },
            );
        }
        let json = serde_json::to_vec_pretty(&state)
            .map_err(|e| ckpt_err(tmp.join(TRAINER_FILE), "json", e.to_string()))?;
        write_synced(&tmp.join(TRAINER_FILE), &json)?;
        sync_dir(&tmp)?;
        let old = parent.join(format!(".{name}.old-{pid}"));
        distal_core::atomic::replace_dir(&tmp, dir, &old)?;
        sync_dir(&parent)
    })();
    if result.is_err() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    result
}

/// A checkpoint read back: its state and its verified tensor files.
pub(crate) struct ReadCheckpoint {
    pub state: TrainerState,
    pub files: BTreeMap<String, (PathBuf, Vec<u8>)>,
}

/// Reads `dir/trainer.json` and every tensor file it lists, checking the
/// format, sizes and hashes.
pub(crate) fn read_checkpoint(dir: &Path) -> Result<ReadCheckpoint> {
    if !dir.is_dir() {
        return Err(ckpt_err(dir, "path", "is not a checkpoint directory"));
    }
    let json_path = dir.join(TRAINER_FILE);
    let json = std::fs::read(&json_path).map_err(io_err(&json_path))?;
    let state: TrainerState = serde_json::from_slice(&json)
        .map_err(|e| ckpt_err(&json_path, "json", format!("unreadable trainer state: {e}")))?;
    if state.format != FORMAT {
        return Err(ckpt_err(
            &json_path,
            "format",
            format!("is `{}`, expected `{FORMAT}`", state.format),
        ));
    }
    if state.format_version != FORMAT_VERSION {
        return Err(ckpt_err(
            &json_path,
            "format_version",
            format!(
                "is {}, this distal ({}) reads {FORMAT_VERSION}",
                state.format_version,
                env!("CARGO_PKG_VERSION")
            ),
        ));
    }
    let mut files = BTreeMap::new();
    for (fname, digest) in &state.files {
        let path = dir.join(fname);
        let bytes = std::fs::read(&path).map_err(io_err(&path))?;
        if bytes.len() as u64 != digest.bytes {
            return Err(ckpt_err(
                &path,
                "bytes",
                format!(
                    "is {} bytes, {TRAINER_FILE} says {} (truncated, or from another checkpoint)",
                    bytes.len(),
                    digest.bytes
                ),
            ));
        }
        if sha256_hex(&bytes) != digest.sha256 {
            return Err(ckpt_err(
                &path,
                "sha256",
                format!("does not match {TRAINER_FILE} (corrupt, or from another checkpoint)"),
            ));
        }
        files.insert(fname.clone(), (path, bytes));
    }
    Ok(ReadCheckpoint { state, files })
}

/// The name of the checkpoint for `step` under a root.
pub(crate) fn step_dir(root: &Path, step: usize) -> PathBuf {
    root.join(format!("{STEP_PREFIX}{step:08}"))
}

/// The complete checkpoints under `root` as (step, directory), oldest
/// first: directories named `step-<digits>` holding a `trainer.json`.
/// A missing root has none.
pub fn list_checkpoints(root: &Path) -> Result<Vec<(usize, PathBuf)>> {
    let rd = match std::fs::read_dir(root) {
        Ok(rd) => rd,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(io_err(root)(e)),
    };
    let mut out = Vec::new();
    for entry in rd {
        let entry = entry.map_err(io_err(root))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        let Some(digits) = name.strip_prefix(STEP_PREFIX) else {
            continue;
        };
        let Ok(step) = digits.parse::<usize>() else {
            continue;
        };
        let path = entry.path();
        if path.join(TRAINER_FILE).is_file() {
            out.push((step, path));
        }
    }
    out.sort();
    Ok(out)
}

/// The newest complete checkpoint under `root`, if any.
pub fn latest_checkpoint(root: &Path) -> Result<Option<PathBuf>> {
    Ok(list_checkpoints(root)?.pop().map(|(_, p)| p))
}

/// Removes all but the `keep` newest checkpoints under `root` (0 keeps
/// all), and leftovers of interrupted saves (hidden `.step-…` directories).
pub(crate) fn prune(root: &Path, keep: usize) -> Result<()> {
    if let Ok(rd) = std::fs::read_dir(root) {
        let pid = std::process::id();
        for entry in rd.flatten() {
            let name = entry.file_name().to_string_lossy().into_owned();
            let ours = name.ends_with(&format!("-{pid}"));
            if name.starts_with(&format!(".{STEP_PREFIX}")) && !ours {
                let _ = std::fs::remove_dir_all(entry.path());
            }
        }
    }
    if keep == 0 {
        return Ok(());
    }
    let all = list_checkpoints(root)?;
    let n = all.len().saturating_sub(keep);
    for (_, path) in &all[..n] {
        std::fs::remove_dir_all(path).map_err(io_err(path))?;
    }
    Ok(())
}
