//! Video features: decode mp4 to RGB8 frames, and a bounded frame cache.
//!
//! Two decoders ([`VideoBackend`]):
//!
//! - **native** (always built, the default without the `ffmpeg` feature):
//!   mp4 demuxing with `re_mp4`, AV1 with `re_rav1d` (dav1d's Rust port,
//!   8-bit, built without assembly) and H.264 with OpenH264 (its bundled
//!   source), then the same YUV → RGB conversion as FFmpeg's libswscale
//!   (`native.rs`, `yuv.rs`). No system library. With the `ffmpeg`
//!   feature it reads H.264 only ([`VideoBackend::NATIVE_AV1`]).
//! - **ffmpeg** (the `ffmpeg` feature, then the default): the system
//!   FFmpeg through `ffmpeg-next`, for every codec it has (`ffmpeg.rs`).
//!
//! Frames are looked up as LeRobot does: the frame of an episode at
//! timestamp `t` is the frame of its mp4 whose presentation time
//! (`pts × time_base`) is nearest to `from_timestamp + t` (v3.0: many
//! episodes per file; v2.1: `from_timestamp = 0`). A frame counts as found
//! when it is within half a frame period of the requested time; otherwise
//! the read fails naming the file and the feature.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use crate::error::{Error, Result};
use crate::value::RgbImage;

#[cfg(feature = "ffmpeg")]
pub(crate) mod ffmpeg;
mod native;
pub(crate) mod yuv;

/// How far ahead of the decoder's position a request may be and still be
/// reached by decoding on instead of seeking (seconds).
const DECODE_ON_S: f64 = 2.0;

/// Which decoder reads mp4 video.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum VideoBackend {
    /// FFmpeg when distal-data is built with its `ffmpeg` feature, else
    /// [`VideoBackend::Native`].
    #[default]
    Auto,
    /// Pure Rust demuxing, `rav1d` (AV1, 8-bit; not in builds with the
    /// `ffmpeg` feature) and OpenH264 (H.264): no system library.
    Native,
    /// The system FFmpeg (every codec it has); needs the `ffmpeg` feature.
    Ffmpeg,
}

impl VideoBackend {
    /// Whether this build has the FFmpeg decoder (the `ffmpeg` feature).
    pub const FFMPEG_BUILT: bool = cfg!(feature = "ffmpeg");

    /// Whether the native decoder reads AV1 in this build: not with the
    /// `ffmpeg` feature, which leaves rav1d out (rav1d defines dav1d's C
    /// symbols, which would take the place of the system libdav1d that
    /// FFmpeg calls); FFmpeg decodes AV1 there.
    pub const NATIVE_AV1: bool = !Self::FFMPEG_BUILT;

    /// The decoder `Auto` stands for in this build.
    pub fn resolve(self) -> VideoBackend {
        match self {
            VideoBackend::Auto if Self::FFMPEG_BUILT => VideoBackend::Ffmpeg,
            VideoBackend::Auto => VideoBackend::Native,
            b => b,
        }
    }

    /// `native` or `ffmpeg` (after [`resolve`](Self::resolve)).
    pub fn name(self) -> &'static str {
        match self.resolve() {
            VideoBackend::Ffmpeg => "ffmpeg",
            _ => "native",
        }
    }
}

impl std::str::FromStr for VideoBackend {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "auto" => Ok(VideoBackend::Auto),
            "native" | "rust" => Ok(VideoBackend::Native),
            "ffmpeg" => Ok(VideoBackend::Ffmpeg),
            other => Err(format!(
                "unknown video decoder {other:?} (auto, native or ffmpeg)"
            )),
        }
    }
}

/// The error for FFmpeg-only work in a build without the `ffmpeg` feature.
#[cfg_attr(feature = "ffmpeg", allow(dead_code))]
pub(crate) fn needs_ffmpeg(what: &str) -> Error {
    Error::Usage(format!(
        "{what} needs distal-data's `ffmpeg` feature, which this build lacks: \
         rebuild with `cargo build --release --features ffmpeg` (the system \
         FFmpeg dev packages are needed; see the README)"
    ))
}

/// One decoder's frames in presentation order.
enum Source {
    Native(Box<native::NativeSource>),
    #[cfg(feature = "ffmpeg")]
    Ffmpeg(Box<ffmpeg::FfmpegSource>),
}

impl Source {
    /// Restart at the last keyframe at or before `t` seconds.
    fn seek(&mut self, t: f64) -> Result<()> {
        match self {
            Source::Native(s) => s.seek(t),
            #[cfg(feature = "ffmpeg")]
            Source::Ffmpeg(s) => s.seek(t),
        }
    }

    /// The next frame (presentation time in seconds, RGB8); `None` at the
    /// end of the file.
    fn next_frame(&mut self) -> Result<Option<(f64, RgbImage)>> {
        match self {
            Source::Native(s) => s.next_frame(),
            #[cfg(feature = "ffmpeg")]
            Source::Ffmpeg(s) => s.next_frame(),
        }
    }
}

/// An open mp4: one decoder's frames of its first video stream, with the
/// decode position kept so that consecutive requests decode on without
/// seeking.
pub(crate) struct VideoReader {
    path: PathBuf,
    field: String,
    source: Source,
    /// Decoded frames not consumed yet, in presentation order.
    pending: VecDeque<(f64, RgbImage)>,
    /// Presentation time of the last decoded frame.
    position: Option<f64>,
    eof: bool,
    /// Frames decoded so far (for benchmarks).
    pub(crate) decoded: u64,
}

impl std::fmt::Debug for VideoReader {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VideoReader")
            .field("path", &self.path)
            .field("position", &self.position)
            .finish_non_exhaustive()
    }
}

impl VideoReader {
    /// Open `path` (named `field` in errors) with `backend`; `threads`
    /// decoder threads (0: the decoder's choice).
    pub(crate) fn open(
        path: &Path,
        field: &str,
        threads: usize,
        backend: VideoBackend,
    ) -> Result<Self> {
        if !path.is_file() {
            return Err(Error::Missing {
                path: path.to_path_buf(),
                what: "video file named by the episode metadata",
            });
        }
        let source = match backend.resolve() {
            #[cfg(feature = "ffmpeg")]
            VideoBackend::Ffmpeg => {
                Source::Ffmpeg(Box::new(ffmpeg::FfmpegSource::open(path, field, threads)?))
            }
            #[cfg(not(feature = "ffmpeg"))]
            VideoBackend::Ffmpeg => return Err(needs_ffmpeg("the FFmpeg video decoder")),
            _ => Source::Native(Box::new(native::NativeSource::open(path, field, threads)?)),
        };
        Ok(VideoReader {
            path: path.to_path_buf(),
            field: field.to_string(),
            source,
            pending: VecDeque::new(),
            position: None,
            eof: false,
            decoded: 0,
        })
    }

    fn err(&self, m: String) -> Error {
        Error::format(&self.path, &self.field, m)
    }

    fn seek(&mut self, t: f64) -> Result<()> {
        self.source.seek(t)?;
        self.pending.clear();
        self.position = None;
        self.eof = false;
        Ok(())
    }

    /// Decode one more frame into `pending`; false at the end of the file.
    fn decode_one(&mut self) -> Result<bool> {
        if self.eof {
            return Ok(false);
        }
        match self.source.next_frame()? {
            Some((t, img)) => {
                self.decoded += 1;
                self.position = Some(t);
                self.pending.push_back((t, img));
                Ok(true)
            }
            None => {
                self.eof = true;
                Ok(false)
            }
        }
    }
    /// The frames presented nearest to each time in `times` (seconds into
    /// the file, ascending), each within `tolerance` seconds.
    pub(crate) fn frames_at(&mut self, times: &[f64], tolerance: f64) -> Result<Vec<RgbImage>> {
        let mut out = Vec::with_capacity(times.len());
        let Some(&first) = times.first() else {
            return Ok(out);
        };
        let near = match self.position {
            // Decoding on reaches it: it is not behind what we decoded
            // (or still pending) and not far ahead.
            Some(p) => {
                let behind = self.pending.front().map_or(p, |(t, _)| *t).min(p);
                first >= behind - tolerance && first <= p + DECODE_ON_S
            }
            None => !self.eof && first <= DECODE_ON_S && self.decoded == 0,
        };
        if !near {
            self.seek(first - tolerance)?;
        }
        let mut retried = near;
        let mut i = 0;
        while i < times.len() {
            let t = times[i];
            // Drop frames before the wanted one.
            while self
                .pending
                .front()
                .is_some_and(|(p, _)| *p < t - tolerance)
            {
                self.pending.pop_front();
            }
            match self.pending.front() {
                Some((p, img)) if *p <= t + tolerance => {
                    out.push(img.clone());
                    i += 1;
                }
                Some((p, _)) => {
                    let p = *p;
                    if !retried {
                        // The seek overshot (bad index): decode from the start.
                        retried = true;
                        self.seek(0.0)?;
                        continue;
                    }
                    return Err(self.err(format!(
                        "no frame at {t:.4} s (the nearest decoded one is at {p:.4} s)"
                    )));
                }
                None => {
                    if !self.decode_one()? {
                        let end = self
                            .position
                            .map(|p| format!("{p:.4} s"))
                            .unwrap_or("no frame".into());
                        return Err(self.err(format!(
                            "no frame at {t:.4} s: the video ends (last frame at {end})"
                        )));
                    }
                }
            }
        }
        Ok(out)
    }

    /// Decode every frame from the current position to the end (for
    /// benchmarks): returns how many.
    pub(crate) fn decode_all(&mut self) -> Result<u64> {
        let start = self.decoded;
        while self.decode_one()? {
            self.pending.clear();
        }
        Ok(self.decoded - start)
    }
}

/// Decode every frame of the first video stream of `path` to RGB8 with
/// `threads` decoder threads (0: the decoder's choice) and return how many
/// there were; the frames are dropped (for benchmarks and checks). Uses
/// [`VideoBackend::Auto`].
pub fn decode_all_frames(path: &Path, threads: usize) -> Result<u64> {
    decode_all_frames_with(path, threads, VideoBackend::Auto)
}

/// [`decode_all_frames`] with the given decoder.
pub fn decode_all_frames_with(path: &Path, threads: usize, backend: VideoBackend) -> Result<u64> {
    VideoReader::open(path, "video", threads, backend)?.decode_all()
}

/// Every frame of the first video stream of `path`, decoded to RGB8 with
/// `backend`, with its presentation time in seconds (for checks: it holds
/// all of them in memory).
pub fn decode_frames_with(path: &Path, backend: VideoBackend) -> Result<Vec<(f64, RgbImage)>> {
    let mut r = VideoReader::open(path, "video", 1, backend)?;
    let mut out = Vec::new();
    while r.decode_one()? {
        out.extend(r.pending.drain(..));
    }
    Ok(out)
}

/// A bounded least-recently-used cache of decoded video frames, keyed by
/// (feature, global frame index). Shared by clones of a
/// [`crate::Dataset`].
#[derive(Debug, Default)]
pub(crate) struct FrameCache {
    capacity: usize,
    used: usize,
    tick: u64,
    map: HashMap<(Arc<str>, usize), (Arc<RgbImage>, u64)>,
    order: BTreeMap<u64, (Arc<str>, usize)>,
}

impl FrameCache {
    pub(crate) fn new(capacity_bytes: usize) -> Self {
        FrameCache {
            capacity: capacity_bytes,
            ..Default::default()
        }
    }

    pub(crate) fn set_capacity(&mut self, bytes: usize) {
        self.capacity = bytes;
        self.evict();
    }

    pub(crate) fn used_bytes(&self) -> usize {
        self.used
    }

    pub(crate) fn len(&self) -> usize {
        self.map.len()
    }

    pub(crate) fn get(&mut self, key: &(Arc<str>, usize)) -> Option<Arc<RgbImage>> {
        self.tick += 1;
        let tick = self.tick;
        let (img, t) = self.map.get_mut(key)?;
        self.order.remove(t);
        *t = tick;
        self.order.insert(tick, key.clone());
        Some(img.clone())
    }

    pub(crate) fn insert(&mut self, key: (Arc<str>, usize), img: Arc<RgbImage>) {
        let size = img.as_bytes().len();
        if size > self.capacity {
            return;
        }
        self.tick += 1;
        if let Some((old, t)) = self.map.remove(&key) {
            self.order.remove(&t);
            self.used -= old.as_bytes().len();
        }
        self.used += size;
        self.order.insert(self.tick, key.clone());
        self.map.insert(key, (img, self.tick));
        self.evict();
    }

    fn evict(&mut self) {
        while self.used > self.capacity {
            let Some((_, key)) = self.order.pop_first() else {
                break;
            };
            if let Some((img, _)) = self.map.remove(&key) {
                self.used -= img.as_bytes().len();
            }
        }
    }
}

/// Default frame-cache size: 256 MiB.
pub const DEFAULT_FRAME_CACHE_BYTES: usize = 256 << 20;

pub(crate) type SharedCache = Arc<Mutex<FrameCache>>;

#[cfg(test)]
mod tests {
    use super::*;

    fn img(v: u8) -> Arc<RgbImage> {
        Arc::new(RgbImage::new(2, 2, vec![v; 12]).unwrap())
    }

    #[test]
    fn cache_is_bounded_and_lru() {
        let mut c = FrameCache::new(36); // three 12-byte frames
        let k = |i| (Arc::<str>::from("cam"), i);
        for i in 0..3 {
            c.insert(k(i), img(i as u8));
        }
        assert_eq!(c.len(), 3);
        assert!(c.get(&k(0)).is_some()); // 0 is now the most recent
        c.insert(k(3), img(3));
        assert_eq!(c.len(), 3);
        assert!(c.get(&k(1)).is_none(), "least recently used evicted");
        assert!(c.get(&k(0)).is_some() && c.get(&k(3)).is_some());
        assert!(c.used_bytes() <= 36);
        c.set_capacity(12);
        assert_eq!(c.len(), 1);
        c.insert(k(9), Arc::new(RgbImage::new(4, 4, vec![0; 48]).unwrap()));
        assert!(
            c.get(&k(9)).is_none(),
            "a frame larger than the cache is not kept"
        );
    }
}
