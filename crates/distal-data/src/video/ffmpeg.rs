//! The FFmpeg decoder (the `ffmpeg` feature): demux and decode through
//! the system FFmpeg with `ffmpeg-next`, convert to RGB8 with libswscale.

use std::path::{Path, PathBuf};
use std::sync::Once;

use ff::format::Pixel;
use ff::software::scaling;
use ffmpeg_next as ff;

use crate::error::{Error, Result};
use crate::value::RgbImage;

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

/// Demuxer, decoder and RGB converter for the first video stream of an mp4.
pub(crate) struct FfmpegSource {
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
    eof: bool,
}

impl FfmpegSource {
    /// Open `path` (named `field` in errors); `threads` decoder threads
    /// (0: FFmpeg's choice).
    pub(crate) fn open(path: &Path, field: &str, threads: usize) -> Result<Self> {
        init();
        let bad = |m: String| Error::format(path, field, m);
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
        Ok(FfmpegSource {
            path: path.to_path_buf(),
            field: field.to_string(),
            input,
            stream,
            time_base,
            decoder,
            scaler: None,
            frame: ff::frame::Video::empty(),
            rgb: ff::frame::Video::empty(),
            eof: false,
        })
    }

    fn err(&self, m: String) -> Error {
        Error::format(&self.path, &self.field, m)
    }

    /// Restart at the last keyframe at or before `t` seconds.
    pub(crate) fn seek(&mut self, t: f64) -> Result<()> {
        let us = (t.max(0.0) * 1e6).floor() as i64;
        self.input
            .seek(us, ..us + 1)
            .map_err(|e| self.err(format!("seek to {t:.4} s failed: {e}")))?;
        self.decoder.flush();
        self.eof = false;
        Ok(())
    }

    /// The next frame in presentation order; `None` at the end.
    pub(crate) fn next_frame(&mut self) -> Result<Option<(f64, RgbImage)>> {
        loop {
            match self.decoder.receive_frame(&mut self.frame) {
                Ok(()) => {
                    let pts = self
                        .frame
                        .timestamp()
                        .or(self.frame.pts())
                        .ok_or_else(|| self.err("decoded frame has no timestamp".into()))?;
                    let t = pts as f64 * self.time_base;
                    return Ok(Some((t, self.convert_rgb()?)));
                }
                Err(ff::Error::Eof) => return Ok(None),
                Err(ff::Error::Other { errno }) if errno == ff::util::error::EAGAIN => {}
                Err(e) => return Err(self.err(format!("video decode failed: {e}"))),
            }
            if self.eof {
                return Ok(None);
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
}
