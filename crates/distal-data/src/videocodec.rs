//! The codec of video features written by [`crate::DatasetWriter`].

/// The codec of video features written by [`crate::DatasetWriter`]
/// (encoding needs the `ffmpeg` feature).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum VideoCodec {
    /// AV1 (LeRobot's default): FFmpeg's `libsvtav1`, else `libaom-av1`.
    Av1,
    /// H.264: FFmpeg's `libx264`, else `libopenh264`.
    H264,
}

impl VideoCodec {
    /// `video.codec` in `info.json`, as LeRobot records it.
    pub fn info_name(self) -> &'static str {
        match self {
            VideoCodec::Av1 => "av1",
            VideoCodec::H264 => "h264",
        }
    }
}

impl std::str::FromStr for VideoCodec {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "av1" | "libsvtav1" => Ok(VideoCodec::Av1),
            "h264" | "libx264" => Ok(VideoCodec::H264),
            other => Err(format!("unknown video codec {other:?} (av1 or h264)")),
        }
    }
}
