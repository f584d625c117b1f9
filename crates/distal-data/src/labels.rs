//! Per-episode success labels and variant names.
//!
//! Success comes from the first of these that exists:
//!
//! 1. a per-frame column `next.success`, else `success` (bool, or a
//!    number: non-zero is true); an episode succeeded when any of its
//!    frames is true (LeRobot's gym recorders set it on the frame the task
//!    is solved, usually the last);
//! 2. an episode-level field `success` (or `next.success`): a column of the
//!    v3.0 episode metadata, a key of v2.1's `meta/episodes.jsonl`, or a
//!    key of distal's `meta/distal_episodes.jsonl`;
//! 3. a mapping file given by the caller (`--success-file`): JSON, either
//!    `{"<episode_index>": bool, …}`, a list of bools in episode order, or
//!    a list of `{"episode_index": i, "success": bool}`; or CSV with a
//!    header naming `episode_index` and `success` columns (`true`/`false`,
//!    `1`/`0`).
//!
//! With none of them the error lists everything that was looked for.
//! Every source must give a label to every episode.
//!
//! Variants (perturbation kinds): `meta/variant_names.json`, as the DistAL
//! authors write it: `{"<episode_index>": "<variant name>", …}`.

use std::collections::BTreeMap;
use std::path::Path;

use serde_json::Value as Json;

use crate::error::{Error, Result};
use crate::feature::Dtype;
use crate::reader::Dataset;
use crate::sidecar::SIDECAR_PATH;
use crate::value::Column;

/// The variant sidecar's path inside a dataset.
pub const VARIANT_NAMES_PATH: &str = "meta/variant_names.json";

/// Success per episode and where it came from.
#[derive(Clone, Debug, PartialEq)]
pub struct SuccessLabels {
    /// By episode index.
    pub success: Vec<bool>,
    /// Human-readable source, e.g. "column `next.success`".
    pub source: String,
}

fn json_bool(v: &Json) -> Option<bool> {
    match v {
        Json::Bool(b) => Some(*b),
        Json::Number(n) => n.as_f64().map(|x| x != 0.0),
        Json::String(s) => parse_bool(s),
        _ => None,
    }
}

fn parse_bool(s: &str) -> Option<bool> {
    match s.trim().to_ascii_lowercase().as_str() {
        "true" | "1" | "yes" | "success" => Some(true),
        "false" | "0" | "no" | "failure" => Some(false),
        _ => None,
    }
}

impl Dataset {
    /// Success per episode, from the first source that exists (see
    /// [`crate::labels`]); `mapping` is the caller's JSON/CSV file.
    pub fn success_labels(&self, mapping: Option<&Path>) -> Result<SuccessLabels> {
        // 1. per-frame columns
        for name in ["next.success", "success"] {
            let Some(f) = self.feature(name) else {
                continue;
            };
            if !matches!(
                f.dtype,
                Dtype::Bool | Dtype::Float32 | Dtype::Float64 | Dtype::Int64
            ) || f.num_values() != 1
            {
                return Err(Error::format(
                    self.root().join(crate::info::INFO_PATH),
                    format!("features.{name}"),
                    format!(
                        "is {} {:?}; a success column is a scalar bool or number",
                        f.dtype, f.shape
                    ),
                ));
            }
            let fr = self.read_frames(0..self.num_frames(), Some(&[name]))?;
            let col = fr.column(name).expect("requested");
            let truth: Vec<bool> = match col {
                Column::Bool { data, .. } => data.clone(),
                Column::Float32 { data, .. } => data.iter().map(|&x| x != 0.0).collect(),
                Column::Float64 { data, .. } => data.iter().map(|&x| x != 0.0).collect(),
                Column::Int64 { data, .. } => data.iter().map(|&x| x != 0).collect(),
                _ => unreachable!("checked dtype"),
            };
            let success = self
                .episodes()
                .iter()
                .map(|e| truth[e.frames()].iter().any(|&b| b))
                .collect();
            return Ok(SuccessLabels {
                success,
                source: format!("column `{name}`"),
            });
        }
        // 2. episode-level fields
        let meta = if self.info().is_v21() {
            "meta/episodes.jsonl"
        } else {
            "meta/episodes"
        };
        for name in ["success", "next.success"] {
            if self.episode_fields(0).is_some_and(|m| m.contains_key(name)) {
                let mut out = Vec::with_capacity(self.num_episodes());
                for e in 0..self.num_episodes() {
                    let v = self.episode_fields(e).and_then(|m| m.get(name));
                    out.push(v.and_then(json_bool).ok_or_else(|| {
                        Error::format(
                            self.root().join(meta),
                            name,
                            format!(
                                "episode {e}: expected a bool, got {}",
                                v.map(Json::to_string).unwrap_or("nothing".into())
                            ),
                        )
                    })?);
                }
                return Ok(SuccessLabels {
                    success: out,
                    source: format!("episode metadata field `{name}` ({meta})"),
                });
            }
        }
        if self
            .episode_extra(0)
            .is_some_and(|v| v.get("success").is_some())
        {
            let mut out = Vec::with_capacity(self.num_episodes());
            for e in 0..self.num_episodes() {
                let v = self.episode_extra(e).and_then(|m| m.get("success"));
                out.push(v.and_then(json_bool).ok_or_else(|| {
                    Error::format(
                        self.root().join(SIDECAR_PATH),
                        "success",
                        format!(
                            "line {}: expected a bool, got {}",
                            e + 1,
                            v.map(Json::to_string).unwrap_or("nothing".into())
                        ),
                    )
                })?);
            }
            return Ok(SuccessLabels {
                success: out,
                source: format!("episode field `success` ({SIDECAR_PATH})"),
            });
        }
        // 3. the caller's mapping
        if let Some(path) = mapping {
            let success = read_mapping(path, self.num_episodes())?;
            return Ok(SuccessLabels {
                success,
                source: format!("mapping file {}", path.display()),
            });
        }
        Err(Error::format(
            self.root(),
            "success",
            format!(
                "no success labels: looked for a `next.success` or `success` column \
                 (meta/info.json features), a `success` or `next.success` episode field \
                 ({meta}), a `success` key in {SIDECAR_PATH}, and no mapping file \
                 (--success-file, JSON or CSV) was given"
            ),
        ))
    }

    /// `meta/variant_names.json` by episode, if the dataset has it
    /// (episodes it does not name get `None`).
    pub fn variant_names(&self) -> Result<Option<Vec<Option<String>>>> {
        let path = self.root().join(VARIANT_NAMES_PATH);
        let text = match std::fs::read(&path) {
            Ok(b) => {
                String::from_utf8(b).map_err(|_| Error::format(&path, "", "is not valid UTF-8"))?
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(Error::io(&path, e)),
        };
        let v: BTreeMap<String, Json> = serde_json::from_str(&text).map_err(|e| Error::Json {
            path: path.clone(),
            line: None,
            source: e,
        })?;
        let mut out = vec![None; self.num_episodes()];
        for (k, name) in v {
            let e: usize = k.parse().map_err(|_| {
                Error::format(&path, &k, "keys are episode indices (\"0\", \"1\", …)")
            })?;
            let slot = out.get_mut(e).ok_or_else(|| {
                Error::format(
                    &path,
                    &k,
                    format!("episode {e}, but the dataset has {}", self.num_episodes()),
                )
            })?;
            *slot = Some(
                name.as_str()
                    .ok_or_else(|| Error::format(&path, &k, "expected a string"))?
                    .to_string(),
            );
        }
        Ok(Some(out))
    }
}

/// A JSON or CSV success mapping (see the module docs).
pub fn read_mapping(path: &Path, episodes: usize) -> Result<Vec<bool>> {
    let bytes = std::fs::read(path).map_err(|e| Error::open(path, "success mapping file", e))?;
    let text =
        String::from_utf8(bytes).map_err(|_| Error::format(path, "", "is not valid UTF-8"))?;
    let mut got: Vec<Option<bool>> = vec![None; episodes];
    let mut set = |e: usize, b: Option<bool>, what: &str| -> Result<()> {
        let b =
            b.ok_or_else(|| Error::format(path, "success", format!("{what}: expected a bool")))?;
        let slot = got.get_mut(e).ok_or_else(|| {
            Error::format(
                path,
                "episode_index",
                format!("{what}: episode {e}, but the dataset has {episodes}"),
            )
        })?;
        *slot = Some(b);
        Ok(())
    };
    let is_json =
        path.extension().is_some_and(|x| x == "json") || text.trim_start().starts_with(['{', '[']);
    if is_json {
        let v: Json = serde_json::from_str(&text).map_err(|e| Error::Json {
            path: path.to_path_buf(),
            line: None,
            source: e,
        })?;
        match v {
            Json::Object(m) => {
                for (k, b) in m {
                    let e: usize = k.parse().map_err(|_| {
                        Error::format(path, &k, "keys are episode indices (\"0\", \"1\", …)")
                    })?;
                    set(e, json_bool(&b), &format!("key {k:?}"))?;
                }
            }
            Json::Array(a) => {
                for (i, x) in a.iter().enumerate() {
                    match x {
                        Json::Object(o) => {
                            let e =
                                o.get("episode_index")
                                    .and_then(Json::as_u64)
                                    .ok_or_else(|| {
                                        Error::format(
                                            path,
                                            "episode_index",
                                            format!("item {i}: missing"),
                                        )
                                    })?;
                            set(
                                e as usize,
                                o.get("success").and_then(json_bool),
                                &format!("item {i}"),
                            )?;
                        }
                        x => set(i, json_bool(x), &format!("item {i}"))?,
                    }
                }
            }
            _ => return Err(Error::format(path, "", "expected a JSON object or list")),
        }
    } else {
        let mut lines = text
            .lines()
            .enumerate()
            .filter(|(_, l)| !l.trim().is_empty());
        let (_, header) = lines
            .next()
            .ok_or_else(|| Error::format(path, "", "empty CSV"))?;
        let cols: Vec<&str> = header.split(',').map(str::trim).collect();
        let find = |n: &str| {
            cols.iter()
                .position(|c| *c == n)
                .ok_or_else(|| Error::format(path, n, "CSV header lacks this column"))
        };
        let (ie, is) = (find("episode_index")?, find("success")?);
        for (ln, l) in lines {
            let cells: Vec<&str> = l.split(',').map(str::trim).collect();
            let what = format!("line {}", ln + 1);
            let e: usize = cells.get(ie).and_then(|c| c.parse().ok()).ok_or_else(|| {
                Error::format(path, "episode_index", format!("{what}: not an integer"))
            })?;
            set(e, cells.get(is).and_then(|c| parse_bool(c)), &what)?;
        }
    }
    got.iter()
        .enumerate()
        .map(|(e, b)| {
            b.ok_or_else(|| Error::format(path, "success", format!("no label for episode {e}")))
        })
        .collect()
}
