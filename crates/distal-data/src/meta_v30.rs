//! Codebase v3.0 metadata tables, read and written: `meta/tasks.parquet`
//! (the task strings) and `meta/episodes/chunk-NNN/file-NNN.parquet` (one
//! row per episode: its tasks, length, data file, frame range, video spans
//! and per-episode stats). The column names are the constants below, used
//! by both directions.
//!
//! Columns of the episode table, as LeRobot 0.4.4 writes them: the
//! [`EPISODE_COLUMNS`]; per video feature `videos/{key}/{sub}` for each of
//! [`VIDEO_COLUMNS`]; per feature with stats `stats/{feature}/{stat}` for
//! `min`, `max`, `mean`, `std`, `count` and the quantiles; then
//! [`META_CHUNK_INDEX`] and [`META_FILE_INDEX`]. Reading accepts any column
//! order and keeps unknown scalar columns as the episode's other fields.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::cast::AsArray;
use arrow_array::{
    Array, ArrayRef, Float64Array, Int64Array, LargeStringArray, ListArray, RecordBatch,
    StringArray,
};
use arrow_buffer::OffsetBuffer;
use arrow_schema::{DataType, Field, Schema, SchemaRef};
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use serde_json::Value as Json;

use crate::arrowutil::{element, flatten_row, float_at, int_at, nested_list, str_at, str_list_at};
use crate::episode::{Episode, EpisodeFields, EpisodeRecord, VideoSpan};
use crate::error::{Error, Result};
use crate::feature::Dtype;
use crate::fsutil::create_file;
use crate::info::{EPISODES_DIR, EPISODES_PATH, Info, PathArg, format_path, next_file};
use crate::stats::{FeatureStats, MinMaxKind, QUANTILES};

/// `episode_index`.
pub(crate) const EPISODE_INDEX: &str = "episode_index";
/// `tasks`: the episode's distinct tasks (a list of strings).
pub(crate) const TASKS: &str = "tasks";
/// `length`: frames.
pub(crate) const LENGTH: &str = "length";
/// `data/chunk_index`.
pub(crate) const DATA_CHUNK_INDEX: &str = "data/chunk_index";
/// `data/file_index`.
pub(crate) const DATA_FILE_INDEX: &str = "data/file_index";
/// `dataset_from_index`: the global index of the first frame.
pub(crate) const DATASET_FROM_INDEX: &str = "dataset_from_index";
/// `dataset_to_index`: one past the global index of the last frame.
pub(crate) const DATASET_TO_INDEX: &str = "dataset_to_index";
/// The episode table's own columns, in LeRobot's order.
pub(crate) const EPISODE_COLUMNS: [&str; 7] = [
    EPISODE_INDEX,
    TASKS,
    LENGTH,
    DATA_CHUNK_INDEX,
    DATA_FILE_INDEX,
    DATASET_FROM_INDEX,
    DATASET_TO_INDEX,
];
/// The sub-columns of every video feature (`videos/{key}/{sub}`), in
/// LeRobot's order, with their types.
pub(crate) const VIDEO_COLUMNS: [(&str, DataType); 4] = [
    (VIDEO_CHUNK_INDEX, DataType::Int64),
    (VIDEO_FILE_INDEX, DataType::Int64),
    (VIDEO_FROM_TIMESTAMP, DataType::Float64),
    (VIDEO_TO_TIMESTAMP, DataType::Float64),
];
/// `videos/{key}/chunk_index`'s sub-column.
pub(crate) const VIDEO_CHUNK_INDEX: &str = "chunk_index";
const VIDEO_FILE_INDEX: &str = "file_index";
const VIDEO_FROM_TIMESTAMP: &str = "from_timestamp";
const VIDEO_TO_TIMESTAMP: &str = "to_timestamp";
/// `meta/episodes/chunk_index`: the episode table file's own chunk.
pub(crate) const META_CHUNK_INDEX: &str = "meta/episodes/chunk_index";
/// `meta/episodes/file_index`: the episode table file's own index.
pub(crate) const META_FILE_INDEX: &str = "meta/episodes/file_index";
const STATS_PREFIX: &str = "stats/";
const VIDEOS_PREFIX: &str = "videos/";
/// Prefixes of the columns [`Episode`] models (or that locate the table).
const KNOWN_PREFIXES: [&str; 4] = [STATS_PREFIX, VIDEOS_PREFIX, "data/", "meta/"];

/// `task_index` of the task table.
pub(crate) const TASK_INDEX: &str = "task_index";
/// The task strings' column when pandas did not name its index.
const TASK: &str = "task";
/// pandas' name for an unnamed index (LeRobot's task strings).
const PANDAS_INDEX: &str = "__index_level_0__";

/// `videos/{key}/{sub}`.
pub(crate) fn video_column(key: &str, sub: &str) -> String {
    format!("{VIDEOS_PREFIX}{key}/{sub}")
}

/// `stats/{feature}/{stat}`.
fn stats_column(feature: &str, stat: &str) -> String {
    format!("{STATS_PREFIX}{feature}/{stat}")
}

/// Every row of a (small, metadata) parquet file.
fn read_all(path: &Path, what: &'static str) -> Result<(SchemaRef, Vec<RecordBatch>)> {
    let f = File::open(path).map_err(|e| Error::open(path, what, e))?;
    let b = ParquetRecordBatchReaderBuilder::try_new(f).map_err(|e| Error::parquet(path, e))?;
    let schema = b.schema().clone();
    let reader = b.build().map_err(|e| Error::parquet(path, e))?;
    let batches = reader
        .collect::<std::result::Result<Vec<_>, _>>()
        .map_err(|e| Error::parquet(path, e.into()))?;
    Ok((schema, batches))
}

/// `meta/tasks.parquet`: task strings by `task_index`.
pub(crate) fn read_tasks(path: &Path) -> Result<Vec<String>> {
    let (schema, batches) = match read_all(path, "task table (meta/tasks.parquet)") {
        // A string column that is not UTF-8 fails inside the decoder.
        Err(Error::Parquet { source, .. }) if source.to_string().to_lowercase().contains("utf") => {
            return Err(Error::format(
                path,
                TASK,
                format!("is not valid UTF-8 ({source})"),
            ));
        }
        r => r?,
    };
    // pandas stores the index (the task strings) as a column named in its
    // metadata: `__index_level_0__` for LeRobot's unnamed index.
    let from_pandas = schema.metadata().get("pandas").and_then(|m| {
        let v: Json = serde_json::from_str(m).ok()?;
        v.get("index_columns")?.get(0)?.as_str().map(str::to_string)
    });
    let name = from_pandas
        .filter(|n| schema.column_with_name(n).is_some())
        .or_else(|| {
            [TASK, PANDAS_INDEX]
                .into_iter()
                .find(|n| schema.column_with_name(n).is_some())
                .map(str::to_string)
        })
        .ok_or_else(|| {
            Error::format(
                path,
                TASK,
                format!("no task column (pandas index, `{TASK}` or `{PANDAS_INDEX}`)"),
            )
        })?;
    if schema.column_with_name(TASK_INDEX).is_none() {
        return Err(Error::format(path, TASK_INDEX, "column missing"));
    }
    let mut tasks = Vec::new();
    for b in &batches {
        let t = b.column_by_name(&name).expect("in schema");
        let ti = b.column_by_name(TASK_INDEX).expect("in schema");
        for i in 0..b.num_rows() {
            let row = tasks.len();
            let s = str_at(t.as_ref(), i)
                .map_err(|e| Error::format(path, TASK, format!("row {row}: {e}")))?;
            let idx = int_at(ti.as_ref(), i).map_err(|e| Error::format(path, TASK_INDEX, e))?;
            if idx != row as i64 {
                return Err(Error::format(
                    path,
                    TASK_INDEX,
                    format!(
                        "row {row} has task_index {idx}; LeRobot looks tasks up by row, so they must be 0, 1, 2, …"
                    ),
                ));
            }
            tasks.push(s);
        }
    }
    Ok(tasks)
}

/// All `meta/episodes/chunk-*/file-*.parquet`, sorted by path (as LeRobot
/// globs them).
fn episode_files(root: &Path) -> Result<Vec<PathBuf>> {
    let dir = root.join(EPISODES_DIR);
    let mut out = Vec::new();
    let what = "episode metadata (meta/episodes/chunk-*/file-*.parquet)";
    let rd = std::fs::read_dir(&dir).map_err(|e| Error::open(&dir, what, e))?;
    for chunk in rd {
        let chunk = chunk.map_err(|e| Error::io(&dir, e))?.path();
        if !chunk.is_dir() {
            continue;
        }
        for f in std::fs::read_dir(&chunk).map_err(|e| Error::io(&chunk, e))? {
            let f = f.map_err(|e| Error::io(&chunk, e))?.path();
            if f.extension().is_some_and(|x| x == "parquet") {
                out.push(f);
            }
        }
    }
    out.sort();
    if out.is_empty() {
        return Err(Error::Missing { path: dir, what });
    }
    Ok(out)
}

/// Every episode of `meta/episodes/`, checked against itself (in order,
/// contiguous frame ranges, lengths), `tasks` and `info`'s video features;
/// with each episode's other scalar columns.
pub(crate) fn read_episodes(
    root: &Path,
    info: &Info,
    tasks: &[String],
) -> Result<(Vec<Episode>, EpisodeFields)> {
    let mut episodes: Vec<Episode> = Vec::new();
    let mut fields: EpisodeFields = Vec::new();
    for path in episode_files(root)? {
        let (schema, batches) = read_all(&path, "episode metadata")?;
        for c in EPISODE_COLUMNS {
            if schema.column_with_name(c).is_none() {
                return Err(Error::format(&path, c, "column missing"));
            }
        }
        // stats/<feature>/<stat> and videos/<feature>/<key> columns.
        let mut stat_cols: BTreeMap<String, Vec<(String, usize)>> = BTreeMap::new();
        let mut video_keys: Vec<String> = Vec::new();
        for (i, fld) in schema.fields().iter().enumerate() {
            if let Some(rest) = fld.name().strip_prefix(STATS_PREFIX)
                && let Some((feat, stat)) = rest.rsplit_once('/')
            {
                stat_cols
                    .entry(feat.to_string())
                    .or_default()
                    .push((stat.to_string(), i));
            }
            if let Some(rest) = fld.name().strip_prefix(VIDEOS_PREFIX)
                && let Some(key) = rest
                    .strip_suffix(VIDEO_CHUNK_INDEX)
                    .and_then(|k| k.strip_suffix('/'))
            {
                video_keys.push(key.to_string());
            }
        }
        for b in &batches {
            let col = |c: &str| b.column_by_name(c).expect("checked in schema");
            for i in 0..b.num_rows() {
                let row = episodes.len();
                let fmt = |c: &str, m: String| Error::format(&path, c, m);
                let get = |c: &str| -> Result<usize> {
                    let v = int_at(col(c).as_ref(), i).map_err(|e| fmt(c, e))?;
                    usize::try_from(v).map_err(|_| fmt(c, format!("row {i}: negative ({v})")))
                };
                let ep = Episode {
                    episode_index: get(EPISODE_INDEX)?,
                    tasks: str_list_at(col(TASKS).as_ref(), i).map_err(|e| fmt(TASKS, e))?,
                    length: get(LENGTH)?,
                    data_chunk_index: get(DATA_CHUNK_INDEX)?,
                    data_file_index: get(DATA_FILE_INDEX)?,
                    dataset_from_index: get(DATASET_FROM_INDEX)?,
                    dataset_to_index: get(DATASET_TO_INDEX)?,
                    videos: {
                        let mut m = BTreeMap::new();
                        for k in &video_keys {
                            let span = video_span(b, k, i).map_err(|(n, e)| fmt(&n, e))?;
                            m.insert(k.clone(), span);
                        }
                        m
                    },
                    stats: {
                        let mut m = BTreeMap::new();
                        for (feat, cols) in &stat_cols {
                            m.insert(
                                feat.clone(),
                                episode_stats(b, cols, i)
                                    .map_err(|(c, e)| fmt(&stats_column(feat, &c), e))?,
                            );
                        }
                        m
                    },
                };
                check_episode(&ep, row, i, episodes.last(), tasks, info)
                    .map_err(|(c, m)| fmt(&c, m))?;
                let mut extra = serde_json::Map::new();
                for (j, fld) in schema.fields().iter().enumerate() {
                    let n = fld.name();
                    let known = EPISODE_COLUMNS.contains(&n.as_str())
                        || KNOWN_PREFIXES.iter().any(|p| n.starts_with(p));
                    if !known && let Some(v) = scalar_json(b.column(j).as_ref(), i) {
                        extra.insert(n.clone(), v);
                    }
                }
                fields.push(extra);
                episodes.push(ep);
            }
        }
    }
    Ok((episodes, fields))
}

/// Row `i`'s span of video feature `key`; errors name the column.
fn video_span(b: &RecordBatch, key: &str, i: usize) -> Result<VideoSpan, (String, String)> {
    let g = |s: &str| {
        let name = video_column(key, s);
        b.column_by_name(&name)
            .ok_or_else(|| (name.clone(), "column missing".to_string()))
            .map(|a| (name, a))
    };
    let (n1, a) = g(VIDEO_CHUNK_INDEX)?;
    let (n2, f) = g(VIDEO_FILE_INDEX)?;
    let (n3, t0) = g(VIDEO_FROM_TIMESTAMP)?;
    let (n4, t1) = g(VIDEO_TO_TIMESTAMP)?;
    Ok(VideoSpan {
        chunk_index: int_at(a.as_ref(), i).map_err(|e| (n1, e))?.max(0) as usize,
        file_index: int_at(f.as_ref(), i).map_err(|e| (n2, e))?.max(0) as usize,
        from_timestamp: float_at(t0.as_ref(), i).map_err(|e| (n3, e))?,
        to_timestamp: float_at(t1.as_ref(), i).map_err(|e| (n4, e))?,
    })
}

/// Consistency of episode `row` (table row `i`) in LeRobot's terms: in
/// order, starting where `prev` ends, its length matching its span, its
/// tasks in the task table, its videos video features. Errors name the
/// column.
fn check_episode(
    ep: &Episode,
    row: usize,
    i: usize,
    prev: Option<&Episode>,
    tasks: &[String],
    info: &Info,
) -> Result<(), (String, String)> {
    let err = |c: &str, m: String| Err((c.to_string(), m));
    if ep.episode_index != row {
        return err(
            EPISODE_INDEX,
            format!(
                "row {i} has episode_index {}, expected {row} (episodes are stored in order)",
                ep.episode_index
            ),
        );
    }
    let prev_to = prev.map(|e| e.dataset_to_index).unwrap_or(0);
    if ep.dataset_from_index != prev_to {
        return err(
            DATASET_FROM_INDEX,
            format!(
                "episode {row} starts at {}, the previous episode ends at {prev_to}",
                ep.dataset_from_index
            ),
        );
    }
    if ep.dataset_to_index < ep.dataset_from_index
        || ep.dataset_to_index - ep.dataset_from_index != ep.length
    {
        return err(
            LENGTH,
            format!(
                "episode {row} has length {} but spans {}..{}",
                ep.length, ep.dataset_from_index, ep.dataset_to_index
            ),
        );
    }
    if let Some(t) = ep.tasks.iter().find(|t| !tasks.contains(t)) {
        return err(
            TASKS,
            format!("episode {row} has task {t:?}, which meta/tasks.parquet lacks"),
        );
    }
    for k in ep.videos.keys() {
        if !info.feature(k).is_some_and(|f| f.dtype == Dtype::Video) {
            return err(
                &video_column(k, VIDEO_CHUNK_INDEX),
                "not a video feature in info.json".into(),
            );
        }
    }
    Ok(())
}

/// A scalar cell (bool, integer, float, string) as JSON; `None` for other
/// types and nulls.
fn scalar_json(a: &dyn Array, i: usize) -> Option<Json> {
    if a.is_null(i) {
        return None;
    }
    match a.data_type() {
        DataType::Boolean => Some(Json::Bool(a.as_boolean().value(i))),
        DataType::Int8 | DataType::Int16 | DataType::Int32 | DataType::Int64 => {
            int_at(a, i).ok().map(Json::from)
        }
        DataType::UInt8 | DataType::UInt16 | DataType::UInt32 | DataType::UInt64 => {
            int_at(a, i).ok().map(Json::from)
        }
        DataType::Float32 | DataType::Float64 => float_at(a, i).ok().map(Json::from),
        DataType::Utf8 | DataType::LargeUtf8 | DataType::Utf8View => {
            str_at(a, i).ok().map(Json::from)
        }
        _ => None,
    }
}

fn episode_stats(
    b: &RecordBatch,
    cols: &[(String, usize)],
    row: usize,
) -> Result<FeatureStats, (String, String)> {
    let mut st = FeatureStats {
        shape: Vec::new(),
        min: Vec::new(),
        max: Vec::new(),
        mean: Vec::new(),
        std: Vec::new(),
        count: 0,
        quantiles: Vec::new(),
    };
    for (stat, idx) in cols {
        let (v, shape) = flatten_row(b.column(*idx).as_ref(), row)
            .map_err(|e| (stat.clone(), format!("row {row}: {e}")))?;
        match stat.as_str() {
            "min" => {
                st.shape = shape;
                st.min = v;
            }
            "max" => st.max = v,
            "mean" => st.mean = v,
            "std" => st.std = v,
            "count" => st.count = v.first().copied().unwrap_or(0.0) as u64,
            q if q.len() > 1
                && q.starts_with('q')
                && q[1..].bytes().all(|c| c.is_ascii_digit()) =>
            {
                st.quantiles.push((q.to_string(), v));
            }
            _ => {}
        }
    }
    st.quantiles.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(st)
}

/// How the writer lays out the episode table files.
pub(crate) struct EpisodeTableLayout<'a> {
    /// The video features, in the writer's order.
    pub videos: &'a [&'a str],
    /// Start a new file when the current one would pass this many bytes.
    pub file_limit_bytes: f64,
    /// Files per `chunk-NNN` directory.
    pub chunks_size: usize,
}

/// The episode table's schema for these episodes' stats and `videos`.
fn episodes_schema(
    stat_names: &[(String, Vec<usize>, MinMaxKind)],
    videos: &[&str],
) -> Arc<Schema> {
    let int = |name: &str| Field::new(name, DataType::Int64, true);
    let mut fields: Vec<Field> = EPISODE_COLUMNS
        .iter()
        .map(|&c| match c {
            TASKS => Field::new(TASKS, DataType::List(element(DataType::Utf8)), true),
            c => int(c),
        })
        .collect();
    for v in videos {
        for (k, t) in &VIDEO_COLUMNS {
            fields.push(Field::new(video_column(v, k), t.clone(), true));
        }
    }
    let nested_type = |shape: &[usize], leaf: DataType| {
        let mut t = leaf;
        for _ in shape {
            t = DataType::List(element(t));
        }
        t
    };
    for (name, shape, kind) in stat_names {
        let mm = match kind {
            MinMaxKind::Float => DataType::Float64,
            MinMaxKind::Int => DataType::Int64,
            MinMaxKind::Bool => DataType::Boolean,
        };
        for stat in ["min", "max"] {
            fields.push(Field::new(
                stats_column(name, stat),
                nested_type(shape, mm.clone()),
                true,
            ));
        }
        for stat in ["mean", "std"] {
            fields.push(Field::new(
                stats_column(name, stat),
                nested_type(shape, DataType::Float64),
                true,
            ));
        }
        fields.push(Field::new(
            stats_column(name, "count"),
            DataType::List(element(DataType::Int64)),
            true,
        ));
        for (q, _) in QUANTILES {
            fields.push(Field::new(
                stats_column(name, q),
                nested_type(shape, DataType::Float64),
                true,
            ));
        }
    }
    fields.push(int(META_CHUNK_INDEX));
    fields.push(int(META_FILE_INDEX));
    Arc::new(Schema::new(fields))
}

/// The columns of one group of episodes (global indices from `first`) in
/// the episode table file `at`.
fn episode_rows(
    group: &[EpisodeRecord],
    first: usize,
    at: (usize, usize),
    stat_names: &[(String, Vec<usize>, MinMaxKind)],
    videos: usize,
) -> Vec<ArrayRef> {
    let ints = |f: &dyn Fn(usize, &EpisodeRecord) -> usize| -> ArrayRef {
        Arc::new(Int64Array::from(
            group
                .iter()
                .enumerate()
                .map(|(i, e)| f(first + i, e) as i64)
                .collect::<Vec<_>>(),
        ))
    };
    let floats = |f: &dyn Fn(&EpisodeRecord) -> f64| -> ArrayRef {
        Arc::new(Float64Array::from(group.iter().map(f).collect::<Vec<_>>()))
    };
    let mut cols: Vec<ArrayRef> = vec![
        ints(&|i, _| i),
        {
            let values: Vec<&str> = group
                .iter()
                .flat_map(|e| e.tasks.iter().map(String::as_str))
                .collect();
            let offsets = OffsetBuffer::from_lengths(group.iter().map(|e| e.tasks.len()));
            Arc::new(ListArray::new(
                element(DataType::Utf8),
                offsets,
                Arc::new(StringArray::from(values)),
                None,
            ))
        },
        ints(&|_, e| e.length),
        ints(&|_, e| e.chunk),
        ints(&|_, e| e.file),
        ints(&|_, e| e.from),
        ints(&|_, e| e.from + e.length),
    ];
    for vi in 0..videos {
        cols.push(ints(&|_, e| e.videos[vi].chunk_index));
        cols.push(ints(&|_, e| e.videos[vi].file_index));
        cols.push(floats(&|e| e.videos[vi].from_timestamp));
        cols.push(floats(&|e| e.videos[vi].to_timestamp));
    }
    for (si, (_, shape, kind)) in stat_names.iter().enumerate() {
        fn pick(e: &EpisodeRecord, si: usize) -> &FeatureStats {
            &e.stats[si].1
        }
        let st = |e| pick(e, si);
        let rows = |get: &dyn Fn(&FeatureStats) -> &[f64]| -> Vec<Vec<f64>> {
            group.iter().map(|e| get(st(e)).to_vec()).collect()
        };
        let arr = |rows: Vec<Vec<f64>>, k: MinMaxKind| {
            let r: Vec<&[f64]> = rows.iter().map(Vec::as_slice).collect();
            nested_list(&r, shape, k)
        };
        cols.push(arr(rows(&|s| &s.min), *kind));
        cols.push(arr(rows(&|s| &s.max), *kind));
        cols.push(arr(rows(&|s| &s.mean), MinMaxKind::Float));
        cols.push(arr(rows(&|s| &s.std), MinMaxKind::Float));
        let counts: Vec<Vec<f64>> = group.iter().map(|e| vec![st(e).count as f64]).collect();
        let r: Vec<&[f64]> = counts.iter().map(Vec::as_slice).collect();
        cols.push(nested_list(&r, &[1], MinMaxKind::Int));
        for (q, _) in QUANTILES {
            let qrows: Vec<Vec<f64>> = group
                .iter()
                .map(|e| st(e).quantile(q).unwrap_or_default().to_vec())
                .collect();
            cols.push(arr(qrows, MinMaxKind::Float));
        }
    }
    cols.push(ints(&|_, _| at.0));
    cols.push(ints(&|_, _| at.1));
    cols
}

/// Writes `meta/episodes/chunk-*/file-*.parquet` under `root` for
/// `episodes` (at least one), 10 episodes per write and rolling over to a
/// new file as LeRobot does.
pub(crate) fn write_episodes(
    root: &Path,
    episodes: &[EpisodeRecord],
    layout: &EpisodeTableLayout<'_>,
) -> Result<()> {
    let stat_names: Vec<(String, Vec<usize>, MinMaxKind)> = episodes[0]
        .stats
        .iter()
        .map(|(n, s, k)| (n.clone(), s.shape.clone(), *k))
        .collect();
    let schema = episodes_schema(&stat_names, layout.videos);
    let props = WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .set_created_by(format!("distal-data {}", env!("CARGO_PKG_VERSION")))
        .build();

    let mut at = (0usize, 0usize);
    let mut open: Option<(ArrowWriter<File>, PathBuf, usize)> = None;
    // LeRobot buffers 10 episodes per write.
    for (g, group) in episodes.chunks(10).enumerate() {
        if let Some((w, _, rows)) = &open {
            let size = w.bytes_written() as f64;
            if size + size / *rows as f64 * group.len() as f64 >= layout.file_limit_bytes {
                let (w, p, _) = open.take().expect("checked");
                w.close().map_err(|e| Error::parquet(&p, e))?;
                at = next_file(at, layout.chunks_size);
            }
        }
        if open.is_none() {
            let rel = format_path(
                EPISODES_PATH,
                &[
                    ("chunk_index", PathArg::Int(at.0)),
                    ("file_index", PathArg::Int(at.1)),
                ],
            );
            let path = root.join(rel);
            let file = create_file(&path)?;
            let w = ArrowWriter::try_new(file, schema.clone(), Some(props.clone()))
                .map_err(|e| Error::parquet(&path, e))?;
            open = Some((w, path, 0));
        }
        let cols = episode_rows(group, g * 10, at, &stat_names, layout.videos.len());
        let batch = RecordBatch::try_new(schema.clone(), cols)
            .map_err(|e| Error::Usage(format!("internal: building the episode metadata: {e}")))?;
        let (w, path, rows) = open.as_mut().expect("opened above");
        w.write(&batch)
            .and_then(|_| w.flush())
            .map_err(|e| Error::parquet(&*path, e))?;
        *rows += group.len();
    }
    if let Some((w, p, _)) = open {
        w.close().map_err(|e| Error::parquet(&p, e))?;
    }
    Ok(())
}

/// `meta/tasks.parquet` as pandas writes `DataFrame({"task_index": …},
/// index=tasks).to_parquet()`: the index becomes the column
/// `__index_level_0__`, and the `pandas` schema metadata makes
/// `pd.read_parquet` restore it as the index.
pub(crate) fn write_tasks(path: &Path, tasks: &[String]) -> Result<()> {
    let pandas_meta = serde_json::json!({
        "index_columns": [PANDAS_INDEX],
        "column_indexes": [{
            "name": null, "field_name": null, "pandas_type": "unicode",
            "numpy_type": "object", "metadata": {"encoding": "UTF-8"}
        }],
        "columns": [
            {"name": TASK_INDEX, "field_name": TASK_INDEX, "pandas_type": "int64",
             "numpy_type": "int64", "metadata": null},
            {"name": null, "field_name": PANDAS_INDEX, "pandas_type": "unicode",
             "numpy_type": "object", "metadata": null}
        ],
        "attributes": {},
        "creator": {"library": "distal-data", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": "2.2.3"
    });
    let mut md = HashMap::new();
    md.insert("pandas".to_string(), pandas_meta.to_string());
    let schema = Arc::new(Schema::new_with_metadata(
        vec![
            Field::new(TASK_INDEX, DataType::Int64, true),
            Field::new(PANDAS_INDEX, DataType::LargeUtf8, true),
        ],
        md,
    ));
    let batch = RecordBatch::try_new(
        schema.clone(),
        vec![
            Arc::new(Int64Array::from(
                (0..tasks.len() as i64).collect::<Vec<_>>(),
            )),
            Arc::new(LargeStringArray::from(
                tasks.iter().map(String::as_str).collect::<Vec<_>>(),
            )),
        ],
    )
    .map_err(|e| Error::Usage(format!("internal: building tasks: {e}")))?;
    let file = create_file(path)?;
    let props = WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .build();
    let mut w =
        ArrowWriter::try_new(file, schema, Some(props)).map_err(|e| Error::parquet(path, e))?;
    w.write(&batch).map_err(|e| Error::parquet(path, e))?;
    w.close().map_err(|e| Error::parquet(path, e))?;
    Ok(())
}
