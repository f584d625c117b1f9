//! The native decoder (no system library): mp4 demuxing with `re_mp4`,
//! AV1 with `re_rav1d` (dav1d's Rust port; this build: 8-bit, no
//! assembly), H.264 with OpenH264 (its bundled source), and libswscale's
//! YUV → RGB conversion (`yuv.rs`).
//!
//! Presentation times follow FFmpeg's mov demuxer: a sample's time is its
//! composition time less the media time of the track's first edit (plus a
//! leading empty edit), and frames before the edit (negative times) are
//! decoded but not returned.

use std::cmp::Reverse;
use std::collections::{BinaryHeap, VecDeque};
use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};

use openh264::decoder::{DecodedYUV, Decoder as H264Decoder, DecoderConfig, Flush};
use openh264::formats::YUVSource;
use re_mp4::{Mp4, StsdBoxContent, TrackKind};
#[cfg(not(feature = "ffmpeg"))]
use re_rav1d::dav1d;

use super::yuv::YuvToRgb;
use crate::error::{Error, Result};
use crate::value::RgbImage;

/// One sample (an access unit) of the video track, in decode order.
#[derive(Clone, Copy, Debug)]
struct Sample {
    offset: u64,
    size: usize,
    /// Presentation time in the track's timescale (FFmpeg's pts).
    pts: i64,
    sync: bool,
}

enum Codec {
    #[cfg(not(feature = "ffmpeg"))]
    Av1(dav1d::Decoder),
    H264(H264),
}

/// OpenH264 with the mp4's parameter sets, fed Annex B access units.
struct H264 {
    decoder: H264Decoder,
    /// Bytes of each NAL unit's length prefix in the samples (avcC).
    length_size: usize,
    /// SPS and PPS with start codes, sent before the first sample after
    /// opening or seeking.
    params: Vec<u8>,
    send_params: bool,
    /// Presentation times of the samples sent whose frames have not come
    /// out yet: OpenH264 returns frames in presentation order, one per
    /// sample, so each frame takes the smallest.
    waiting: BinaryHeap<Reverse<i64>>,
}

pub(crate) struct NativeSource {
    path: PathBuf,
    field: String,
    file: File,
    samples: Vec<Sample>,
    /// The next sample to send to the decoder.
    next: usize,
    codec: Codec,
    out: Output,
    /// Whether the decoder was drained after the last sample.
    drained: bool,
    /// Reused buffers: a sample's bytes (H.264) and its Annex B form.
    buf: Vec<u8>,
    annexb: Vec<u8>,
}

/// Where decoded frames go.
struct Output {
    conv: YuvToRgb,
    timescale: f64,
    /// Decoded frames not returned yet, in presentation order.
    ready: VecDeque<(f64, RgbImage)>,
}

impl Output {
    /// Queue a frame, unless it is presented before the edit list starts.
    fn push(&mut self, pts: i64, img: RgbImage) {
        if pts >= 0 {
            self.ready.push_back((pts as f64 / self.timescale, img));
        }
    }
}

/// The first video track's codec, samples and timescale.
struct Track {
    codec: TrackCodec,
    samples: Vec<Sample>,
    timescale: u64,
}

enum TrackCodec {
    Av1,
    H264 { length_size: usize, params: Vec<u8> },
}

fn read_track(path: &Path, field: &str, file: &File) -> Result<Track> {
    let bad = |m: String| Error::format(path, field, m);
    let size = file.metadata().map_err(|e| Error::io(path, e))?.len();
    let mut reader = BufReader::new(file);
    // re_mp4 checks box and table sizes against the file; a panic on some
    // input it did not foresee still becomes an error naming the file.
    let mp4 = catch_unwind(AssertUnwindSafe(|| Mp4::read(&mut reader, size)))
        .map_err(|_| bad("cannot open video: the mp4 demuxer failed on this file".into()))?
        .map_err(|e| bad(format!("cannot open video: {e}")))?;
    let track = mp4
        .tracks()
        .values()
        .find(|t| t.kind == Some(TrackKind::Video))
        .ok_or_else(|| bad("the file has no video stream".into()))?;
    if track.timescale == 0 {
        return Err(bad("video stream has a zero time base".into()));
    }
    let trak = track.trak(&mp4);
    let codec = match &trak.mdia.minf.stbl.stsd.contents {
        StsdBoxContent::Av01(_) => TrackCodec::Av1,
        StsdBoxContent::Avc1(avc) => {
            let c = &avc.avcc.contents;
            let mut params = Vec::new();
            for nal in c
                .sequence_parameter_sets
                .iter()
                .chain(&c.picture_parameter_sets)
            {
                params.extend_from_slice(&[0, 0, 0, 1]);
                params.extend_from_slice(&nal.bytes);
            }
            TrackCodec::H264 {
                length_size: usize::from(c.length_size_minus_one & 3) + 1,
                params,
            }
        }
        other => {
            let name = other.codec_string().unwrap_or_else(|| "unknown".into());
            return Err(Error::unsupported(
                path,
                field,
                format!(
                    "video codec {name}: the native decoder reads AV1 and H.264; \
                     distal-data's `ffmpeg` feature decodes every codec FFmpeg has"
                ),
            ));
        }
    };
    // FFmpeg's times: composition time less the first edit's media time.
    // re_mp4 gives composition times shifted so that the smallest is 0;
    // undo that shift (from the first sample, whose raw decode time is 0).
    let stbl = &trak.mdia.minf.stbl;
    let dts_shift = stbl
        .ctts
        .as_ref()
        .and_then(|c| c.entries.iter().map(|e| -i64::from(e.sample_offset)).max())
        .unwrap_or(0)
        .max(0);
    let min_cts = track
        .samples
        .first()
        .map_or(0, |s| -s.decode_timestamp - dts_shift);
    let mut edit_shift = 0i64;
    if let Some(elst) = trak.edts.as_ref().and_then(|e| e.elst.as_ref()) {
        let movie_ts = u64::from(mp4.moov.mvhd.timescale).max(1);
        let mut empty = 0u64;
        for e in &elst.entries {
            let is_empty = e.media_time == u64::MAX || e.media_time == u64::from(u32::MAX);
            if is_empty {
                empty = empty.saturating_add(e.segment_duration);
            } else {
                let empty_media =
                    (u128::from(empty) * u128::from(track.timescale) / u128::from(movie_ts)) as i64;
                edit_shift = i64::try_from(e.media_time).unwrap_or(i64::MAX) - empty_media;
                break;
            }
        }
    }
    let mut samples = Vec::with_capacity(track.samples.len());
    for s in &track.samples {
        if s.offset.checked_add(s.size).is_none_or(|end| end > size) {
            return Err(bad(format!(
                "sample {} lies outside the file ({} bytes at {}, the file has {size})",
                s.id, s.size, s.offset
            )));
        }
        samples.push(Sample {
            offset: s.offset,
            size: s.size as usize,
            pts: s.composition_timestamp + min_cts - edit_shift,
            sync: s.is_sync,
        });
    }
    if samples.is_empty() {
        return Err(bad("the video stream has no frames".into()));
    }
    Ok(Track {
        codec,
        samples,
        timescale: track.timescale,
    })
}

#[cfg(not(feature = "ffmpeg"))]
fn av1_decoder(threads: usize) -> std::result::Result<dav1d::Decoder, dav1d::Error> {
    let mut s = dav1d::Settings::new();
    s.set_n_threads(u32::try_from(threads).unwrap_or(u32::MAX));
    if threads == 1 {
        // One thread: no frame queue (each frame comes out as it is sent).
        s.set_max_frame_delay(1);
    }
    dav1d::Decoder::with_settings(&s)
}

fn h264_decoder() -> std::result::Result<H264Decoder, openh264::Error> {
    // Frames come out in presentation order; the ones the decoder holds
    // back for reordering are flushed at the end of the file.
    let config = DecoderConfig::new().flush_after_decode(Flush::NoFlush);
    H264Decoder::with_api_config(openh264::OpenH264API::from_source(), config)
}

impl NativeSource {
    /// Open `path` (named `field` in errors); `threads` AV1 decoder threads
    /// (0: one per core; H.264 decodes on one).
    pub(crate) fn open(path: &Path, field: &str, threads: usize) -> Result<Self> {
        let file = File::open(path).map_err(|e| Error::open(path, "video file", e))?;
        let track = read_track(path, field, &file)?;
        let bad = |m: String| Error::format(path, field, m);
        let codec = match track.codec {
            #[cfg(not(feature = "ffmpeg"))]
            TrackCodec::Av1 => Codec::Av1(
                av1_decoder(threads)
                    .map_err(|e| bad(format!("cannot start the AV1 decoder: {e}")))?,
            ),
            // rav1d defines dav1d's C API under dav1d's own symbol names
            // (`dav1d_open`, `dav1d_send_data`, ...). In a program that also
            // links FFmpeg, those definitions would take the place of the
            // system libdav1d that FFmpeg's AV1 decoder calls (a different
            // ABI version: it crashes), so builds with the `ffmpeg` feature
            // leave rav1d out and decode AV1 with FFmpeg.
            #[cfg(feature = "ffmpeg")]
            TrackCodec::Av1 => {
                let _ = threads;
                return Err(Error::unsupported(
                    path,
                    field,
                    "AV1 with the native decoder: builds with the `ffmpeg` feature leave \
                     rav1d out (its dav1d symbols would replace the libdav1d FFmpeg \
                     uses); decode AV1 with VideoBackend::Ffmpeg",
                ));
            }
            TrackCodec::H264 {
                length_size,
                params,
            } => Codec::H264(H264 {
                decoder: h264_decoder()
                    .map_err(|e| bad(format!("cannot start the H.264 decoder: {e}")))?,
                length_size,
                params,
                send_params: true,
                waiting: BinaryHeap::new(),
            }),
        };
        Ok(NativeSource {
            path: path.to_path_buf(),
            field: field.to_string(),
            file,
            samples: track.samples,
            next: 0,
            codec,
            out: Output {
                conv: YuvToRgb::bt601(false),
                timescale: track.timescale as f64,
                ready: VecDeque::new(),
            },
            drained: false,
            buf: Vec::new(),
            annexb: Vec::new(),
        })
    }

    /// Restart at the last keyframe presented at or before `t` seconds.
    pub(crate) fn seek(&mut self, t: f64) -> Result<()> {
        let target = (t.max(0.0) * self.out.timescale).floor() as i64;
        self.next = self
            .samples
            .iter()
            .rposition(|s| s.sync && s.pts <= target)
            .unwrap_or(0);
        self.out.ready.clear();
        self.drained = false;
        match &mut self.codec {
            #[cfg(not(feature = "ffmpeg"))]
            Codec::Av1(d) => {
                d.flush();
                // Anything still queued belongs to before the seek.
                while d.get_picture().is_ok() {}
            }
            Codec::H264(h) => {
                h.decoder = h264_decoder().map_err(|e| {
                    Error::format(
                        &self.path,
                        &self.field,
                        format!("cannot restart the H.264 decoder: {e}"),
                    )
                })?;
                h.send_params = true;
                h.waiting.clear();
            }
        }
        Ok(())
    }

    /// The next frame in presentation order; `None` at the end.
    pub(crate) fn next_frame(&mut self) -> Result<Option<(f64, RgbImage)>> {
        loop {
            if let Some(f) = self.out.ready.pop_front() {
                return Ok(Some(f));
            }
            if self.next < self.samples.len() {
                let i = self.next;
                self.next += 1;
                self.send(i)?;
            } else if !self.drained {
                self.drained = true;
                self.drain()?;
            } else {
                return Ok(None);
            }
        }
    }

    /// Send sample `i` to the decoder and collect the frames it gives.
    fn send(&mut self, i: usize) -> Result<()> {
        let s = self.samples[i];
        let mut data = std::mem::take(&mut self.buf);
        data.resize(s.size, 0);
        self.file
            .seek(SeekFrom::Start(s.offset))
            .and_then(|_| self.file.read_exact(&mut data))
            .map_err(|e| Error::io(&self.path, e))?;
        let (path, field) = (&self.path, &self.field);
        let bad = |m: String| Error::format(path, field, m);
        match &mut self.codec {
            // rav1d keeps the buffer until it is done with it.
            #[cfg(not(feature = "ffmpeg"))]
            Codec::Av1(d) => send_av1(d, data, s.pts, &mut self.out, &bad),
            Codec::H264(h) => {
                self.annexb.clear();
                if h.send_params {
                    self.annexb.extend_from_slice(&h.params);
                    h.send_params = false;
                }
                let ok = to_annexb(&data, h.length_size, &mut self.annexb);
                self.buf = data;
                if !ok {
                    return Err(bad(format!(
                        "corrupt video data: sample {i}'s NAL unit lengths overrun it"
                    )));
                }
                h.waiting.push(Reverse(s.pts));
                let (conv, annexb) = (&self.out.conv, &self.annexb);
                let frame = catch_unwind(AssertUnwindSafe(|| {
                    h.decoder
                        .decode(annexb)
                        .map(|o| o.map(|yuv| h264_rgb(conv, &yuv)))
                }))
                .map_err(|_| bad("corrupt video data: the H.264 decoder failed".into()))?
                .map_err(|e| bad(format!("corrupt video data: {e}")))?;
                if let Some(img) = frame {
                    push_h264(h, &mut self.out, img.map_err(bad)?, &bad)?;
                }
                Ok(())
            }
        }
    }

    /// The frames the decoder still holds after the last sample.
    fn drain(&mut self) -> Result<()> {
        let (path, field) = (&self.path, &self.field);
        let bad = |m: String| Error::format(path, field, m);
        match &mut self.codec {
            #[cfg(not(feature = "ffmpeg"))]
            Codec::Av1(d) => take_av1_pictures(d, &mut self.out, &bad),
            Codec::H264(h) => {
                let conv = &self.out.conv;
                let frames = catch_unwind(AssertUnwindSafe(|| {
                    h.decoder
                        .flush_remaining()
                        .map(|v| v.iter().map(|yuv| h264_rgb(conv, yuv)).collect::<Vec<_>>())
                }))
                .map_err(
                    |_| bad("video decode failed at the end: the H.264 decoder failed".into()),
                )?
                .map_err(|e| bad(format!("video decode failed at the end: {e}")))?;
                for img in frames {
                    push_h264(h, &mut self.out, img.map_err(bad)?, &bad)?;
                }
                Ok(())
            }
        }
    }
}

type Bad<'a> = dyn Fn(String) -> Error + 'a;

/// Queue an H.264 frame with the earliest presentation time waiting.
fn push_h264(h: &mut H264, out: &mut Output, img: RgbImage, bad: &Bad<'_>) -> Result<()> {
    let Reverse(pts) = h
        .waiting
        .pop()
        .ok_or_else(|| bad("corrupt video data: more frames than samples".into()))?;
    out.push(pts, img);
    Ok(())
}

#[cfg(not(feature = "ffmpeg"))]
fn send_av1(
    d: &mut dav1d::Decoder,
    data: Vec<u8>,
    pts: i64,
    out: &mut Output,
    bad: &Bad<'_>,
) -> Result<()> {
    let failed = || bad("corrupt video data: the AV1 decoder failed".into());
    let mut r = catch_unwind(AssertUnwindSafe(|| {
        d.send_data(data, None, Some(pts), None)
    }))
    .map_err(|_| failed())?;
    loop {
        match r {
            Ok(()) => break,
            Err(e) if e.is_again() => {
                // Frames are waiting: take them, then send the rest.
                take_av1_pictures(d, out, bad)?;
                r = catch_unwind(AssertUnwindSafe(|| d.send_pending_data()))
                    .map_err(|_| failed())?;
            }
            Err(e) => return Err(av1_error(e, bad)),
        }
    }
    take_av1_pictures(d, out, bad)
}

#[cfg(not(feature = "ffmpeg"))]
fn av1_error(e: dav1d::Error, bad: &Bad<'_>) -> Error {
    match e {
        dav1d::Error::UnsupportedBitstream => bad(
            "unsupported AV1 stream: the native decoder reads 8-bit AV1; distal-data's \
             `ffmpeg` feature reads the rest"
                .into(),
        ),
        e => bad(format!("corrupt video data: {e}")),
    }
}

#[cfg(not(feature = "ffmpeg"))]
/// Every picture the AV1 decoder has ready.
fn take_av1_pictures(d: &mut dav1d::Decoder, out: &mut Output, bad: &Bad<'_>) -> Result<()> {
    loop {
        let pic = match catch_unwind(AssertUnwindSafe(|| d.get_picture())) {
            Ok(Ok(p)) => p,
            Ok(Err(e)) if e.is_again() => return Ok(()),
            Ok(Err(e)) => return Err(av1_error(e, bad)),
            Err(_) => return Err(bad("corrupt video data: the AV1 decoder failed".into())),
        };
        let pts = pic
            .timestamp()
            .ok_or_else(|| bad("decoded frame has no timestamp".into()))?;
        let img = av1_rgb(&out.conv, &pic).map_err(bad)?;
        out.push(pts, img);
    }
}

/// Rewrite one mp4 sample (NAL units each after a `length_size`-byte
/// big-endian length) as Annex B (each after a start code), appended to
/// `out`; false when a length overruns the sample.
fn to_annexb(sample: &[u8], length_size: usize, out: &mut Vec<u8>) -> bool {
    let mut rest = sample;
    while !rest.is_empty() {
        if rest.len() < length_size {
            return false;
        }
        let (len, tail) = rest.split_at(length_size);
        let n = len.iter().fold(0usize, |a, &b| (a << 8) | usize::from(b));
        if n > tail.len() {
            return false;
        }
        out.extend_from_slice(&[0, 0, 0, 1]);
        out.extend_from_slice(&tail[..n]);
        rest = &tail[n..];
    }
    true
}

fn h264_rgb(conv: &YuvToRgb, yuv: &DecodedYUV<'_>) -> std::result::Result<RgbImage, String> {
    let (w, h) = yuv.dimensions();
    let (ys, us, vs) = yuv.strides();
    let mut data = Vec::new();
    conv.convert(
        w,
        h,
        (yuv.y(), ys),
        Some(((yuv.u(), us), (yuv.v(), vs))),
        (1, 1),
        &mut data,
    )?;
    rgb_image(w, h, data)
}

#[cfg(not(feature = "ffmpeg"))]
fn av1_rgb(conv: &YuvToRgb, pic: &dav1d::Picture) -> std::result::Result<RgbImage, String> {
    use dav1d::{PixelLayout, PlanarImageComponent as C};
    if pic.bit_depth() != 8 {
        return Err(format!(
            "{}-bit AV1: the native decoder reads 8-bit video; distal-data's `ffmpeg` \
             feature reads the rest",
            pic.bit_depth()
        ));
    }
    let (w, h) = (pic.width() as usize, pic.height() as usize);
    let y = pic.plane(C::Y);
    let ys = pic.stride(C::Y) as usize;
    let ss = match pic.pixel_layout() {
        PixelLayout::I420 => Some((1, 1)),
        PixelLayout::I422 => Some((1, 0)),
        PixelLayout::I444 => Some((0, 0)),
        PixelLayout::I400 => None,
    };
    let mut data = Vec::new();
    match ss {
        Some(ss) => {
            let (u, v) = (pic.plane(C::U), pic.plane(C::V));
            let (us, vs) = (pic.stride(C::U) as usize, pic.stride(C::V) as usize);
            conv.convert(w, h, (&y, ys), Some(((&u, us), (&v, vs))), ss, &mut data)?;
        }
        None => conv.convert(w, h, (&y, ys), None, (0, 0), &mut data)?,
    }
    rgb_image(w, h, data)
}

fn rgb_image(w: usize, h: usize, data: Vec<u8>) -> std::result::Result<RgbImage, String> {
    if w == 0 || h == 0 {
        return Err("decoded an empty frame".into());
    }
    let dims = u32::try_from(w).ok().zip(u32::try_from(h).ok());
    let (w, h) = dims.ok_or_else(|| format!("decoded frame of {w}x{h} is too large"))?;
    RgbImage::new(w, h, data).map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn annexb_from_length_prefixed_nal_units() {
        let mut out = Vec::new();
        assert!(to_annexb(
            &[0, 0, 0, 2, 0x65, 1, 0, 0, 0, 1, 0x41],
            4,
            &mut out
        ));
        assert_eq!(out, [0, 0, 0, 1, 0x65, 1, 0, 0, 0, 1, 0x41]);
        out.clear();
        assert!(to_annexb(&[0, 1, 9], 2, &mut out));
        assert_eq!(out, [0, 0, 0, 1, 9]);
        // A length past the end, or a cut length prefix.
        assert!(!to_annexb(&[0, 0, 0, 5, 1], 4, &mut Vec::new()));
        assert!(!to_annexb(&[0, 0, 0, 1, 1, 0, 0], 4, &mut Vec::new()));
    }
}
