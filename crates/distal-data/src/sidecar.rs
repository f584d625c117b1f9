//! distal's own per-episode sidecar: `meta/distal_episodes.jsonl`.
//!
//! LeRobot's format has no place for per-episode facts that are not
//! per-frame columns (whether the episode succeeded, which benchmark
//! variant it ran, the hidden physics parameters). distal keeps them in
//! one extra file, clearly its own, that LeRobot never opens (it only
//! reads `meta/info.json`, `meta/stats.json`, `meta/tasks.parquet`, and the
//! parquet files under `meta/episodes/` and `data/`):
//!
//! - path `meta/distal_episodes.jsonl`, UTF-8, one JSON object per line;
//! - line `i` (0-based) describes episode `i` and has `"episode_index": i`;
//! - it has one line per episode of the dataset; an episode recorded
//!   without extras has the line `{"episode_index": i}`;
//! - the other keys are the caller's (e.g. `"success": true`,
//!   `"variant": "push_block/camera/2"`, `"hidden": {"friction": 0.4}`);
//! - the file is absent when no episode had extras.

use std::path::Path;

use serde_json::Value as Json;

use crate::error::{Error, Result};

/// The sidecar's path inside a dataset.
pub const SIDECAR_PATH: &str = "meta/distal_episodes.jsonl";

pub(crate) fn sidecar_text(extras: &[Option<Json>]) -> String {
    let mut out = String::new();
    for (i, e) in extras.iter().enumerate() {
        let v = match e {
            Some(v) => v.clone(),
            None => serde_json::json!({ "episode_index": i }),
        };
        out.push_str(&v.to_string());
        out.push('\n');
    }
    out
}

/// The lines of JSONL `bytes` (from `path`, for errors) as JSON values with
/// their 1-based line numbers; blank lines are skipped.
pub(crate) fn parse_jsonl(bytes: &[u8], path: &Path) -> Result<Vec<(usize, Json)>> {
    let mut out = Vec::new();
    for (i, line) in bytes.split(|&b| b == b'\n').enumerate() {
        let line = std::str::from_utf8(line).map_err(|e| {
            Error::format(path, "", format!("line {} is not valid UTF-8 ({e})", i + 1))
        })?;
        if line.trim().is_empty() {
            continue;
        }
        let v: Json = serde_json::from_str(line).map_err(|e| Error::Json {
            path: path.to_path_buf(),
            line: Some(i + 1),
            source: e,
        })?;
        out.push((i + 1, v));
    }
    Ok(out)
}

pub(crate) fn parse_sidecar(text: &str, path: &Path, episodes: usize) -> Result<Vec<Json>> {
    let mut out = Vec::new();
    for (line, v) in parse_jsonl(text.as_bytes(), path)? {
        let i = line - 1;
        let ep = out.len();
        match v.get("episode_index").and_then(Json::as_u64) {
            Some(x) if x == ep as u64 => {}
            other => {
                return Err(Error::format(
                    path,
                    "episode_index",
                    format!(
                        "line {} has episode_index {}, expected {ep} (one line per episode, in order)",
                        i + 1,
                        other
                            .map(|x| x.to_string())
                            .unwrap_or_else(|| "missing".into())
                    ),
                ));
            }
        }
        out.push(v);
    }
    if out.len() != episodes {
        return Err(Error::format(
            path,
            "episode_index",
            format!(
                "has {} lines, the dataset has {episodes} episodes",
                out.len()
            ),
        ));
    }
    Ok(out)
}
