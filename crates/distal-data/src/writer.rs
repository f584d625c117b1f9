//! [`DatasetWriter`]: record episodes into a LeRobot v3.0 dataset.

use std::collections::HashMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::{
    ArrayRef, BinaryArray, BooleanArray, FixedSizeListArray, Float32Array, Float64Array,
    Int64Array, RecordBatch, StringArray, StructArray,
};
use arrow_schema::{Field, Schema, SchemaRef};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use parquet::schema::types::ColumnPath;
use serde_json::Value as Json;

use crate::arrowutil::{column_type, element, hf_features_json, image_fields};
use crate::episode::{EpisodeRecord, VideoSpan};
use crate::error::{Error, Result};
use crate::feature::{Dtype, FeatureSpec, default_feature_specs};
use crate::fsutil::{create_file, write_bytes};
use crate::imagecodec::{PngCompression, decode_png, encode_png};
use crate::info::next_file;
use crate::info::{
    CODEBASE_VERSION, DEFAULT_CHUNKS_SIZE, DEFAULT_DATA_FILE_SIZE_IN_MB, DEFAULT_DATA_PATH,
    DEFAULT_VIDEO_FILE_SIZE_IN_MB, DEFAULT_VIDEO_PATH, INFO_PATH, Info, STATS_PATH, TASKS_PATH,
    to_json_4,
};
use crate::meta_v30::{EpisodeTableLayout, write_episodes, write_tasks};
use crate::sidecar::{SIDECAR_PATH, sidecar_text};
use crate::stats::{
    FeatureStats, MinMaxKind, aggregate, image_sample_indices, image_stats, numeric_stats,
    stats_json,
};
use crate::value::{Frame, RgbImage, Value};
use crate::videocodec::VideoCodec;
use crate::videoenc::VideoEncoder;

/// One video feature's output: the mp4 being written and where it is.
struct VideoOut {
    name: String,
    encoder: Option<VideoEncoder>,
    /// `(chunk_index, file_index)` of the open (or next) file.
    at: (usize, usize),
}

/// How the writer lays out files. The defaults are LeRobot's.
#[derive(Clone, Debug)]
pub struct WriterOptions {
    /// Start a new data (and episode-metadata) file when the current one
    /// would pass this size (LeRobot's `data_files_size_in_mb`, 100).
    /// Fractions are allowed (tests use tiny limits).
    pub data_files_size_in_mb: f64,
    /// Files per `chunk-NNN` directory (LeRobot's `chunks_size`, 1000).
    pub chunks_size: usize,
    /// PNG effort for image features.
    pub png_compression: PngCompression,
    /// Store image features as mp4 video (LeRobot's `video` dtype, one
    /// mp4 per camera shared by many episodes) instead of PNG in the
    /// parquet. `None` (the default): PNG in parquet. Encoding needs the
    /// `ffmpeg` feature: without it, [`DatasetWriter::create_with`] fails
    /// with an error naming the feature.
    pub video: Option<VideoCodec>,
}

impl Default for WriterOptions {
    fn default() -> Self {
        WriterOptions {
            data_files_size_in_mb: DEFAULT_DATA_FILE_SIZE_IN_MB,
            chunks_size: DEFAULT_CHUNKS_SIZE,
            png_compression: PngCompression::default(),
            video: None,
        }
    }
}

/// Buffered values of one feature for the episode being recorded.
enum Buf {
    F32(Vec<f32>),
    F64(Vec<f64>),
    I64(Vec<i64>),
    Bool(Vec<bool>),
    Str(Vec<String>),
    Png(Vec<Vec<u8>>),
    /// Frames of a feature stored as video, encoded at save time.
    Raw(Vec<RgbImage>),
}

impl Buf {
    fn for_feature(f: &FeatureSpec) -> Buf {
        match f.dtype {
            Dtype::Float32 => Buf::F32(Vec::new()),
            Dtype::Float64 => Buf::F64(Vec::new()),
            Dtype::Int64 => Buf::I64(Vec::new()),
            Dtype::Bool => Buf::Bool(Vec::new()),
            Dtype::String => Buf::Str(Vec::new()),
            // validate_for_writing() rejects the others before this.
            _ => Buf::Png(Vec::new()),
        }
    }

    fn clear(&mut self) {
        match self {
            Buf::F32(v) => v.clear(),
            Buf::F64(v) => v.clear(),
            Buf::I64(v) => v.clear(),
            Buf::Bool(v) => v.clear(),
            Buf::Str(v) => v.clear(),
            Buf::Png(v) => v.clear(),
            Buf::Raw(v) => v.clear(),
        }
    }
}

struct OpenFile {
    writer: ArrowWriter<File>,
    path: PathBuf,
    frames: usize,
}

/// Writes a LeRobot v3.0 dataset (images in parquet).
///
/// Everything goes to a hidden sibling directory of `root`, which
/// [`finish`](Self::finish) renames into place; a writer that is dropped or
/// fails leaves nothing under `root`.
///
/// ```no_run
/// use distal_data::{DatasetWriter, FeatureSpec, Frame, RgbImage};
/// let mut w = DatasetWriter::create(
///     "out/my_dataset",
///     10,
///     Some("tabletop"),
///     vec![
///         FeatureSpec::float32("observation.state", 2).with_names(&["x", "y"]),
///         FeatureSpec::image("observation.images.cam", 8, 8),
///         FeatureSpec::float32("action", 2),
///         FeatureSpec::bool("next.success", 1),
///     ],
/// )?;
/// for t in 0..5 {
///     w.add_frame(
///         Frame::new()
///             .with("observation.state", [t as f32, 0.0])
///             .with("observation.images.cam", RgbImage::new(8, 8, vec![t as u8; 192])?)
///             .with("action", [0.1f32, -0.1])
///             .with("next.success", t == 4),
///     )?;
/// }
/// w.save_episode_with_extra("push the block", serde_json::json!({"success": true}))?;
/// w.finish()?;
/// # Ok::<(), distal_data::Error>(())
/// ```
pub struct DatasetWriter {
    root: PathBuf,
    tmp: Option<PathBuf>,
    options: WriterOptions,
    info: Info,
    /// The caller's features (no defaults), in order.
    user: Vec<FeatureSpec>,
    schema: SchemaRef,
    props: WriterProperties,
    bufs: Vec<Buf>,
    frame_tasks: Vec<Option<String>>,
    /// As LeRobot keeps them until the episode is saved: f64
    /// (`frame_index / fps`), stored as float32, stats from the f64.
    timestamps: Vec<f64>,
    open: Option<OpenFile>,
    next_file: (usize, usize),
    tasks: Vec<String>,
    task_index: HashMap<String, usize>,
    episodes: Vec<EpisodeRecord>,
    extras: Vec<Option<Json>>,
    total_frames: usize,
    failed: bool,
    videos: Vec<VideoOut>,
}

impl std::fmt::Debug for DatasetWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DatasetWriter")
            .field("root", &self.root)
            .field("episodes", &self.episodes.len())
            .field("frames", &self.total_frames)
            .finish_non_exhaustive()
    }
}

impl DatasetWriter {
    /// Start a dataset at `root` with LeRobot's default layout. `features`
    /// are the caller's; `timestamp`, `frame_index`, `episode_index`,
    /// `index` and `task_index` are added.
    pub fn create(
        root: impl AsRef<Path>,
        fps: u32,
        robot_type: Option<&str>,
        features: Vec<FeatureSpec>,
    ) -> Result<Self> {
        Self::create_with(root, fps, robot_type, features, WriterOptions::default())
    }

    /// [`create`](Self::create) with explicit options.
    pub fn create_with(
        root: impl AsRef<Path>,
        fps: u32,
        robot_type: Option<&str>,
        features: Vec<FeatureSpec>,
        options: WriterOptions,
    ) -> Result<Self> {
        let root = root.as_ref().to_path_buf();
        if fps == 0 {
            return Err(Error::Usage("fps must be positive".into()));
        }
        if options.data_files_size_in_mb.is_nan()
            || options.data_files_size_in_mb <= 0.0
            || options.chunks_size == 0
        {
            return Err(Error::Usage(
                "data_files_size_in_mb and chunks_size must be positive".into(),
            ));
        }
        if features.is_empty() {
            return Err(Error::Usage("declare at least one feature".into()));
        }
        for (i, f) in features.iter().enumerate() {
            f.validate_for_writing().map_err(|e| match e {
                Error::Unsupported { field, message, .. } => Error::Unsupported {
                    path: root.clone(),
                    field,
                    message,
                },
                e => e,
            })?;
            if features[..i].iter().any(|g| g.name == f.name) {
                return Err(Error::input(&f.name, "declared twice"));
            }
        }
        if let Some(codec) = options.video
            && !crate::VideoBackend::FFMPEG_BUILT
            && features.iter().any(|f| f.dtype == Dtype::Image)
        {
            // Fail before anything is written (no temporary directory).
            return Err(crate::video::needs_ffmpeg(&format!(
                "writing image features as video ({} mp4, WriterOptions::video)",
                codec.info_name()
            )));
        }
        match std::fs::read_dir(&root) {
            Ok(mut it) => {
                if it.next().is_some() {
                    return Err(Error::Exists { path: root });
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotADirectory => {
                return Err(Error::Exists { path: root });
            }
            Err(e) => return Err(Error::io(&root, e)),
        }
        let tmp = make_temp_dir(&root)?;

        let as_video = |f: &FeatureSpec| options.video.is_some() && f.dtype == Dtype::Image;
        let mut all: Vec<FeatureSpec> = features
            .iter()
            .map(|f| {
                let Some(codec) = options.video.filter(|_| as_video(f)) else {
                    return f.clone();
                };
                let (h, w) = f.image_hw().expect("validated image shape");
                let mut v = f.clone();
                v.dtype = Dtype::Video;
                v.extra.retain(|(k, _)| k != "info");
                v.extra.push((
                    "info".into(),
                    serde_json::json!({
                        "video.height": h,
                        "video.width": w,
                        "video.codec": codec.info_name(),
                        "video.pix_fmt": "yuv420p",
                        "video.is_depth_map": false,
                        "video.fps": fps,
                        "video.channels": 3,
                        "has_audio": false,
                    }),
                ));
                v
            })
            .collect();
        all.extend(default_feature_specs());
        let in_parquet: Vec<FeatureSpec> = all
            .iter()
            .filter(|f| f.dtype != Dtype::Video)
            .cloned()
            .collect();
        let videos: Vec<VideoOut> = all
            .iter()
            .filter(|f| f.dtype == Dtype::Video)
            .map(|f| VideoOut {
                name: f.name.clone(),
                encoder: None,
                at: (0, 0),
            })
            .collect();
        let fields: Vec<Field> = in_parquet
            .iter()
            .map(|f| {
                Field::new(
                    &f.name,
                    column_type(f).expect("validated writable feature"),
                    true,
                )
            })
            .collect();
        let mut md = HashMap::new();
        md.insert("huggingface".to_string(), hf_features_json(&in_parquet));
        let schema = Arc::new(Schema::new_with_metadata(fields, md));

        let mut props = WriterProperties::builder()
            .set_compression(Compression::SNAPPY)
            .set_created_by(format!("distal-data {}", env!("CARGO_PKG_VERSION")));
        for f in &features {
            if f.dtype == Dtype::Image && !as_video(f) {
                props = props.set_column_dictionary_enabled(
                    ColumnPath::new(vec![f.name.clone(), "bytes".into()]),
                    false,
                );
            }
        }

        let info = Info {
            codebase_version: CODEBASE_VERSION.to_string(),
            robot_type: robot_type.map(str::to_string),
            total_episodes: 0,
            total_frames: 0,
            total_tasks: 0,
            chunks_size: options.chunks_size,
            data_files_size_in_mb: options.data_files_size_in_mb,
            video_files_size_in_mb: DEFAULT_VIDEO_FILE_SIZE_IN_MB,
            fps,
            splits: Default::default(),
            data_path: DEFAULT_DATA_PATH.to_string(),
            video_path: (!videos.is_empty()).then(|| DEFAULT_VIDEO_PATH.to_string()),
            features: all,
            extra: Default::default(),
        };
        tracing::debug!(root = %root.display(), tmp = %tmp.display(), "creating LeRobot v3.0 dataset");
        Ok(DatasetWriter {
            bufs: features
                .iter()
                .map(|f| {
                    if as_video(f) {
                        Buf::Raw(Vec::new())
                    } else {
                        Buf::for_feature(f)
                    }
                })
                .collect(),
            videos,
            user: features,
            root,
            tmp: Some(tmp),
            options,
            info,
            schema,
            props: props.build(),
            frame_tasks: Vec::new(),
            timestamps: Vec::new(),
            open: None,
            next_file: (0, 0),
            tasks: Vec::new(),
            task_index: HashMap::new(),
            episodes: Vec::new(),
            extras: Vec::new(),
            total_frames: 0,
            failed: false,
        })
    }

    /// Roll video files over at this size (LeRobot's
    /// `video_files_size_in_mb`, 200); before the first episode only.
    pub fn set_video_files_size_in_mb(&mut self, mb: f64) -> Result<()> {
        if !self.episodes.is_empty() || mb.is_nan() || mb <= 0.0 {
            return Err(Error::Usage(
                "video_files_size_in_mb: a positive size, before the first episode".into(),
            ));
        }
        self.info.video_files_size_in_mb = mb;
        Ok(())
    }

    /// The features as they will appear in `info.json` (yours, then
    /// LeRobot's defaults).
    pub fn features(&self) -> &[FeatureSpec] {
        &self.info.features
    }

    /// Frames added to the episode being recorded.
    pub fn pending_frames(&self) -> usize {
        self.timestamps.len()
    }

    /// Episodes saved so far.
    pub fn num_episodes(&self) -> usize {
        self.episodes.len()
    }

    /// Frames saved so far.
    pub fn num_frames(&self) -> usize {
        self.total_frames
    }

    fn check_live(&self) -> Result<()> {
        if self.failed {
            return Err(Error::Usage(
                "the writer failed earlier; drop it (nothing is left under root)".into(),
            ));
        }
        Ok(())
    }

    /// Append a frame to the current episode. The frame must give a value
    /// for every declared feature and nothing else; on error nothing is
    /// added.
    pub fn add_frame(&mut self, frame: Frame) -> Result<()> {
        self.check_live()?;
        for name in frame.values.keys() {
            if !self.user.iter().any(|f| &f.name == name) {
                let why = if crate::feature::DEFAULT_FEATURES.contains(&name.as_str()) {
                    "is filled in by the writer"
                } else {
                    "is not a declared feature"
                };
                return Err(Error::input(name, why));
            }
        }
        // Validate and encode everything before touching the buffers.
        let mut pngs: Vec<Option<Vec<u8>>> = Vec::with_capacity(self.user.len());
        for f in &self.user {
            let v = frame
                .values
                .get(&f.name)
                .ok_or_else(|| Error::input(&f.name, "missing from the frame"))?;
            let n = f.num_values();
            let len_ok = |len: usize| {
                if len == n {
                    Ok(())
                } else {
                    Err(Error::input(
                        &f.name,
                        format!(
                            "has {len} values, the feature's shape {:?} needs {n}",
                            f.shape
                        ),
                    ))
                }
            };
            let mismatch = || {
                Error::input(
                    &f.name,
                    format!("got a {} value for a {} feature", v.kind(), f.dtype),
                )
            };
            let mut png = None;
            match (&f.dtype, v) {
                (Dtype::Float32, Value::Float32(x)) => len_ok(x.len())?,
                (Dtype::Float64, Value::Float64(x)) => len_ok(x.len())?,
                (Dtype::Int64, Value::Int64(x)) => len_ok(x.len())?,
                (Dtype::Bool, Value::Bool(x)) => len_ok(x.len())?,
                (Dtype::String, Value::String(_)) => {}
                (Dtype::Image, Value::Image(img)) => {
                    let (h, w) = f.image_hw().expect("validated image shape");
                    if (img.height() as usize, img.width() as usize) != (h, w) {
                        return Err(Error::input(
                            &f.name,
                            format!(
                                "image is {}x{} (HxW), the feature's shape is {:?}",
                                img.height(),
                                img.width(),
                                f.shape
                            ),
                        ));
                    }
                    if self.options.video.is_none() {
                        png = Some(encode_png(img, self.options.png_compression).map_err(|e| {
                            Error::input(&f.name, format!("PNG encoding failed: {e}"))
                        })?);
                    }
                }
                _ => return Err(mismatch()),
            }
            pngs.push(png);
        }
        if let Some(t) = frame.timestamp
            && !t.is_finite()
        {
            return Err(Error::input(
                "timestamp",
                format!("must be finite, got {t}"),
            ));
        }
        let frame_index = self.timestamps.len();
        let Frame {
            mut values,
            task,
            timestamp,
        } = frame;
        for ((f, buf), png) in self.user.iter().zip(&mut self.bufs).zip(pngs) {
            let v = values.remove(&f.name).expect("checked above");
            match (buf, v) {
                (Buf::F32(b), Value::Float32(x)) => b.extend_from_slice(&x),
                (Buf::F64(b), Value::Float64(x)) => b.extend_from_slice(&x),
                (Buf::I64(b), Value::Int64(x)) => b.extend_from_slice(&x),
                (Buf::Bool(b), Value::Bool(x)) => b.extend_from_slice(&x),
                (Buf::Str(b), Value::String(x)) => b.push(x),
                (Buf::Png(b), Value::Image(_)) => b.push(png.expect("encoded above")),
                (Buf::Raw(b), Value::Image(img)) => b.push(img),
                _ => unreachable!("types checked above"),
            }
        }
        self.timestamps
            .push(timestamp.map_or_else(|| frame_index as f64 / self.info.fps as f64, f64::from));
        self.frame_tasks.push(task);
        Ok(())
    }

    /// Discard the frames of the current episode.
    pub fn clear_episode(&mut self) {
        for b in &mut self.bufs {
            b.clear();
        }
        self.timestamps.clear();
        self.frame_tasks.clear();
    }

    /// Save the frames added since the last save as one episode; frames
    /// without their own task get `task`. Returns the episode index.
    pub fn save_episode(&mut self, task: &str) -> Result<usize> {
        self.save(task, None)
    }

    /// [`save_episode`](Self::save_episode), and record `extra` (a JSON
    /// object) for this episode in distal's sidecar
    /// `meta/distal_episodes.jsonl` (see [`crate::sidecar`]).
    pub fn save_episode_with_extra(&mut self, task: &str, extra: Json) -> Result<usize> {
        let Json::Object(mut m) = extra else {
            return Err(Error::Usage(format!(
                "episode extra must be a JSON object, got {extra}"
            )));
        };
        let ep = self.episodes.len();
        match m.get("episode_index") {
            None => {}
            Some(v) if v.as_u64() == Some(ep as u64) => {}
            Some(v) => {
                return Err(Error::Usage(format!(
                    "episode extra has episode_index {v}, but this episode is {ep}"
                )));
            }
        }
        m.insert("episode_index".into(), Json::from(ep));
        self.save(task, Some(Json::Object(m)))
    }

    fn save(&mut self, task: &str, extra: Option<Json>) -> Result<usize> {
        self.check_live()?;
        let len = self.timestamps.len();
        if len == 0 {
            return Err(Error::Usage(
                "save_episode: no frames were added since the last save".into(),
            ));
        }
        let r = self.save_inner(task, extra, len);
        if r.is_err() {
            self.failed = true;
        }
        r
    }

    fn save_inner(&mut self, task: &str, extra: Option<Json>, len: usize) -> Result<usize> {
        let ep = self.episodes.len();
        let from = self.total_frames;
        let (ep_tasks, task_idx) = self.assign_tasks(task);
        let index_cols = index_columns(ep, from, len, task_idx);
        let stats = self.episode_stats(&index_cols)?;
        let batch = self.episode_batch(&index_cols)?;
        let (chunk, file) = self.write_data(&batch, len)?;
        let videos = self.encode_videos(len)?;

        self.episodes.push(EpisodeRecord {
            tasks: ep_tasks,
            length: len,
            chunk,
            file,
            from,
            stats,
            videos,
        });
        self.extras.push(extra);
        self.total_frames += len;
        self.clear_episode();
        tracing::debug!(episode = ep, frames = len, "saved episode");
        Ok(ep)
    }

    /// The episode's distinct tasks in first-appearance order (frames
    /// without their own task get `task`), and every frame's task index;
    /// new tasks join the dataset's task table.
    fn assign_tasks(&mut self, task: &str) -> (Vec<String>, Vec<i64>) {
        let mut ep_tasks: Vec<String> = Vec::new();
        let mut task_idx = Vec::with_capacity(self.frame_tasks.len());
        for t in &self.frame_tasks {
            let t = t.as_deref().unwrap_or(task);
            if !ep_tasks.iter().any(|x| x == t) {
                ep_tasks.push(t.to_string());
            }
            let i = match self.task_index.get(t) {
                Some(&i) => i,
                None => {
                    let i = self.tasks.len();
                    self.tasks.push(t.to_string());
                    self.task_index.insert(t.to_string(), i);
                    i
                }
            };
            task_idx.push(i as i64);
        }
        (ep_tasks, task_idx)
    }

    /// The episode's data columns in schema order: the caller's features
    /// (video features are not in the parquet), then the defaults.
    fn episode_batch(&self, index_cols: &[Vec<i64>; 4]) -> Result<RecordBatch> {
        let mut cols: Vec<ArrayRef> = Vec::with_capacity(self.info.features.len());
        for (f, buf) in self.user.iter().zip(&self.bufs) {
            let d = f.num_values();
            cols.push(match buf {
                Buf::F32(v) => vector_array(Arc::new(Float32Array::from(v.clone())), d),
                Buf::F64(v) => vector_array(Arc::new(Float64Array::from(v.clone())), d),
                Buf::I64(v) => vector_array(Arc::new(Int64Array::from(v.clone())), d),
                Buf::Bool(v) => vector_array(Arc::new(BooleanArray::from(v.clone())), d),
                Buf::Str(v) => Arc::new(StringArray::from(v.clone())),
                Buf::Png(v) => {
                    let paths: Vec<String> =
                        (0..v.len()).map(|i| format!("frame-{i:06}.png")).collect();
                    let bytes = BinaryArray::from_iter_values(v.iter().map(|b| b.as_slice()));
                    Arc::new(StructArray::new(
                        image_fields(),
                        vec![
                            Arc::new(bytes) as ArrayRef,
                            Arc::new(StringArray::from(paths)) as ArrayRef,
                        ],
                        None,
                    ))
                }
                Buf::Raw(_) => continue,
            });
        }
        let ts32: Vec<f32> = self.timestamps.iter().map(|&t| t as f32).collect();
        cols.push(Arc::new(Float32Array::from(ts32)));
        for c in index_cols {
            cols.push(Arc::new(Int64Array::from(c.clone())));
        }
        RecordBatch::try_new(self.schema.clone(), cols)
            .map_err(|e| Error::Usage(format!("internal: building the episode's columns: {e}")))
    }

    /// The episode's stats, in `info.features` order, features with stats
    /// only: numeric features over every frame, images and videos over the
    /// sampled frames (LeRobot's), then the defaults.
    fn episode_stats(
        &self,
        index_cols: &[Vec<i64>; 4],
    ) -> Result<Vec<(String, FeatureStats, MinMaxKind)>> {
        let as_f64 = |v: &[i64]| v.iter().map(|&x| x as f64).collect::<Vec<_>>();
        let mut stats = Vec::new();
        for (f, buf) in self.user.iter().zip(&self.bufs) {
            let d = f.num_values();
            let (s, kind) = match buf {
                Buf::F32(v) => {
                    let x: Vec<f64> = v.iter().map(|&x| x as f64).collect();
                    (numeric_stats(&x, d, true), MinMaxKind::Float)
                }
                Buf::F64(v) => (numeric_stats(v, d, false), MinMaxKind::Float),
                Buf::I64(v) => (numeric_stats(&as_f64(v), d, false), MinMaxKind::Int),
                Buf::Bool(v) => {
                    let x: Vec<f64> = v.iter().map(|&x| if x { 1.0 } else { 0.0 }).collect();
                    (numeric_stats(&x, d, false), MinMaxKind::Bool)
                }
                Buf::Str(_) => continue,
                Buf::Png(v) => {
                    let mut sampled = Vec::new();
                    for i in image_sample_indices(v.len()) {
                        sampled.push(decode_png(&v[i]).map_err(|e| {
                            Error::input(&f.name, format!("re-decoding frame {i} for stats: {e}"))
                        })?);
                    }
                    (image_stats(&sampled), MinMaxKind::Float)
                }
                Buf::Raw(v) => {
                    // LeRobot's video stats: the sampled frames before
                    // encoding, as for images.
                    let sampled: Vec<RgbImage> = image_sample_indices(v.len())
                        .into_iter()
                        .map(|i| v[i].clone())
                        .collect();
                    (image_stats(&sampled), MinMaxKind::Float)
                }
            };
            stats.push((f.name.clone(), s, kind));
        }
        let mut defaults = crate::feature::DEFAULT_FEATURES.into_iter();
        let mut push = |s, kind| {
            let name = defaults.next().expect("one name per default column");
            stats.push((name.to_string(), s, kind));
        };
        push(numeric_stats(&self.timestamps, 1, false), MinMaxKind::Float);
        for c in index_cols {
            push(numeric_stats(&as_f64(c), 1, false), MinMaxKind::Int);
        }
        Ok(stats)
    }

    /// Writes the episode's rows to the open data file, first rolling over
    /// to a new file the way LeRobot does: when the current file's size
    /// plus this episode at the file's average frame size would reach the
    /// limit. Returns the file's `(chunk_index, file_index)`.
    fn write_data(&mut self, batch: &RecordBatch, len: usize) -> Result<(usize, usize)> {
        let limit = self.options.data_files_size_in_mb * 1024.0 * 1024.0;
        if let Some(open) = &self.open
            && open.frames > 0
        {
            let size = open.writer.bytes_written() as f64;
            let per_frame = size / open.frames as f64;
            if size + per_frame * len as f64 >= limit {
                self.close_data_file()?;
            }
        }
        if self.open.is_none() {
            let (c, f) = self.next_file;
            let rel = self.info.data_file(c, f);
            let path = self.tmp_path().join(&rel);
            let file = create_file(&path)?;
            let writer = ArrowWriter::try_new(file, self.schema.clone(), Some(self.props.clone()))
                .map_err(|e| Error::parquet(&path, e))?;
            tracing::debug!(file = %rel, "opened data file");
            self.open = Some(OpenFile {
                writer,
                path,
                frames: 0,
            });
        }
        let open = self.open.as_mut().expect("opened above");
        open.writer
            .write(batch)
            .and_then(|_| open.writer.flush())
            .map_err(|e| Error::parquet(&open.path, e))?;
        open.frames += len;
        Ok(self.next_file)
    }

    /// Append the episode's frames of every video feature to its mp4
    /// (rolling over to a new file at `video_files_size_in_mb`, as LeRobot
    /// does); returns each feature's (chunk, file, from, to). Without the
    /// `ffmpeg` feature no encoder can exist (`videoenc_none.rs`): the
    /// code after one is used is then unreachable, and `create_with`
    /// refuses video options before any.
    #[cfg_attr(not(feature = "ffmpeg"), allow(unreachable_code))]
    fn encode_videos(&mut self, len: usize) -> Result<Vec<VideoSpan>> {
        let fps = self.info.fps;
        let limit = self.info.video_files_size_in_mb * 1024.0 * 1024.0;
        let tmp = self.tmp_path().to_path_buf();
        let mut out = Vec::with_capacity(self.videos.len());
        for (f, buf) in self.user.iter().zip(&self.bufs) {
            let Buf::Raw(frames) = buf else { continue };
            let vo = self
                .videos
                .iter_mut()
                .find(|v| v.name == f.name)
                .expect("a video output per video feature");
            if let Some(enc) = &vo.encoder
                && enc.frames() > 0
                && enc.bytes() as f64 >= limit
            {
                vo.encoder.take().expect("checked").finish()?;
                vo.at = next_file(vo.at, self.options.chunks_size);
            }
            if vo.encoder.is_none() {
                let rel = self
                    .info
                    .video_file(&f.name, vo.at.0, vo.at.1)
                    .expect("video_path set when there are videos");
                let (h, w) = f.image_hw().expect("validated image shape");
                vo.encoder = Some(VideoEncoder::create(
                    &tmp.join(rel),
                    &f.name,
                    self.options
                        .video
                        .expect("video features only with a codec"),
                    w as u32,
                    h as u32,
                    fps,
                )?);
            }
            let enc = vo.encoder.as_mut().expect("opened above");
            let from = enc.frames() as f64 / f64::from(fps);
            for img in frames {
                enc.push(img)?;
            }
            out.push(VideoSpan {
                chunk_index: vo.at.0,
                file_index: vo.at.1,
                from_timestamp: from,
                to_timestamp: from + len as f64 / f64::from(fps),
            });
        }
        Ok(out)
    }

    fn tmp_path(&self) -> &Path {
        self.tmp.as_deref().expect("temp dir lives until finish")
    }

    fn close_data_file(&mut self) -> Result<()> {
        if let Some(open) = self.open.take() {
            open.writer
                .close()
                .map_err(|e| Error::parquet(&open.path, e))?;
            self.next_file = next_file(self.next_file, self.options.chunks_size);
        }
        Ok(())
    }

    /// Write the metadata and move the dataset into place at `root`.
    /// Returns `root`.
    pub fn finish(mut self) -> Result<PathBuf> {
        self.check_live()?;
        if !self.timestamps.is_empty() {
            return Err(Error::Usage(format!(
                "finish: {} frames were added but not saved (call save_episode or clear_episode)",
                self.timestamps.len()
            )));
        }
        if self.episodes.is_empty() {
            return Err(Error::Usage(
                "finish: no episodes were saved (LeRobot cannot load an empty dataset)".into(),
            ));
        }
        let r = self.finish_inner();
        if r.is_err() {
            self.failed = true;
        }
        r
    }

    fn finish_inner(&mut self) -> Result<PathBuf> {
        self.close_data_file()?;
        for v in &mut self.videos {
            if let Some(enc) = v.encoder.take() {
                enc.finish()?;
            }
        }
        let tmp = self.tmp_path().to_path_buf();

        // meta/tasks.parquet
        write_tasks(&tmp.join(TASKS_PATH), &self.tasks)?;

        // meta/episodes/chunk-*/file-*.parquet
        let videos: Vec<&str> = self.videos.iter().map(|v| v.name.as_str()).collect();
        let layout = EpisodeTableLayout {
            videos: &videos,
            file_limit_bytes: self.options.data_files_size_in_mb * 1024.0 * 1024.0,
            chunks_size: self.options.chunks_size,
        };
        write_episodes(&tmp, &self.episodes, &layout)?;

        // meta/stats.json
        let mut agg = Vec::new();
        for (i, f) in self.info.features.iter().enumerate() {
            if !f.dtype.has_stats() {
                continue;
            }
            let parts: Vec<&FeatureStats> = self
                .episodes
                .iter()
                .filter_map(|e| {
                    e.stats
                        .iter()
                        .find(|(n, _, _)| n == &f.name)
                        .map(|(_, s, _)| s)
                })
                .collect();
            let kind = self.episodes[0]
                .stats
                .iter()
                .find(|(n, _, _)| n == &f.name)
                .map(|(_, _, k)| *k)
                .unwrap_or(MinMaxKind::Float);
            if let Some(s) = aggregate(&parts) {
                agg.push((self.info.features[i].name.clone(), s, kind));
            }
        }
        write_bytes(
            &tmp.join(STATS_PATH),
            to_json_4(&stats_json(&agg)).as_bytes(),
        )?;

        // meta/distal_episodes.jsonl (only when some episode has extras)
        if self.extras.iter().any(Option::is_some) {
            let text = sidecar_text(&self.extras);
            write_bytes(&tmp.join(SIDECAR_PATH), text.as_bytes())?;
        }

        // meta/info.json, last.
        self.info.total_episodes = self.episodes.len();
        self.info.total_frames = self.total_frames;
        self.info.total_tasks = self.tasks.len();
        self.info
            .splits
            .insert("train".into(), format!("0:{}", self.episodes.len()));
        write_bytes(&tmp.join(INFO_PATH), self.info.to_json().as_bytes())?;

        // Into place.
        crate::fsutil::move_into_place(&tmp, &self.root)?;
        self.tmp = None;
        tracing::info!(
            root = %self.root.display(),
            episodes = self.episodes.len(),
            frames = self.total_frames,
            tasks = self.tasks.len(),
            "wrote LeRobot v3.0 dataset"
        );
        Ok(self.root.clone())
    }
}

impl Drop for DatasetWriter {
    fn drop(&mut self) {
        if let Some(tmp) = self.tmp.take() {
            // Close the open file handles before removing the directory.
            self.open = None;
            self.videos.clear();
            if let Err(e) = std::fs::remove_dir_all(&tmp) {
                tracing::warn!(tmp = %tmp.display(), error = %e, "could not remove the unfinished dataset");
            } else {
                tracing::debug!(root = %self.root.display(), "discarded unfinished dataset");
            }
        }
    }
}

/// The integer default columns of episode `ep` (`len` frames from global
/// frame `from`): `frame_index`, `episode_index`, `index`, `task_index`.
fn index_columns(ep: usize, from: usize, len: usize, task_idx: Vec<i64>) -> [Vec<i64>; 4] {
    [
        (0..len as i64).collect(),
        vec![ep as i64; len],
        (from as i64..(from + len) as i64).collect(),
        task_idx,
    ]
}

/// Wrap flat values as a scalar column (`d == 1`) or a fixed-size list.
fn vector_array(values: ArrayRef, d: usize) -> ArrayRef {
    if d == 1 {
        values
    } else {
        let field = element(values.data_type().clone());
        Arc::new(FixedSizeListArray::new(field, d as i32, values, None))
    }
}

pub(crate) fn make_temp_dir(root: &Path) -> Result<PathBuf> {
    let parent = match root.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    std::fs::create_dir_all(&parent).map_err(|e| Error::io(&parent, e))?;
    let name = root
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "dataset".into());
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.subsec_nanos())
        .unwrap_or(0);
    for attempt in 0..100u32 {
        let p = parent.join(format!(
            ".{name}.distal-tmp-{}-{nanos:x}-{attempt}",
            std::process::id()
        ));
        match std::fs::create_dir(&p) {
            Ok(()) => return Ok(p),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            // Named by the output, not by its hidden temporary.
            Err(e) => return Err(Error::io(root, e)),
        }
    }
    Err(Error::Usage(format!(
        "could not create a temporary directory beside {}",
        root.display()
    )))
}
