//! `meta/info.json`: parse (keeping the order of `features`), validate,
//! write (in LeRobot's key order and 4-space indent).

use std::collections::BTreeMap;
use std::path::Path;

use serde::de::{Deserializer, MapAccess, Visitor};
use serde::ser::{SerializeMap, Serializer};
use serde::{Deserialize, Serialize};
use serde_json::Value as Json;

use crate::error::{Error, Result};
use crate::feature::{Dtype, FeatureSpec};

/// The codebase version this crate writes and reads.
pub const CODEBASE_VERSION: &str = "v3.0";
/// The older codebase version this crate reads (not writes): per-episode
/// files and JSONL metadata (LeRobot <= 0.3).
pub const CODEBASE_VERSION_V21: &str = "v2.1";
/// v2.1: the task table.
pub const TASKS_JSONL_PATH: &str = "meta/tasks.jsonl";
/// v2.1: the episode table.
pub const EPISODES_JSONL_PATH: &str = "meta/episodes.jsonl";
/// v2.1: per-episode stats.
pub const EPISODES_STATS_JSONL_PATH: &str = "meta/episodes_stats.jsonl";
/// `info.json`'s path inside a dataset.
pub const INFO_PATH: &str = "meta/info.json";
/// `stats.json`'s path inside a dataset.
pub const STATS_PATH: &str = "meta/stats.json";
/// `tasks.parquet`'s path inside a dataset.
pub const TASKS_PATH: &str = "meta/tasks.parquet";
/// The directory of the episode-metadata parquet files.
pub const EPISODES_DIR: &str = "meta/episodes";
/// Episode-metadata file path template.
pub const EPISODES_PATH: &str =
    "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
/// LeRobot's default data path template.
pub const DEFAULT_DATA_PATH: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
/// LeRobot's default video path template (not written by this crate).
pub const DEFAULT_VIDEO_PATH: &str =
    "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4";
/// LeRobot's default number of files per chunk directory.
pub const DEFAULT_CHUNKS_SIZE: usize = 1000;
/// LeRobot's default data-file size limit.
pub const DEFAULT_DATA_FILE_SIZE_IN_MB: f64 = 100.0;
/// LeRobot's default video-file size limit.
pub const DEFAULT_VIDEO_FILE_SIZE_IN_MB: f64 = 200.0;

/// The content of `meta/info.json`.
#[derive(Clone, Debug, PartialEq)]
pub struct Info {
    /// `"v3.0"`.
    pub codebase_version: String,
    /// Free-form robot name, may be null.
    pub robot_type: Option<String>,
    /// Number of episodes.
    pub total_episodes: usize,
    /// Number of frames over all episodes.
    pub total_frames: usize,
    /// Number of distinct tasks.
    pub total_tasks: usize,
    /// Files per chunk directory.
    pub chunks_size: usize,
    /// Size limit of a data file, MB (LeRobot writes an integer).
    pub data_files_size_in_mb: f64,
    /// Size limit of a video file, MB.
    pub video_files_size_in_mb: f64,
    /// Frames per second.
    pub fps: u32,
    /// `{"train": "0:N"}`.
    pub splits: BTreeMap<String, String>,
    /// Data file template.
    pub data_path: String,
    /// Video file template, `None` for image-only datasets.
    pub video_path: Option<String>,
    /// Features in `info.json` order (user features, then defaults).
    pub features: Vec<FeatureSpec>,
    /// Keys this crate does not know, kept as they are.
    pub extra: BTreeMap<String, Json>,
}

impl Info {
    /// The feature called `name`.
    pub fn feature(&self, name: &str) -> Option<&FeatureSpec> {
        self.features.iter().find(|f| f.name == name)
    }

    /// The data file of `(chunk_index, file_index)`, relative to the root.
    pub fn data_file(&self, chunk_index: usize, file_index: usize) -> String {
        format_path(
            &self.data_path,
            &[
                ("chunk_index", chunk_index.into()),
                ("file_index", file_index.into()),
            ],
        )
    }

    /// Whether this is a codebase v2.1 dataset (else v3.0).
    pub fn is_v21(&self) -> bool {
        self.codebase_version == CODEBASE_VERSION_V21
    }

    /// The data file holding `episode_index`, relative to the root, for a
    /// v2.1 template (`{episode_chunk}`, `{episode_index}`).
    pub(crate) fn data_file_v21(&self, episode_index: usize) -> String {
        format_path(
            &self.data_path,
            &[
                ("episode_chunk", (episode_index / self.chunks_size).into()),
                ("episode_index", episode_index.into()),
            ],
        )
    }

    /// The mp4 of video feature `key`: v3.0 `(chunk_index, file_index)`,
    /// v2.1 `(episode_chunk, episode_index)`; relative to the root.
    pub fn video_file(&self, key: &str, chunk_index: usize, file_index: usize) -> Option<String> {
        let t = self.video_path.as_deref()?;
        Some(format_path(
            t,
            &[
                ("video_key", key.into()),
                ("chunk_index", chunk_index.into()),
                ("file_index", file_index.into()),
                ("episode_chunk", chunk_index.into()),
                ("episode_index", file_index.into()),
            ],
        ))
    }

    /// Parse `info.json` text; `path` is only used in errors.
    pub fn parse(text: &str, path: &Path) -> Result<Info> {
        let raw: RawInfo = serde_json::from_str(text).map_err(|e| Error::Json {
            path: path.to_path_buf(),
            line: None,
            source: e,
        })?;
        let mut rest = raw.rest;
        let field = |k: &str, m: String| Error::format(path, k, m);

        let codebase_version = take_str(&mut rest, "codebase_version", path)?;
        if codebase_version != CODEBASE_VERSION && codebase_version != CODEBASE_VERSION_V21 {
            return Err(field(
                "codebase_version",
                format!(
                    "is {codebase_version:?}; this reader handles {CODEBASE_VERSION:?} and {CODEBASE_VERSION_V21:?}"
                ),
            ));
        }
        let robot_type = match rest.remove("robot_type") {
            None | Some(Json::Null) => None,
            Some(Json::String(s)) => Some(s),
            Some(v) => {
                return Err(field(
                    "robot_type",
                    format!("expected a string or null, got {v}"),
                ));
            }
        };
        let total_episodes = take_usize(&mut rest, "total_episodes", path)?;
        let total_frames = take_usize(&mut rest, "total_frames", path)?;
        let total_tasks = take_usize(&mut rest, "total_tasks", path)?;
        let chunks_size = take_usize(&mut rest, "chunks_size", path)?;
        if chunks_size == 0 {
            return Err(field("chunks_size", "must be positive".into()));
        }
        let data_files_size_in_mb = take_f64_or(
            &mut rest,
            "data_files_size_in_mb",
            DEFAULT_DATA_FILE_SIZE_IN_MB,
            path,
        )?;
        let video_files_size_in_mb = take_f64_or(
            &mut rest,
            "video_files_size_in_mb",
            DEFAULT_VIDEO_FILE_SIZE_IN_MB,
            path,
        )?;
        let fps = take_usize(&mut rest, "fps", path)?;
        let fps = u32::try_from(fps)
            .ok()
            .filter(|&f| f > 0)
            .ok_or_else(|| field("fps", format!("must be a positive integer, got {fps}")))?;
        let splits = match rest.remove("splits") {
            None | Some(Json::Null) => BTreeMap::new(),
            Some(Json::Object(m)) => m
                .into_iter()
                .map(|(k, v)| match v {
                    Json::String(s) => Ok((k, s)),
                    v => Err(field(
                        "splits",
                        format!("split {k:?} is {v}, expected \"a:b\""),
                    )),
                })
                .collect::<Result<_>>()?,
            Some(v) => return Err(field("splits", format!("expected an object, got {v}"))),
        };
        let data_path = take_str(&mut rest, "data_path", path)?;
        let video_path = match rest.remove("video_path") {
            None | Some(Json::Null) => None,
            Some(Json::String(s)) => Some(s),
            Some(v) => {
                return Err(field(
                    "video_path",
                    format!("expected a string or null, got {v}"),
                ));
            }
        };
        let Some(features) = raw.features else {
            return Err(field("features", "missing".into()));
        };
        let mut specs = Vec::with_capacity(features.0.len());
        for (name, v) in features.0 {
            specs.push(parse_feature(&name, v, path)?);
        }
        for d in crate::feature::default_feature_specs() {
            match specs.iter().find(|f| f.name == d.name) {
                None => {
                    return Err(field(
                        &format!("features.{}", d.name),
                        "missing (every LeRobot dataset has it)".into(),
                    ));
                }
                Some(f) if f.dtype != d.dtype || f.shape != d.shape => {
                    return Err(field(
                        &format!("features.{}", d.name),
                        format!(
                            "is {} {:?}, expected {} {:?}",
                            f.dtype, f.shape, d.dtype, d.shape
                        ),
                    ));
                }
                Some(_) => {}
            }
        }
        Ok(Info {
            codebase_version,
            robot_type,
            total_episodes,
            total_frames,
            total_tasks,
            chunks_size,
            data_files_size_in_mb,
            video_files_size_in_mb,
            fps,
            splits,
            data_path,
            video_path,
            features: specs,
            extra: rest.into_iter().collect(),
        })
    }

    /// `info.json` text in LeRobot's key order, indented by 4 spaces.
    pub fn to_json(&self) -> String {
        let num = |x: f64| {
            if x.fract() == 0.0 && x.abs() < 1e15 {
                Json::from(x as i64)
            } else {
                Json::from(x)
            }
        };
        let mut top = Ordered::default();
        top.push(
            "codebase_version",
            Json::from(self.codebase_version.clone()),
        );
        top.push(
            "robot_type",
            self.robot_type
                .clone()
                .map(Json::from)
                .unwrap_or(Json::Null),
        );
        top.push("total_episodes", Json::from(self.total_episodes));
        top.push("total_frames", Json::from(self.total_frames));
        top.push("total_tasks", Json::from(self.total_tasks));
        top.push("chunks_size", Json::from(self.chunks_size));
        top.push("data_files_size_in_mb", num(self.data_files_size_in_mb));
        top.push("video_files_size_in_mb", num(self.video_files_size_in_mb));
        top.push("fps", Json::from(self.fps));
        top.push(
            "splits",
            Json::Object(
                self.splits
                    .iter()
                    .map(|(k, v)| (k.clone(), Json::from(v.clone())))
                    .collect(),
            ),
        );
        top.push("data_path", Json::from(self.data_path.clone()));
        top.push(
            "video_path",
            self.video_path
                .clone()
                .map(Json::from)
                .unwrap_or(Json::Null),
        );
        let mut feats = Ordered::default();
        for f in &self.features {
            let mut o = Ordered::default();
            o.push("dtype", Json::from(f.dtype.as_str()));
            o.push("shape", Json::from(f.shape.clone()));
            o.push("names", f.names.clone().unwrap_or(Json::Null));
            for (k, v) in &f.extra {
                o.push(k, OrderedOrJson::Json(v.clone()));
            }
            feats.push(&f.name, o);
        }
        top.push("features", feats);
        for (k, v) in &self.extra {
            top.push(k, v.clone());
        }
        to_json_4(&top)
    }
}

/// Serialize with LeRobot's `json.dump(indent=4)` look.
pub(crate) fn to_json_4<T: Serialize>(v: &T) -> String {
    let mut out = Vec::new();
    let fmt = serde_json::ser::PrettyFormatter::with_indent(b"    ");
    let mut ser = serde_json::Serializer::with_formatter(&mut out, fmt);
    // Serializing owned JSON values into a Vec cannot fail.
    v.serialize(&mut ser).expect("JSON serialization to memory");
    let mut s = String::from_utf8(out).expect("serde_json writes UTF-8");
    s.push('\n');
    s
}

fn parse_feature(name: &str, v: Json, path: &Path) -> Result<FeatureSpec> {
    let key = format!("features.{name}");
    let Json::Object(mut m) = v else {
        return Err(Error::format(path, key, "expected an object"));
    };
    let dtype = match m.remove("dtype") {
        Some(Json::String(s)) => Dtype::parse(&s),
        Some(v) => {
            return Err(Error::format(
                path,
                format!("{key}.dtype"),
                format!("expected a string, got {v}"),
            ));
        }
        None => return Err(Error::format(path, format!("{key}.dtype"), "missing")),
    };
    let shape = match m.remove("shape") {
        Some(Json::Array(a)) => a
            .iter()
            .map(|x| {
                x.as_u64().map(|u| u as usize).ok_or_else(|| {
                    Error::format(
                        path,
                        format!("{key}.shape"),
                        format!("expected non-negative integers, got {x}"),
                    )
                })
            })
            .collect::<Result<Vec<_>>>()?,
        Some(v) => {
            return Err(Error::format(
                path,
                format!("{key}.shape"),
                format!("expected a list, got {v}"),
            ));
        }
        None => return Err(Error::format(path, format!("{key}.shape"), "missing")),
    };
    if shape.is_empty() {
        return Err(Error::format(path, format!("{key}.shape"), "is empty"));
    }
    if dtype.is_visual() && shape.len() != 3 {
        return Err(Error::format(
            path,
            format!("{key}.shape"),
            format!("a camera has a 3-D shape, got {shape:?}"),
        ));
    }
    let names = match m.remove("names") {
        None | Some(Json::Null) => None,
        Some(v) => Some(v),
    };
    Ok(FeatureSpec {
        name: name.to_string(),
        dtype,
        shape,
        names,
        extra: m.into_iter().collect(),
    })
}

fn take_str(m: &mut serde_json::Map<String, Json>, k: &str, path: &Path) -> Result<String> {
    match m.remove(k) {
        Some(Json::String(s)) => Ok(s),
        Some(v) => Err(Error::format(
            path,
            k,
            format!("expected a string, got {v}"),
        )),
        None => Err(Error::format(path, k, "missing")),
    }
}

fn take_usize(m: &mut serde_json::Map<String, Json>, k: &str, path: &Path) -> Result<usize> {
    match m.remove(k) {
        Some(v) => v
            .as_u64()
            .or_else(|| {
                v.as_f64()
                    .filter(|f| f.fract() == 0.0 && *f >= 0.0)
                    .map(|f| f as u64)
            })
            .map(|u| u as usize)
            .ok_or_else(|| {
                Error::format(path, k, format!("expected a non-negative integer, got {v}"))
            }),
        None => Err(Error::format(path, k, "missing")),
    }
}

fn take_f64_or(
    m: &mut serde_json::Map<String, Json>,
    k: &str,
    default: f64,
    path: &Path,
) -> Result<f64> {
    match m.remove(k) {
        None | Some(Json::Null) => Ok(default),
        Some(v) => v
            .as_f64()
            .filter(|f| *f > 0.0)
            .ok_or_else(|| Error::format(path, k, format!("expected a positive number, got {v}"))),
    }
}

/// A JSON object whose key order is kept.
#[derive(Default)]
pub(crate) struct Ordered(Vec<(String, OrderedOrJson)>);

pub(crate) enum OrderedOrJson {
    Json(Json),
    Ordered(Ordered),
}

impl From<Json> for OrderedOrJson {
    fn from(v: Json) -> Self {
        OrderedOrJson::Json(v)
    }
}
impl From<Ordered> for OrderedOrJson {
    fn from(v: Ordered) -> Self {
        OrderedOrJson::Ordered(v)
    }
}

impl Ordered {
    pub(crate) fn push(&mut self, k: &str, v: impl Into<OrderedOrJson>) {
        self.0.push((k.to_string(), v.into()));
    }
}

impl Serialize for Ordered {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        let mut m = s.serialize_map(Some(self.0.len()))?;
        for (k, v) in &self.0 {
            match v {
                OrderedOrJson::Json(j) => m.serialize_entry(k, j)?,
                OrderedOrJson::Ordered(o) => m.serialize_entry(k, o)?,
            }
        }
        m.end()
    }
}

/// `info.json` before validation: `features` in document order.
#[derive(Deserialize)]
struct RawInfo {
    #[serde(default)]
    features: Option<OrderedMap>,
    #[serde(flatten)]
    rest: serde_json::Map<String, Json>,
}

struct OrderedMap(Vec<(String, Json)>);

impl<'de> Deserialize<'de> for OrderedMap {
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = OrderedMap;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("an object of features")
            }
            fn visit_map<A: MapAccess<'de>>(
                self,
                mut a: A,
            ) -> std::result::Result<OrderedMap, A::Error> {
                let mut out = Vec::new();
                while let Some((k, v)) = a.next_entry::<String, Json>()? {
                    out.push((k, v));
                }
                Ok(OrderedMap(out))
            }
        }
        d.deserialize_map(V)
    }
}

/// The `(chunk_index, file_index)` after this one: the next file of the
/// chunk, or the first of the next chunk after `chunks_size` files.
pub(crate) fn next_file((chunk, file): (usize, usize), chunks_size: usize) -> (usize, usize) {
    if file + 1 >= chunks_size {
        (chunk + 1, 0)
    } else {
        (chunk, file + 1)
    }
}

/// A value for a path-template placeholder.
#[derive(Clone, Debug)]
pub(crate) enum PathArg<'a> {
    Int(usize),
    Str(&'a str),
}
impl From<usize> for PathArg<'_> {
    fn from(v: usize) -> Self {
        PathArg::Int(v)
    }
}
impl<'a> From<&'a str> for PathArg<'a> {
    fn from(v: &'a str) -> Self {
        PathArg::Str(v)
    }
}

/// Fill a Python-format path template such as
/// `data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet`
/// (`{key}` and `{key:0Nd}`; unknown keys are left as they are).
pub(crate) fn format_path(template: &str, args: &[(&str, PathArg<'_>)]) -> String {
    let mut out = String::with_capacity(template.len() + 8);
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let after = &rest[open + 1..];
        let Some(close) = after.find('}') else {
            out.push_str(&rest[open..]);
            return out;
        };
        let spec = &after[..close];
        let (key, fmt) = spec.split_once(':').unwrap_or((spec, ""));
        match args.iter().find(|(k, _)| *k == key) {
            Some((_, PathArg::Int(v))) => {
                let width = fmt
                    .strip_prefix('0')
                    .and_then(|w| w.strip_suffix('d'))
                    .and_then(|w| w.parse::<usize>().ok());
                match width {
                    Some(w) => out.push_str(&format!("{v:0w$}")),
                    None => out.push_str(&v.to_string()),
                }
            }
            Some((_, PathArg::Str(s))) => out.push_str(s),
            None => {
                out.push('{');
                out.push_str(spec);
                out.push('}');
            }
        }
        rest = &after[close + 1..];
    }
    out.push_str(rest);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn path_templates() {
        assert_eq!(
            format_path(
                DEFAULT_DATA_PATH,
                &[
                    ("chunk_index", 2usize.into()),
                    ("file_index", 17usize.into())
                ]
            ),
            "data/chunk-002/file-017.parquet"
        );
        assert_eq!(
            format_path(
                DEFAULT_VIDEO_PATH,
                &[
                    ("video_key", "observation.images.cam".into()),
                    ("chunk_index", 0usize.into()),
                    ("file_index", 1234usize.into())
                ]
            ),
            "videos/observation.images.cam/chunk-000/file-1234.mp4"
        );
        assert_eq!(format_path("a/{x}/b{", &[]), "a/{x}/b{");
    }
}
