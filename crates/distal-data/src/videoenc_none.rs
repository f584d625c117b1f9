//! Without the `ffmpeg` feature there is no video encoder: creating one
//! fails with an error naming the feature, and no encoder value can exist
//! (the type has no values), so the writer's encoding paths cannot run.

use std::path::Path;

use crate::error::Result;
use crate::value::RgbImage;
use crate::videocodec::VideoCodec;

/// No encoder in this build (an empty enum: never constructed).
#[derive(Debug)]
pub(crate) enum VideoEncoder {}

impl VideoEncoder {
    pub(crate) fn create(
        _path: &Path,
        _field: &str,
        codec: VideoCodec,
        _width: u32,
        _height: u32,
        _fps: u32,
    ) -> Result<Self> {
        Err(crate::video::needs_ffmpeg(&format!(
            "writing video ({} mp4)",
            codec.info_name()
        )))
    }

    pub(crate) fn frames(&self) -> i64 {
        match *self {}
    }

    pub(crate) fn bytes(&self) -> u64 {
        match *self {}
    }

    pub(crate) fn push(&mut self, _img: &RgbImage) -> Result<()> {
        match *self {}
    }

    pub(crate) fn finish(self) -> Result<()> {
        match self {}
    }
}
