//! Video features: decode mp4 (AV1, H.264, anything the system's FFmpeg
//! decodes) to RGB8 frames through `ffmpeg-next`, and a bounded frame
//! cache.
//!
//! Frames are looked up as LeRobot does: the frame of an episode at
//! timestamp `t` is the frame of its mp4 whose presentation time
//! (`pts × time_base`) is nearest to `from_timestamp + t` (v3.0: many
//! episodes per file; v2.1: `from_timestamp = 0`). A frame counts as found
//! when it is within half a frame period of the requested time; otherwise
//! the read fails naming the file and the feature.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, Once};

use ff::format::Pixel;
use ff::software::scaling;
use ffmpeg_next as ff;

use crate::error::{Error, Result};
use crate::value::RgbImage;

/// How far ahead of the decoder's position a request may be and still be
/// reached by decoding on instead of seeking (seconds).
const DECODE_ON_S: f64 = 2.0;

pub(crate) fn init() {
    static INIT: Once = Once::new();
    INIT.call_once(|| {
        // Registers nothing on FFmpeg >= 4 but is the documented entry
        // point; quiet FFmpeg's own stderr logging (errors come back as
        // values).
        let _ = ff::init();
        ff::util::log::set_level(ff::util::log::Level::Fatal);
    });
}

/// An RGB/YUV converter that may move between threads.
pub(crate) struct Scaler(pub(crate) scaling::Context);

// SAFETY: `scaling::Context` wraps an `SwsContext*` that this value owns
// exclusively (created by `sws_getContext`, freed on drop, never shared or
// aliased). libswscale keeps no thread-local or thread-affine state in it;
// FFmpeg only forbids *concurrent* use of one context, and `Scaler` is not
// `Sync`, so it is only ever used through `&mut` from one thread at a time.
// Moving it to another thread is therefore sound.
unsafe impl Send for Scaler {}

/// An open mp4: demuxer, decoder and RGB converter for its first video
/// stream, with the decode position kept so that consecutive requests
/// decode on without seeking.
pub(crate) struct VideoReader {
    path: PathBuf,
    field: String,
    input: ff::format::context::Input,
    stream: usize,
    time_base: f64,
    decoder: ff::decoder::Video,
    scaler: Option<(Pixel, u32, u32, Scaler)>,
    /// Reused decoder output and RGB buffers (no allocation per frame).
    frame: ff::frame::Video,
    rgb: ff::frame::Video,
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
    /// Open `path` (named `field` in errors); `threads` decoder threads
    /// (0: FFmpeg's choice).
    pub(crate) fn open(path: &Path, field: &str, threads: usize) -> Result<Self> {
        init();
        let bad = |m: String| Error::format(path, field, m);
        if !path.is_file() {
            return Err(Error::Missing {
                path: path.to_path_buf(),
                what: "video file named by the episode metadata",
            });
        }
        let input = ff::format::input(&path).map_err(|e| bad(format!("cannot open video: {e}")))?;
        let st = input
            .streams()
            .best(ff::media::Type::Video)
            .ok_or_else(|| bad("the file has no video stream".into()))?;
        let stream = st.index();
        let tb = st.time_base();
        if tb.denominator() == 0 {
            return Err(bad("video stream has a zero time base".into()));
        }
        let time_base = f64::from(tb.numerator()) / f64::from(tb.denominator());
        let mut ctx = ff::codec::context::Context::from_parameters(st.parameters())
            .map_err(|e| bad(format!("video codec parameters: {e}")))?;
        ctx.set_threading(ff::codec::threading::Config {
            kind: ff::codec::threading::Type::Frame,
            count: threads,
            ..Default::default()
        });
        let decoder = ctx
            .decoder()
            .video()
            .map_err(|e| bad(format!("no decoder for this video's codec: {e}")))?;
        Ok(VideoReader {
            path: path.to_path_buf(),
            field: field.to_string(),
            input,
            stream,
            time_base,
            decoder,
            scaler: None,
            frame: ff::frame::Video::empty(),
            rgb: ff::frame::Video::empty(),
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
        let us = (t.max(0.0) * 1e6).floor() as i64;
        // The last keyframe at or before `t`.
        self.input
            .seek(us, ..us + 1)
            .map_err(|e| self.err(format!("seek to {t:.4} s failed: {e}")))?;
        self.decoder.flush();
        self.pending.clear();
        self.position = None;
        self.eof = false;
        Ok(())
    }

    /// Decode one more frame into `pending`; false at the end of the file.
    fn decode_one(&mut self) -> Result<bool> {
        loop {
            match self.decoder.receive_frame(&mut self.frame) {
                Ok(()) => {
                    let pts = self
                        .frame
                        .timestamp()
                        .or(self.frame.pts())
                        .ok_or_else(|| self.err("decoded frame has no timestamp".into()))?;
                    let t = pts as f64 * self.time_base;
                    let img = self.convert_rgb()?;
                    self.decoded += 1;
                    self.position = Some(t);
                    self.pending.push_back((t, img));
                    return Ok(true);
                }
                Err(ff::Error::Eof) => return Ok(false),
                Err(ff::Error::Other { errno }) if errno == ff::util::error::EAGAIN => {}
                Err(e) => return Err(self.err(format!("video decode failed: {e}"))),
            }
            if self.eof {
                return Ok(false);
            }
            // Feed the next packet of our stream (or EOF).
            let mut fed = false;
            for (s, packet) in self.input.packets() {
                if s.index() == self.stream {
                    self.decoder.send_packet(&packet).map_err(|e| {
                        Error::format(&self.path, &self.field, format!("corrupt video data: {e}"))
                    })?;
                    fed = true;
                    break;
                }
            }
            if !fed {
                self.eof = true;
                self.decoder
                    .send_eof()
                    .map_err(|e| self.err(format!("video decode failed at the end: {e}")))?;
            }
        }
    }

    fn convert_rgb(&mut self) -> Result<RgbImage> {
        let frame = &self.frame;
        let (fmt, w, h) = (frame.format(), frame.width(), frame.height());
        if w == 0 || h == 0 {
            return Err(self.err("decoded an empty frame".into()));
        }
        if !matches!(&self.scaler, Some((f, ww, hh, _)) if *f == fmt && *ww == w && *hh == h) {
            let sc = scaling::Context::get(fmt, w, h, Pixel::RGB24, w, h, scaling::Flags::BILINEAR)
                .map_err(|e| self.err(format!("cannot convert {fmt:?} to RGB: {e}")))?;
            self.scaler = Some((fmt, w, h, Scaler(sc)));
            self.rgb = ff::frame::Video::empty();
        }
        let (_, _, _, sc) = self.scaler.as_mut().expect("set above");
        let rgb = &mut self.rgb;
        sc.0.run(&self.frame, rgb).map_err(|e| {
            Error::format(
                &self.path,
                &self.field,
                format!("RGB conversion failed: {e}"),
            )
        })?;
        let stride = rgb.stride(0);
        let row = w as usize * 3;
        let src = rgb.data(0);
        let data = if stride == row {
            src[..row * h as usize].to_vec()
        } else {
            let mut data = Vec::with_capacity(row * h as usize);
            for y in 0..h as usize {
                data.extend_from_slice(&src[y * stride..y * stride + row]);
            }
            data
        };
        RgbImage::new(w, h, data)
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
/// `threads` decoder threads (0: FFmpeg's choice) and return how many
/// there were; the frames are dropped (for benchmarks and checks).
pub fn decode_all_frames(path: &Path, threads: usize) -> Result<u64> {
    VideoReader::open(path, "video", threads)?.decode_all()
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
