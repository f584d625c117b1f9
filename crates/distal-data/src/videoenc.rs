//! Encode RGB8 frames to an mp4 (AV1 or H.264, yuv420p) through
//! `ffmpeg-next`, with LeRobot's encoder settings (`g = 2`, `crf = 30`;
//! SVT-AV1 preset 12). Only with the `ffmpeg` feature (`videoenc_none.rs`
//! stands in without it).

use std::path::{Path, PathBuf};

use ff::Rational;
use ff::format::Pixel;
use ff::software::scaling;
use ffmpeg_next as ff;

use crate::error::{Error, Result};
use crate::value::RgbImage;
use crate::videocodec::VideoCodec;

/// FFmpeg's encoders for `codec`, in order of preference.
fn encoders(codec: VideoCodec) -> &'static [&'static str] {
    match codec {
        VideoCodec::Av1 => &["libsvtav1", "libaom-av1"],
        VideoCodec::H264 => &["libx264", "libopenh264"],
    }
}

pub(crate) struct VideoEncoder {
    path: PathBuf,
    field: String,
    octx: ff::format::context::Output,
    enc: ff::encoder::video::Encoder,
    scaler: crate::video::ffmpeg::Scaler,
    stream: usize,
    enc_tb: Rational,
    st_tb: Rational,
    width: u32,
    height: u32,
    frames: i64,
    bytes: u64,
}

impl std::fmt::Debug for VideoEncoder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VideoEncoder")
            .field("path", &self.path)
            .field("frames", &self.frames)
            .finish_non_exhaustive()
    }
}

impl VideoEncoder {
    pub(crate) fn create(
        path: &Path,
        field: &str,
        codec: VideoCodec,
        width: u32,
        height: u32,
        fps: u32,
    ) -> Result<Self> {
        crate::video::ffmpeg::init();
        let bad = |m: String| Error::format(path, field, m);
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        }
        let mut octx =
            ff::format::output(&path).map_err(|e| bad(format!("cannot create mp4: {e}")))?;
        let global = octx
            .format()
            .flags()
            .contains(ff::format::Flags::GLOBAL_HEADER);
        let fps_i = i32::try_from(fps).map_err(|_| bad(format!("fps {fps} too large")))?;
        let enc_tb = Rational(1, fps_i);
        // The first encoder of the codec that this FFmpeg has and that
        // opens at this size (Debian 12's SVT-AV1 1.4 needs >= 64x64;
        // libaom then takes over).
        let mut tried = Vec::new();
        let mut opened = None;
        for name in encoders(codec) {
            let Some(c) = ff::encoder::find_by_name(name) else {
                tried.push(format!("{name}: not in this FFmpeg"));
                continue;
            };
            let mut enc = match ff::codec::context::Context::new_with_codec(c)
                .encoder()
                .video()
            {
                Ok(e) => e,
                Err(e) => {
                    tried.push(format!("{name}: {e}"));
                    continue;
                }
            };
            enc.set_width(width);
            enc.set_height(height);
            enc.set_format(Pixel::YUV420P);
            enc.set_time_base(enc_tb);
            enc.set_frame_rate(Some(Rational(fps_i, 1)));
            enc.set_gop(2);
            if global {
                enc.set_flags(ff::codec::Flags::GLOBAL_HEADER);
            }
            let mut opts = ff::Dictionary::new();
            opts.set("crf", "30");
            match *name {
                "libsvtav1" => opts.set("preset", "12"),
                "libaom-av1" => {
                    opts.set("cpu-used", "8");
                    opts.set("row-mt", "1");
                }
                _ => {}
            }
            match enc.open_with(opts) {
                Ok(e) => {
                    opened = Some((c, e));
                    break;
                }
                Err(e) => tried.push(format!("{name}: {e}")),
            }
        }
        let (c, enc) = opened.ok_or_else(|| {
            bad(format!(
                "no {codec:?} encoder opens for {width}x{height}: {}",
                tried.join("; ")
            ))
        })?;
        let stream = {
            let mut ost = octx
                .add_stream(c)
                .map_err(|e| bad(format!("cannot add a video stream: {e}")))?;
            ost.set_parameters(&enc);
            ost.set_time_base(enc_tb);
            ost.index()
        };
        octx.write_header()
            .map_err(|e| bad(format!("cannot write the mp4 header: {e}")))?;
        let st_tb = octx.stream(stream).expect("added above").time_base();
        let scaler = scaling::Context::get(
            Pixel::RGB24,
            width,
            height,
            Pixel::YUV420P,
            width,
            height,
            scaling::Flags::BILINEAR,
        )
        .map_err(|e| bad(format!("cannot convert RGB to yuv420p: {e}")))?;
        Ok(VideoEncoder {
            path: path.to_path_buf(),
            field: field.to_string(),
            octx,
            enc,
            scaler: crate::video::ffmpeg::Scaler(scaler),
            stream,
            enc_tb,
            st_tb,
            width,
            height,
            frames: 0,
            bytes: 0,
        })
    }

    fn err(&self, m: String) -> Error {
        Error::format(&self.path, &self.field, m)
    }

    /// Frames written so far (the next frame's index).
    pub(crate) fn frames(&self) -> i64 {
        self.frames
    }

    /// Encoded bytes so far (the mp4's size less its small header).
    pub(crate) fn bytes(&self) -> u64 {
        self.bytes
    }

    pub(crate) fn push(&mut self, img: &RgbImage) -> Result<()> {
        if (img.width(), img.height()) != (self.width, self.height) {
            return Err(Error::input(
                &self.field,
                format!(
                    "image is {}x{} (HxW), the video is {}x{}",
                    img.height(),
                    img.width(),
                    self.height,
                    self.width
                ),
            ));
        }
        let mut rgb = ff::frame::Video::new(Pixel::RGB24, self.width, self.height);
        let stride = rgb.stride(0);
        let row = self.width as usize * 3;
        {
            let dst = rgb.data_mut(0);
            for (y, src) in img.as_bytes().chunks_exact(row).enumerate() {
                dst[y * stride..y * stride + row].copy_from_slice(src);
            }
        }
        let mut yuv = ff::frame::Video::empty();
        self.scaler
            .0
            .run(&rgb, &mut yuv)
            .map_err(|e| Error::format(&self.path, &self.field, format!("RGB to yuv420p: {e}")))?;
        yuv.set_pts(Some(self.frames));
        self.enc
            .send_frame(&yuv)
            .map_err(|e| Error::format(&self.path, &self.field, format!("encoding: {e}")))?;
        self.frames += 1;
        self.drain()
    }

    fn drain(&mut self) -> Result<()> {
        let mut pkt = ff::Packet::empty();
        while self.enc.receive_packet(&mut pkt).is_ok() {
            self.bytes += pkt.size() as u64;
            pkt.set_stream(self.stream);
            pkt.rescale_ts(self.enc_tb, self.st_tb);
            pkt.write_interleaved(&mut self.octx)
                .map_err(|e| Error::format(&self.path, &self.field, format!("writing mp4: {e}")))?;
        }
        Ok(())
    }

    pub(crate) fn finish(mut self) -> Result<()> {
        self.enc
            .send_eof()
            .map_err(|e| self.err(format!("flushing the encoder: {e}")))?;
        self.drain()?;
        self.octx
            .write_trailer()
            .map_err(|e| Error::format(&self.path, &self.field, format!("finishing mp4: {e}")))
    }
}
