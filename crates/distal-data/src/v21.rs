//! Codebase v2.1 metadata (LeRobot <= 0.3): `meta/tasks.jsonl`,
//! `meta/episodes.jsonl`, `meta/episodes_stats.jsonl`; one data parquet
//! (`data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet`)
//! and, per camera, one mp4
//! (`videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4`)
//! per episode. Read into the same [`Episode`] model as v3.0: an episode's
//! `data_chunk_index`/`data_file_index` are its episode chunk and index,
//! its video spans start at 0 in its own files.

use std::collections::BTreeMap;
use std::path::Path;

use serde_json::Value as Json;

use crate::episode::{Episode, EpisodeFields, VideoSpan};
use crate::error::{Error, Result};
use crate::feature::Dtype;
use crate::info::{EPISODES_JSONL_PATH, EPISODES_STATS_JSONL_PATH, Info, TASKS_JSONL_PATH};
use crate::stats::parse_stats_json;

/// The lines of a JSONL file as JSON values (1-based line numbers in
/// errors; blank lines skipped). `what` names the file when missing.
fn read_jsonl(path: &Path, what: &'static str) -> Result<Vec<(usize, Json)>> {
    let bytes = std::fs::read(path).map_err(|e| Error::open(path, what, e))?;
    crate::sidecar::parse_jsonl(&bytes, path)
}

fn get_usize(v: &Json, key: &str, path: &Path, line: usize) -> Result<usize> {
    v.get(key)
        .and_then(Json::as_u64)
        .map(|x| x as usize)
        .ok_or_else(|| {
            Error::format(
                path,
                key,
                format!(
                    "line {line}: expected a non-negative integer, got {}",
                    v.get(key).map(Json::to_string).unwrap_or("nothing".into())
                ),
            )
        })
}

/// `meta/tasks.jsonl`: `{"task_index": i, "task": "…"}` per line, in
/// `task_index` order. A non-UTF-8 task fails naming the line.
pub(crate) fn read_tasks(root: &Path) -> Result<Vec<String>> {
    let path = root.join(TASKS_JSONL_PATH);
    let mut tasks = Vec::new();
    let lines = read_jsonl(&path, "task table (meta/tasks.jsonl)").map_err(|e| match e {
        Error::Format { path, message, .. } => Error::Format {
            path,
            field: "task".into(),
            message,
        },
        e => e,
    })?;
    for (line, v) in lines {
        let idx = get_usize(&v, "task_index", &path, line)?;
        if idx != tasks.len() {
            return Err(Error::format(
                &path,
                "task_index",
                format!(
                    "line {line} has task_index {idx}, expected {} (tasks are stored in order)",
                    tasks.len()
                ),
            ));
        }
        let t = v.get("task").and_then(Json::as_str).ok_or_else(|| {
            Error::format(&path, "task", format!("line {line}: expected a string"))
        })?;
        tasks.push(t.to_string());
    }
    Ok(tasks)
}

/// `meta/episodes.jsonl` (+ `meta/episodes_stats.jsonl` when present)
/// as [`Episode`]s with global frame ranges. Also returns each episode's
/// other keys (e.g. a `success` field), by episode.
pub(crate) fn read_episodes(
    root: &Path,
    info: &Info,
    tasks: &[String],
) -> Result<(Vec<Episode>, EpisodeFields)> {
    let path = root.join(EPISODES_JSONL_PATH);
    let mut episodes: Vec<Episode> = Vec::new();
    let mut extra = Vec::new();
    let videos: Vec<&str> = info
        .features
        .iter()
        .filter(|f| f.dtype == Dtype::Video)
        .map(|f| f.name.as_str())
        .collect();
    for (line, v) in read_jsonl(&path, "episode table (meta/episodes.jsonl)")? {
        let row = episodes.len();
        let ep = get_usize(&v, "episode_index", &path, line)?;
        if ep != row {
            return Err(Error::format(
                &path,
                "episode_index",
                format!(
                    "line {line} has episode_index {ep}, expected {row} (episodes are stored in order)"
                ),
            ));
        }
        let length = get_usize(&v, "length", &path, line)?;
        let ep_tasks: Vec<String> = match v.get("tasks") {
            Some(Json::Array(a)) => a
                .iter()
                .map(|t| {
                    t.as_str().map(str::to_string).ok_or_else(|| {
                        Error::format(&path, "tasks", format!("line {line}: expected strings"))
                    })
                })
                .collect::<Result<_>>()?,
            _ => {
                return Err(Error::format(
                    &path,
                    "tasks",
                    format!("line {line}: expected a list of task strings"),
                ));
            }
        };
        if let Some(t) = ep_tasks.iter().find(|t| !tasks.contains(t)) {
            return Err(Error::format(
                &path,
                "tasks",
                format!("line {line}: task {t:?} is not in meta/tasks.jsonl"),
            ));
        }
        let from = episodes.last().map_or(0, |e| e.dataset_to_index);
        let chunk = ep / info.chunks_size;
        let duration = length as f64 / f64::from(info.fps);
        let mut rest = v.as_object().cloned().unwrap_or_default();
        for k in ["episode_index", "length", "tasks"] {
            rest.remove(k);
        }
        extra.push(rest);
        episodes.push(Episode {
            episode_index: ep,
            tasks: ep_tasks,
            length,
            data_chunk_index: chunk,
            data_file_index: ep,
            dataset_from_index: from,
            dataset_to_index: from + length,
            videos: videos
                .iter()
                .map(|k| {
                    (
                        k.to_string(),
                        VideoSpan {
                            chunk_index: chunk,
                            file_index: ep,
                            from_timestamp: 0.0,
                            to_timestamp: duration,
                        },
                    )
                })
                .collect(),
            stats: BTreeMap::new(),
        });
    }
    if episodes.is_empty() {
        return Err(Error::format(&path, "episode_index", "no episodes"));
    }

    let spath = root.join(EPISODES_STATS_JSONL_PATH);
    if spath.is_file() {
        for (line, v) in read_jsonl(&spath, "episode stats (meta/episodes_stats.jsonl)")? {
            let ep = get_usize(&v, "episode_index", &spath, line)?;
            let Some(e) = episodes.get_mut(ep) else {
                return Err(Error::format(
                    &spath,
                    "episode_index",
                    format!(
                        "line {line}: episode {ep}, but meta/episodes.jsonl has {}",
                        extra.len()
                    ),
                ));
            };
            let st = v
                .get("stats")
                .ok_or_else(|| Error::format(&spath, "stats", format!("line {line}: missing")))?;
            e.stats = parse_stats_json(st).map_err(|(f, m)| {
                Error::format(&spath, format!("stats.{f}"), format!("line {line}: {m}"))
            })?;
        }
    }
    Ok((episodes, extra))
}
