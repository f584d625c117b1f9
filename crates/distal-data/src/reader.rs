//! [`Dataset`]: open a LeRobot v3.0 dataset and read its frames.

use std::collections::BTreeMap;
use std::fs::File;
use std::ops::Range;
use std::path::{Path, PathBuf};

use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, Int64Type};
use arrow_array::{Array, ArrowPrimitiveType, RecordBatch};
use arrow_schema::{DataType, SchemaRef};
use parquet::arrow::ProjectionMask;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use serde_json::Value as Json;

use crate::arrowutil::{flatten_row, str_at};
use crate::episode::Episode;
use crate::error::{Error, Result};
use crate::feature::{DEFAULT_FEATURES, Dtype, FeatureSpec};
use crate::imagecodec::decode_png;
use crate::info::{EPISODES_DIR, INFO_PATH, Info, STATS_PATH, TASKS_PATH};
use crate::meta_v30::{VIDEO_CHUNK_INDEX, video_column};
use crate::sidecar::{SIDECAR_PATH, parse_sidecar};
use crate::stats::{FeatureStats, parse_stats_json};
use crate::value::{Column, RgbImage};
use crate::video::{DEFAULT_FRAME_CACHE_BYTES, FrameCache, SharedCache, VideoBackend, VideoReader};

/// A run of frames: the default columns, plus the requested features.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Frames {
    /// Global frame index.
    pub index: Vec<i64>,
    /// Episode of each frame.
    pub episode_index: Vec<i64>,
    /// Position in its episode.
    pub frame_index: Vec<i64>,
    /// Seconds since its episode's start.
    pub timestamp: Vec<f32>,
    /// Task of each frame (see [`Dataset::task`]).
    pub task_index: Vec<i64>,
    /// Requested features by name.
    pub columns: BTreeMap<String, Column>,
}

impl Frames {
    /// Number of frames.
    pub fn len(&self) -> usize {
        self.index.len()
    }

    /// Whether it has no frames.
    pub fn is_empty(&self) -> bool {
        self.index.is_empty()
    }

    /// A feature's column.
    pub fn column(&self, name: &str) -> Option<&Column> {
        self.columns.get(name)
    }

    fn append(&mut self, other: Frames) {
        self.index.extend(other.index);
        self.episode_index.extend(other.episode_index);
        self.frame_index.extend(other.frame_index);
        self.timestamp.extend(other.timestamp);
        self.task_index.extend(other.task_index);
        for (k, c) in other.columns {
            match self.columns.get_mut(&k) {
                None => {
                    self.columns.insert(k, c);
                }
                Some(mine) => append_column(mine, c),
            }
        }
    }
}

fn append_column(a: &mut Column, b: Column) {
    match (a, b) {
        (Column::Float32 { data, .. }, Column::Float32 { data: d, .. }) => data.extend(d),
        (Column::Float64 { data, .. }, Column::Float64 { data: d, .. }) => data.extend(d),
        (Column::Int64 { data, .. }, Column::Int64 { data: d, .. }) => data.extend(d),
        (Column::Bool { data, .. }, Column::Bool { data: d, .. }) => data.extend(d),
        (Column::String(v), Column::String(d)) => v.extend(d),
        (Column::Image(v), Column::Image(d)) => v.extend(d),
        _ => unreachable!("a feature's columns have one type"),
    }
}

/// Open video decoders, reused across reads of one stream.
#[derive(Debug, Default)]
struct VideoPool {
    readers: Vec<(PathBuf, VideoReader)>,
}

impl VideoPool {
    /// At most this many files open at once (v2.1 opens one per episode).
    const MAX_OPEN: usize = 8;

    fn get(
        &mut self,
        path: &Path,
        field: &str,
        threads: usize,
        backend: VideoBackend,
    ) -> Result<&mut VideoReader> {
        if let Some(i) = self.readers.iter().position(|(p, _)| p == path) {
            return Ok(&mut self.readers[i].1);
        }
        if self.readers.len() >= Self::MAX_OPEN {
            self.readers.remove(0);
        }
        let r = VideoReader::open(path, field, threads, backend)?;
        self.readers.push((path.to_path_buf(), r));
        Ok(&mut self.readers.last_mut().expect("just pushed").1)
    }
}

/// Sequential batches of frames from [`Dataset::stream`].
#[derive(Debug)]
pub struct FrameStream<'a> {
    ds: &'a Dataset,
    columns: Option<Vec<String>>,
    next: usize,
    end: usize,
    batch: usize,
    pool: VideoPool,
}

impl Iterator for FrameStream<'_> {
    type Item = Result<Frames>;

    fn next(&mut self) -> Option<Result<Frames>> {
        if self.next >= self.end {
            return None;
        }
        let hi = (self.next + self.batch).min(self.end);
        let cols: Option<Vec<&str>> = self
            .columns
            .as_ref()
            .map(|c| c.iter().map(String::as_str).collect());
        let r = self
            .ds
            .read_frames_with(self.next..hi, cols.as_deref(), &mut self.pool);
        // After an error the stream ends.
        self.next = if r.is_ok() { hi } else { self.end };
        Some(r)
    }
}

#[derive(Clone, Debug)]
struct DataFile {
    /// Relative to the root.
    rel: String,
    /// Global index of its first row.
    first: usize,
    rows: usize,
}

/// An opened LeRobot v3.0 dataset: metadata in memory, frames read on
/// demand (only the data file, row groups and columns asked for).
///
/// `open` checks the metadata against itself and against the data files'
/// footers (row counts, column types and shapes), so a dataset that opens
/// reads without surprises except in the values themselves (PNG decoding,
/// plain-list lengths), which are checked as they are read.
#[derive(Clone, Debug)]
pub struct Dataset {
    root: PathBuf,
    info: Info,
    tasks: Vec<String>,
    episodes: Vec<Episode>,
    stats: Option<BTreeMap<String, FeatureStats>>,
    extras: Option<Vec<Json>>,
    files: Vec<DataFile>,
    /// Episode → index into `files`.
    episode_file: Vec<usize>,
    /// Per episode, its metadata fields beyond LeRobot's (e.g. `success`).
    episode_fields: Vec<serde_json::Map<String, Json>>,
    /// Decoded video frames, bounded (shared by clones).
    cache: SharedCache,
    /// Decoder threads per video (0: the decoder's choice).
    video_threads: usize,
    /// Which decoder reads mp4 video.
    video_backend: VideoBackend,
}

impl Dataset {
    /// Open and validate the dataset at `root`.
    pub fn open(root: impl AsRef<Path>) -> Result<Dataset> {
        let root = root.as_ref().to_path_buf();
        if root.exists() && !root.is_dir() {
            return Err(Error::Usage(format!(
                "{}: is a file, not a dataset directory (a LeRobot dataset is a \
                 directory holding meta/info.json)",
                root.display()
            )));
        }
        if !root.is_dir() {
            return Err(Error::Missing {
                path: root,
                what: "dataset root directory",
            });
        }
        let info_path = root.join(INFO_PATH);
        let text = read_text(&info_path, "dataset info (meta/info.json)")?;
        let info = Info::parse(&text, &info_path)?;

        let v21 = info.is_v21();
        let (tasks_file, episodes_file) = if v21 {
            ("meta/tasks.jsonl", "meta/episodes.jsonl")
        } else {
            ("meta/tasks.parquet", "meta/episodes")
        };
        let tasks = if v21 {
            crate::v21::read_tasks(&root)?
        } else {
            crate::meta_v30::read_tasks(&root.join(TASKS_PATH))?
        };
        if tasks.len() != info.total_tasks {
            return Err(Error::format(
                &info_path,
                "total_tasks",
                format!(
                    "is {}, but {tasks_file} has {} tasks",
                    info.total_tasks,
                    tasks.len()
                ),
            ));
        }

        let (episodes, episode_fields) = if v21 {
            crate::v21::read_episodes(&root, &info, &tasks)?
        } else {
            crate::meta_v30::read_episodes(&root, &info, &tasks)?
        };
        if episodes.len() != info.total_episodes {
            return Err(Error::format(
                &info_path,
                "total_episodes",
                format!(
                    "is {}, but {episodes_file} has {} episodes",
                    info.total_episodes,
                    episodes.len()
                ),
            ));
        }
        let frames = episodes.last().map(|e| e.dataset_to_index).unwrap_or(0);
        if frames != info.total_frames {
            return Err(Error::format(
                &info_path,
                "total_frames",
                format!(
                    "is {}, but the episodes hold {frames} frames",
                    info.total_frames
                ),
            ));
        }

        let (files, episode_file) = check_data_files(&root, &info, &episodes)?;

        let stats_path = root.join(STATS_PATH);
        let stats = match std::fs::read_to_string(&stats_path) {
            Ok(t) => {
                let v: Json = serde_json::from_str(&t).map_err(|e| Error::Json {
                    path: stats_path.clone(),
                    line: None,
                    source: e,
                })?;
                Some(parse_stats_json(&v).map_err(|(f, m)| Error::format(&stats_path, f, m))?)
            }
            // v2.1 keeps only per-episode stats: aggregate them as LeRobot
            // does when it loads such a dataset.
            Err(e) if e.kind() == std::io::ErrorKind::NotFound && v21 => {
                let mut agg = BTreeMap::new();
                for f in &info.features {
                    let parts: Vec<&FeatureStats> = episodes
                        .iter()
                        .filter_map(|e| e.stats.get(&f.name))
                        .collect();
                    if parts.len() == episodes.len()
                        && let Some(s) = crate::stats::aggregate(&parts)
                    {
                        agg.insert(f.name.clone(), s);
                    }
                }
                (!agg.is_empty()).then_some(agg)
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
            Err(e) => return Err(Error::io(&stats_path, e)),
        };

        let side_path = root.join(SIDECAR_PATH);
        let extras = match std::fs::read_to_string(&side_path) {
            Ok(t) => Some(parse_sidecar(&t, &side_path, episodes.len())?),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
            Err(e) if e.kind() == std::io::ErrorKind::InvalidData => {
                return Err(Error::format(&side_path, "", "is not valid UTF-8"));
            }
            Err(e) => return Err(Error::io(&side_path, e)),
        };

        tracing::debug!(
            root = %root.display(),
            episodes = episodes.len(),
            frames,
            files = files.len(),
            version = %info.codebase_version,
            "opened LeRobot dataset"
        );
        Ok(Dataset {
            root,
            info,
            tasks,
            episodes,
            stats,
            extras,
            files,
            episode_file,
            episode_fields,
            cache: std::sync::Arc::new(std::sync::Mutex::new(FrameCache::new(
                DEFAULT_FRAME_CACHE_BYTES,
            ))),
            video_threads: 0,
            video_backend: VideoBackend::Auto,
        })
    }

    /// The dataset root.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// `meta/info.json`.
    pub fn info(&self) -> &Info {
        &self.info
    }

    /// All features, in `info.json` order.
    pub fn features(&self) -> &[FeatureSpec] {
        &self.info.features
    }

    /// The feature called `name`.
    pub fn feature(&self, name: &str) -> Option<&FeatureSpec> {
        self.info.feature(name)
    }

    /// Frames per second.
    pub fn fps(&self) -> u32 {
        self.info.fps
    }

    /// Number of frames.
    pub fn num_frames(&self) -> usize {
        self.info.total_frames
    }

    /// Number of episodes.
    pub fn num_episodes(&self) -> usize {
        self.episodes.len()
    }

    /// Task strings by `task_index`.
    pub fn tasks(&self) -> &[String] {
        &self.tasks
    }

    /// The task string of a `task_index`.
    pub fn task(&self, task_index: i64) -> Option<&str> {
        usize::try_from(task_index)
            .ok()
            .and_then(|i| self.tasks.get(i))
            .map(String::as_str)
    }

    /// All episodes' metadata.
    pub fn episodes(&self) -> &[Episode] {
        &self.episodes
    }

    /// One episode's metadata.
    pub fn episode(&self, episode_index: usize) -> Result<&Episode> {
        self.episodes.get(episode_index).ok_or_else(|| {
            Error::Usage(format!(
                "episode {episode_index} out of range (the dataset has {})",
                self.episodes.len()
            ))
        })
    }

    /// The episode holding the frame with global index `frame`.
    pub fn episode_of(&self, frame: usize) -> Option<usize> {
        let i = self
            .episodes
            .partition_point(|e| e.dataset_to_index <= frame);
        (i < self.episodes.len()).then_some(i)
    }

    /// An episode's metadata fields beyond LeRobot's own (v3.0: extra
    /// scalar columns of `meta/episodes/…`; v2.1: extra keys of
    /// `meta/episodes.jsonl`), e.g. `success`.
    pub fn episode_fields(&self, episode_index: usize) -> Option<&serde_json::Map<String, Json>> {
        self.episode_fields.get(episode_index)
    }

    /// `meta/stats.json`, if the dataset has it.
    pub fn stats(&self) -> Option<&BTreeMap<String, FeatureStats>> {
        self.stats.as_ref()
    }

    /// distal's sidecar entry for an episode (see [`crate::sidecar`]);
    /// `None` when the dataset has no sidecar.
    pub fn episode_extra(&self, episode_index: usize) -> Option<&Json> {
        self.extras.as_ref()?.get(episode_index)
    }

    /// Read one episode's frames. `columns`: feature names to read, or
    /// `None` for every readable feature, video features included (the
    /// default columns always come). Video frames are decoded (see
    /// [`read_frames`](Self::read_frames)).
    pub fn read_episode(&self, episode_index: usize, columns: Option<&[&str]>) -> Result<Frames> {
        let ep = self.episode(episode_index)?;
        self.read_frames(ep.frames(), columns)
    }

    /// Read the frames with global indices in `range` (across episodes and
    /// files).
    ///
    /// Video features are decoded (only those asked for) through the
    /// dataset's bounded frame cache; `None` reads every feature, videos
    /// included. For long sequential reads, [`stream`](Self::stream) keeps
    /// the decoders open between batches.
    pub fn read_frames(&self, range: Range<usize>, columns: Option<&[&str]>) -> Result<Frames> {
        self.read_frames_with(range, columns, &mut VideoPool::default())
    }

    fn read_frames_with(
        &self,
        range: Range<usize>,
        columns: Option<&[&str]>,
        pool: &mut VideoPool,
    ) -> Result<Frames> {
        if range.start > range.end || range.end > self.num_frames() {
            return Err(Error::Usage(format!(
                "frames {range:?} out of range (the dataset has {})",
                self.num_frames()
            )));
        }
        let all = self.select(columns)?;
        let mut out = Frames::default();
        for f in &all {
            out.columns.insert(f.name.clone(), empty_column(f));
        }
        if range.is_empty() {
            return Ok(out);
        }
        let (videos, feats): (Vec<FeatureSpec>, Vec<FeatureSpec>) =
            all.into_iter().partition(|f| f.dtype == Dtype::Video);
        // Files are sorted by their first frame and cover disjoint ranges.
        let start = self
            .files
            .partition_point(|f| f.first + f.rows <= range.start);
        for file in &self.files[start..] {
            if file.first >= range.end {
                break;
            }
            let lo = range.start.max(file.first);
            let hi = range.end.min(file.first + file.rows);
            let part = self.read_file_rows(file, lo - file.first, hi - lo, &feats)?;
            out.append(part);
        }
        for v in &videos {
            let imgs = self.decode_video(v, &out, pool)?;
            out.columns.insert(v.name.clone(), Column::Image(imgs));
        }
        Ok(out)
    }

    /// Stream the frames of `range` in batches of `batch` frames (the last
    /// one shorter), keeping video decoders open so that consecutive
    /// batches decode on without seeking.
    pub fn stream(
        &self,
        range: Range<usize>,
        columns: Option<&[&str]>,
        batch: usize,
    ) -> Result<FrameStream<'_>> {
        if range.start > range.end || range.end > self.num_frames() {
            return Err(Error::Usage(format!(
                "frames {range:?} out of range (the dataset has {})",
                self.num_frames()
            )));
        }
        if batch == 0 {
            return Err(Error::Usage("stream batch size must be positive".into()));
        }
        // Validate the names now rather than on the first batch.
        self.select(columns)?;
        Ok(FrameStream {
            ds: self,
            columns: columns.map(|c| c.iter().map(|s| s.to_string()).collect()),
            next: range.start,
            end: range.end,
            batch,
            pool: VideoPool::default(),
        })
    }

    /// [`stream`](Self::stream) over one episode.
    pub fn stream_episode(
        &self,
        episode_index: usize,
        columns: Option<&[&str]>,
        batch: usize,
    ) -> Result<FrameStream<'_>> {
        let ep = self.episode(episode_index)?;
        self.stream(ep.frames(), columns, batch)
    }

    /// The camera features (`image` and `video`), in `info.json` order.
    pub fn cameras(&self) -> Vec<&FeatureSpec> {
        self.info
            .features
            .iter()
            .filter(|f| f.dtype.is_visual())
            .collect()
    }

    /// The mp4 holding an episode's frames of video feature `key`.
    pub fn video_file(&self, key: &str, episode_index: usize) -> Result<PathBuf> {
        let ep = self.episode(episode_index)?;
        let meta = if self.info.is_v21() {
            "meta/episodes.jsonl"
        } else {
            EPISODES_DIR
        };
        let span = ep.videos.get(key).ok_or_else(|| {
            Error::format(
                self.root.join(meta),
                video_column(key, VIDEO_CHUNK_INDEX),
                format!("episode {episode_index} has no video location for `{key}`"),
            )
        })?;
        let rel = self
            .info
            .video_file(key, span.chunk_index, span.file_index)
            .ok_or_else(|| {
                Error::format(
                    self.root.join(INFO_PATH),
                    "video_path",
                    format!("is null, but `{key}` is a video feature"),
                )
            })?;
        Ok(self.root.join(rel))
    }

    /// Bound the decoded-frame cache (bytes of RGB data; default 256 MiB).
    /// Shared by clones of this dataset. 0 disables it.
    pub fn set_frame_cache_bytes(&self, bytes: usize) {
        self.lock_cache().set_capacity(bytes);
    }

    /// `(frames, bytes)` held by the decoded-frame cache.
    pub fn frame_cache_usage(&self) -> (usize, usize) {
        let c = self.lock_cache();
        (c.len(), c.used_bytes())
    }

    /// Decoder threads per video stream (0, the default: the decoder's
    /// choice, about one per core).
    pub fn with_video_threads(mut self, threads: usize) -> Self {
        self.video_threads = threads;
        self
    }

    /// Which decoder reads mp4 video (default [`VideoBackend::Auto`]:
    /// FFmpeg with the `ffmpeg` feature, else the native one). The frame
    /// cache is shared by clones whatever their decoder.
    pub fn with_video_backend(mut self, backend: VideoBackend) -> Self {
        self.video_backend = backend;
        self
    }

    fn lock_cache(&self) -> std::sync::MutexGuard<'_, FrameCache> {
        // A panic while holding the lock cannot leave the cache
        // inconsistent in a way that matters (worst case: a stale size
        // count), so a poisoned lock is used as is.
        self.cache.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Decode `feat`'s frames for the rows of `frames` (cache first).
    fn decode_video(
        &self,
        feat: &FeatureSpec,
        frames: &Frames,
        pool: &mut VideoPool,
    ) -> Result<Vec<RgbImage>> {
        let key: std::sync::Arc<str> = feat.name.as_str().into();
        let n = frames.len();
        let mut out: Vec<Option<RgbImage>> = vec![None; n];
        {
            let mut c = self.lock_cache();
            for (i, o) in out.iter_mut().enumerate() {
                if let Some(img) = c.get(&(key.clone(), frames.index[i] as usize)) {
                    *o = Some((*img).clone());
                }
            }
        }
        let (h, w) = feat.image_hw().unwrap_or((0, 0));
        // Half a frame period: the nearest frame, never its neighbour.
        let tolerance = 0.5 / f64::from(self.info.fps) - 1e-6;
        let mut i = 0;
        while i < n {
            if out[i].is_some() {
                i += 1;
                continue;
            }
            let ep = frames.episode_index[i] as usize;
            let mut j = i;
            while j < n && frames.episode_index[j] as usize == ep && out[j].is_none() {
                j += 1;
            }
            let path = self.video_file(&feat.name, ep)?;
            let span = &self.episodes[ep].videos[&feat.name];
            let times: Vec<f64> = (i..j)
                .map(|k| span.from_timestamp + f64::from(frames.timestamp[k]))
                .collect();
            if times.windows(2).any(|t| t[1] <= t[0]) {
                return Err(Error::format(
                    self.root.join(&self.files[self.episode_file[ep]].rel),
                    "timestamp",
                    format!("episode {ep}'s timestamps do not increase"),
                ));
            }
            let reader = pool.get(&path, &feat.name, self.video_threads, self.video_backend)?;
            let imgs = reader.frames_at(&times, tolerance)?;
            let mut c = self.lock_cache();
            for (k, img) in (i..j).zip(imgs) {
                if (img.height() as usize, img.width() as usize) != (h, w) {
                    return Err(Error::format(
                        &path,
                        &feat.name,
                        format!(
                            "decoded frames are {}x{} (HxW), info.json's shape is {:?}",
                            img.height(),
                            img.width(),
                            feat.shape
                        ),
                    ));
                }
                c.insert(
                    (key.clone(), frames.index[k] as usize),
                    std::sync::Arc::new(img.clone()),
                );
                out[k] = Some(img);
            }
            i = j;
        }
        Ok(out
            .into_iter()
            .map(|o| o.expect("every row filled"))
            .collect())
    }

    /// Every data file: (relative path, global index of its first row,
    /// rows), in frame order.
    pub(crate) fn data_file_ranges(&self) -> Vec<(String, usize, usize)> {
        self.files
            .iter()
            .map(|f| (f.rel.clone(), f.first, f.rows))
            .collect()
    }

    /// The data file (relative path) holding an episode.
    pub fn episode_data_file(&self, episode_index: usize) -> Result<&str> {
        self.episode(episode_index)?;
        Ok(&self.files[self.episode_file[episode_index]].rel)
    }

    fn select(&self, columns: Option<&[&str]>) -> Result<Vec<FeatureSpec>> {
        let info_path = self.root.join(INFO_PATH);
        match columns {
            None => Ok(self
                .info
                .features
                .iter()
                .filter(|f| !f.is_default() && readable(f))
                .cloned()
                .collect()),
            Some(names) => names
                .iter()
                .filter(|n| !DEFAULT_FEATURES.contains(n))
                .map(|n| {
                    let f = self.feature(n).ok_or_else(|| {
                        Error::format(&info_path, format!("features.{n}"), "no such feature")
                    })?;
                    if !readable(f) {
                        return Err(Error::unsupported(
                            &self.root,
                            *n,
                            format!("reading {} features of shape {:?}", f.dtype, f.shape),
                        ));
                    }
                    Ok(f.clone())
                })
                .collect(),
        }
    }

    fn read_file_rows(
        &self,
        file: &DataFile,
        offset: usize,
        len: usize,
        feats: &[FeatureSpec],
    ) -> Result<Frames> {
        let path = self.root.join(&file.rel);
        let f = File::open(&path).map_err(|e| Error::io(&path, e))?;
        let builder =
            ParquetRecordBatchReaderBuilder::try_new(f).map_err(|e| Error::parquet(&path, e))?;
        let schema = builder.schema().clone();
        let mut names: Vec<&str> = DEFAULT_FEATURES.to_vec();
        names.extend(feats.iter().map(|f| f.name.as_str()));
        let mut roots = Vec::with_capacity(names.len());
        for n in &names {
            let (i, _) = schema
                .column_with_name(n)
                .ok_or_else(|| Error::format(&path, *n, "column missing from the data file"))?;
            roots.push(i);
        }
        // Row groups overlapping [offset, offset + len).
        let md = builder.metadata().clone();
        let mut groups = Vec::new();
        let mut skip = 0usize;
        let mut at = 0usize;
        for (g, rg) in md.row_groups().iter().enumerate() {
            let n = rg.num_rows().max(0) as usize;
            if at + n > offset && at < offset + len {
                if groups.is_empty() {
                    skip = offset - at;
                }
                groups.push(g);
            }
            at += n;
        }
        let mask = ProjectionMask::roots(builder.parquet_schema(), roots);
        let reader = builder
            .with_projection(mask)
            .with_row_groups(groups)
            .with_offset(skip)
            .with_limit(len)
            .with_batch_size(len.clamp(1, 8192))
            .build()
            .map_err(|e| Error::parquet(&path, e))?;
        let mut out = Frames::default();
        for f in feats {
            out.columns.insert(f.name.clone(), empty_column(f));
        }
        let mut row0 = offset;
        for batch in reader {
            let batch = batch.map_err(|e| Error::parquet(&path, e.into()))?;
            decode_batch(&batch, feats, &path, row0, &mut out)?;
            row0 += batch.num_rows();
        }
        // The file's rows must be the frames the metadata says.
        let expect = file.first + offset;
        if out.len() != len
            || out
                .index
                .iter()
                .enumerate()
                .any(|(i, &x)| x != (expect + i) as i64)
        {
            let bad = out
                .index
                .iter()
                .enumerate()
                .find(|(i, x)| **x != (expect + i) as i64)
                .map(|(i, x)| format!("row {} has index {x}, expected {}", offset + i, expect + i))
                .unwrap_or_else(|| format!("read {} rows, expected {len}", out.len()));
            return Err(Error::format(
                &path,
                "index",
                format!("does not match the episode metadata (meta/episodes): {bad}"),
            ));
        }
        Ok(out)
    }
}

/// Whether this crate can read the feature: images, videos (decoded from
/// their mp4) and 1-D numeric/string features. Other dtypes and 2-D+
/// numeric arrays (HF `Array2D`…) open fine but are not read.
fn readable(f: &FeatureSpec) -> bool {
    match f.dtype {
        Dtype::Image => true,
        Dtype::Video => f.image_hw().is_some(),
        Dtype::Float32 | Dtype::Float64 | Dtype::Int64 | Dtype::Bool | Dtype::String => {
            f.shape.len() == 1
        }
        Dtype::Other(_) => false,
    }
}

fn empty_column(f: &FeatureSpec) -> Column {
    let width = f.num_values();
    match f.dtype {
        Dtype::Float32 => Column::Float32 {
            width,
            data: Vec::new(),
        },
        Dtype::Float64 => Column::Float64 {
            width,
            data: Vec::new(),
        },
        Dtype::Int64 => Column::Int64 {
            width,
            data: Vec::new(),
        },
        Dtype::Bool => Column::Bool {
            width,
            data: Vec::new(),
        },
        Dtype::String => Column::String(Vec::new()),
        _ => Column::Image(Vec::new()),
    }
}

fn decode_batch(
    batch: &RecordBatch,
    feats: &[FeatureSpec],
    path: &Path,
    row0: usize,
    out: &mut Frames,
) -> Result<()> {
    let col = |name: &str| {
        batch
            .column_by_name(name)
            .ok_or_else(|| Error::format(path, name, "column missing from the data file"))
    };
    let fmt = |name: &str, m: String| Error::format(path, name, m);
    let n = batch.num_rows();
    for (name, dst) in [
        ("index", &mut out.index),
        ("episode_index", &mut out.episode_index),
        ("frame_index", &mut out.frame_index),
        ("task_index", &mut out.task_index),
    ] {
        let spec = FeatureSpec::new(name, Dtype::Int64, vec![1]);
        prim::<Int64Type>(col(name)?.as_ref(), &spec, path, row0, dst)?;
    }
    let spec = FeatureSpec::new("timestamp", Dtype::Float32, vec![1]);
    prim::<Float32Type>(
        col("timestamp")?.as_ref(),
        &spec,
        path,
        row0,
        &mut out.timestamp,
    )?;

    for f in feats {
        let arr = col(&f.name)?;
        let dst = out.columns.get_mut(&f.name).expect("created per feature");
        match dst {
            Column::Float32 { data, .. } => prim::<Float32Type>(arr.as_ref(), f, path, row0, data)?,
            Column::Float64 { data, .. } => prim::<Float64Type>(arr.as_ref(), f, path, row0, data)?,
            Column::Int64 { data, .. } => prim::<Int64Type>(arr.as_ref(), f, path, row0, data)?,
            Column::Bool { data, .. } => bools(arr.as_ref(), f, path, row0, data)?,
            Column::String(v) => {
                for i in 0..n {
                    v.push(
                        str_at(arr.as_ref(), i)
                            .map_err(|e| fmt(&f.name, format!("row {}: {e}", row0 + i)))?,
                    );
                }
            }
            Column::Image(v) => images(arr.as_ref(), f, path, row0, v)?,
        }
    }
    Ok(())
}

/// The values of a numeric column: a scalar column (shape `[1]`), a
/// fixed-size list or a plain list (each row must have the feature's
/// length).
fn prim<T: ArrowPrimitiveType>(
    arr: &dyn Array,
    f: &FeatureSpec,
    path: &Path,
    row0: usize,
    out: &mut Vec<T::Native>,
) -> Result<()> {
    let d = f.num_values();
    let bad = |m: String| Error::format(path, &f.name, m);
    let leaf = |a: &dyn Array| -> Result<Vec<T::Native>> {
        if a.data_type() != &T::DATA_TYPE {
            return Err(bad(format!(
                "holds {}, info.json says {}",
                a.data_type(),
                f.dtype
            )));
        }
        if a.null_count() > 0 {
            return Err(bad("has null values".into()));
        }
        Ok(a.as_primitive::<T>().values().to_vec())
    };
    if arr.null_count() > 0 {
        let i = (0..arr.len()).find(|&i| arr.is_null(i)).unwrap_or(0);
        return Err(bad(format!("row {} is null", row0 + i)));
    }
    match arr.data_type() {
        DataType::FixedSizeList(_, n) => {
            if *n as usize != d {
                return Err(bad(format!(
                    "rows have {n} values, info.json's shape {:?} needs {d}",
                    f.shape
                )));
            }
            out.extend(leaf(arr.as_fixed_size_list().values().as_ref())?);
        }
        DataType::List(_) | DataType::LargeList(_) => {
            let (offsets, values): (Vec<usize>, _) = match arr.data_type() {
                DataType::List(_) => {
                    let l = arr.as_list::<i32>();
                    (
                        l.value_offsets().iter().map(|&o| o as usize).collect(),
                        l.values().clone(),
                    )
                }
                _ => {
                    let l = arr.as_list::<i64>();
                    (
                        l.value_offsets().iter().map(|&o| o as usize).collect(),
                        l.values().clone(),
                    )
                }
            };
            for (i, w) in offsets.windows(2).enumerate() {
                if w[1] - w[0] != d {
                    return Err(bad(format!(
                        "row {} has {} values, info.json's shape {:?} needs {d}",
                        row0 + i,
                        w[1] - w[0],
                        f.shape
                    )));
                }
            }
            let (a, b) = (offsets[0], offsets[offsets.len() - 1]);
            out.extend(leaf(values.slice(a, b - a).as_ref())?);
        }
        _ => {
            if d != 1 {
                return Err(bad(format!(
                    "is a scalar column ({}), info.json's shape is {:?}",
                    arr.data_type(),
                    f.shape
                )));
            }
            out.extend(leaf(arr)?);
        }
    }
    Ok(())
}

fn bools(
    arr: &dyn Array,
    f: &FeatureSpec,
    path: &Path,
    row0: usize,
    out: &mut Vec<bool>,
) -> Result<()> {
    let d = f.num_values();
    let bad = |m: String| Error::format(path, &f.name, m);
    let leaf = |a: &dyn Array, out: &mut Vec<bool>| -> Result<()> {
        if a.data_type() != &DataType::Boolean {
            return Err(bad(format!("holds {}, info.json says bool", a.data_type())));
        }
        if a.null_count() > 0 {
            return Err(bad("has null values".into()));
        }
        out.extend(a.as_boolean().iter().map(|x| x.unwrap_or(false)));
        Ok(())
    };
    match arr.data_type() {
        DataType::Boolean if d == 1 => leaf(arr, out),
        DataType::FixedSizeList(_, n) if *n as usize == d => {
            leaf(arr.as_fixed_size_list().values().as_ref(), out)
        }
        DataType::List(_) | DataType::LargeList(_) | DataType::FixedSizeList(_, _) => {
            for i in 0..arr.len() {
                let (v, _) =
                    flatten_row(arr, i).map_err(|e| bad(format!("row {}: {e}", row0 + i)))?;
                if v.len() != d {
                    return Err(bad(format!(
                        "row {} has {} values, info.json's shape {:?} needs {d}",
                        row0 + i,
                        v.len(),
                        f.shape
                    )));
                }
                out.extend(v.iter().map(|&x| x != 0.0));
            }
            Ok(())
        }
        other => Err(bad(format!(
            "holds {other}, info.json says bool {:?}",
            f.shape
        ))),
    }
}

fn images(
    arr: &dyn Array,
    f: &FeatureSpec,
    path: &Path,
    row0: usize,
    out: &mut Vec<RgbImage>,
) -> Result<()> {
    let bad = |m: String| Error::format(path, &f.name, m);
    let DataType::Struct(_) = arr.data_type() else {
        return Err(bad(format!(
            "holds {}, an image column is struct<bytes, path>",
            arr.data_type()
        )));
    };
    let s = arr.as_struct();
    let bytes = s
        .column_by_name("bytes")
        .ok_or_else(|| bad("image struct has no `bytes` field".into()))?;
    let (h, w) = f.image_hw().unwrap_or((0, 0));
    for i in 0..s.len() {
        let row = row0 + i;
        if s.is_null(i) || bytes.is_null(i) {
            return Err(Error::unsupported(
                path,
                &f.name,
                format!(
                    "row {row}: image not embedded (null bytes; external image files are not supported)"
                ),
            ));
        }
        let b: &[u8] = match bytes.data_type() {
            DataType::Binary => bytes.as_binary::<i32>().value(i),
            DataType::LargeBinary => bytes.as_binary::<i64>().value(i),
            DataType::BinaryView => bytes.as_binary_view().value(i),
            other => return Err(bad(format!("image `bytes` is {other}, expected binary"))),
        };
        let img = decode_png(b).map_err(|e| bad(format!("row {row}: {e}")))?;
        if (img.height() as usize, img.width() as usize) != (h, w) {
            return Err(bad(format!(
                "row {row}: image is {}x{} (HxW), info.json's shape is {:?}",
                img.height(),
                img.width(),
                f.shape
            )));
        }
        out.push(img);
    }
    Ok(())
}

fn read_text(path: &Path, what: &'static str) -> Result<String> {
    std::fs::read_to_string(path).map_err(|e| Error::open(path, what, e))
}

/// Group episodes by data file and check each file's footer against them.
fn check_data_files(
    root: &Path,
    info: &Info,
    episodes: &[Episode],
) -> Result<(Vec<DataFile>, Vec<usize>)> {
    let mut by_file: BTreeMap<(usize, usize), Vec<usize>> = BTreeMap::new();
    for (i, e) in episodes.iter().enumerate() {
        by_file
            .entry((e.data_chunk_index, e.data_file_index))
            .or_default()
            .push(i);
    }
    let mut files = Vec::new();
    for ((c, f), eps) in &by_file {
        let rel = data_rel(info, *c, *f);
        let path = root.join(&rel);
        // Episodes of a file are consecutive: one frame range.
        let first = episodes[eps[0]].dataset_from_index;
        let mut to = first;
        for &i in eps {
            if episodes[i].dataset_from_index != to {
                return Err(Error::format(
                    root.join(EPISODES_DIR),
                    "data/file_index",
                    format!(
                        "the episodes in {rel} are not consecutive (episode {i} starts at {}, expected {to})",
                        episodes[i].dataset_from_index
                    ),
                ));
            }
            to = episodes[i].dataset_to_index;
        }
        let file = match File::open(&path) {
            Ok(f) => f,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Err(Error::Missing {
                    path,
                    what: "data file named by the episode metadata",
                });
            }
            Err(e) => return Err(Error::io(&path, e)),
        };
        let b =
            ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| Error::parquet(&path, e))?;
        let rows = b.metadata().file_metadata().num_rows().max(0) as usize;
        if rows != to - first {
            return Err(Error::format(
                &path,
                "dataset_from_index/dataset_to_index",
                format!(
                    "the file has {rows} rows, the episode metadata puts {} frames in it (episodes {}..={}, frames {first}..{to})",
                    to - first,
                    eps[0],
                    eps[eps.len() - 1]
                ),
            ));
        }
        let schema = b.schema();
        for feat in &info.features {
            check_column(&path, feat, schema)?;
        }
        files.push(DataFile { rel, first, rows });
    }
    files.sort_by_key(|f| f.first);
    let episode_file = episodes
        .iter()
        .map(|e| {
            let rel = data_rel(info, e.data_chunk_index, e.data_file_index);
            files.iter().position(|f| f.rel == rel).unwrap_or(0)
        })
        .collect();
    Ok((files, episode_file))
}

/// The data file of `(chunk, file)`: v3.0 `(chunk_index, file_index)`,
/// v2.1 `(episode_chunk, episode_index)`.
fn data_rel(info: &Info, chunk: usize, file: usize) -> String {
    if info.is_v21() {
        info.data_file_v21(file)
    } else {
        info.data_file(chunk, file)
    }
}

/// A data file's column for `feat` has the type and shape `info.json` says.
fn check_column(path: &Path, feat: &FeatureSpec, schema: &SchemaRef) -> Result<()> {
    if !readable(feat) || feat.dtype == Dtype::Video {
        return Ok(());
    }
    let Some((_, fld)) = schema.column_with_name(&feat.name) else {
        return Err(Error::format(
            path,
            &feat.name,
            "column missing from the data file",
        ));
    };
    let dt = fld.data_type();
    let bad = |m: String| Err(Error::format(path, &feat.name, m));
    let leaf_ok = |t: &DataType| match feat.dtype {
        Dtype::Float32 => t == &DataType::Float32,
        Dtype::Float64 => t == &DataType::Float64,
        Dtype::Int64 => t == &DataType::Int64,
        Dtype::Bool => t == &DataType::Boolean,
        Dtype::String => matches!(t, DataType::Utf8 | DataType::LargeUtf8 | DataType::Utf8View),
        _ => false,
    };
    let d = feat.num_values();
    match (&feat.dtype, dt) {
        (Dtype::Image, DataType::Struct(fields)) => {
            match fields
                .iter()
                .find(|f| f.name() == "bytes")
                .map(|f| f.data_type())
            {
                Some(DataType::Binary | DataType::LargeBinary | DataType::BinaryView) => Ok(()),
                _ => bad(format!(
                    "holds {dt}, an image column is struct<bytes: binary, path: string>"
                )),
            }
        }
        (Dtype::Image, _) => bad(format!(
            "holds {dt}, an image column is struct<bytes: binary, path: string>"
        )),
        (_, DataType::FixedSizeList(child, n)) => {
            if !leaf_ok(child.data_type()) {
                bad(format!("holds {dt}, info.json says {}", feat.dtype))
            } else if *n as usize != d {
                bad(format!(
                    "rows have {n} values, info.json's shape {:?} needs {d}",
                    feat.shape
                ))
            } else {
                Ok(())
            }
        }
        (_, DataType::List(child) | DataType::LargeList(child)) => {
            if leaf_ok(child.data_type()) {
                Ok(())
            } else {
                bad(format!("holds {dt}, info.json says {}", feat.dtype))
            }
        }
        (_, t) => {
            if !leaf_ok(t) {
                bad(format!("holds {dt}, info.json says {}", feat.dtype))
            } else if d != 1 {
                bad(format!(
                    "is a scalar column, info.json's shape is {:?}",
                    feat.shape
                ))
            } else {
                Ok(())
            }
        }
    }
}
