//! LeRobot datasets for DistAL: read LeRobot's codebase **v3.0** and
//! **v2.1** datasets, write v3.0, with camera images stored as PNG in the
//! parquet files (LeRobot's `image` dtype) or as AV1/H.264 mp4 (`video`).
//!
//! - [`DatasetWriter`] records episodes frame by frame and writes, on
//!   [`finish`](DatasetWriter::finish), a dataset that
//!   `lerobot.datasets.lerobot_dataset.LeRobotDataset(repo_id, root=…)`
//!   (lerobot 0.4.4) loads: `meta/info.json`, `meta/stats.json`,
//!   `meta/tasks.parquet`, `meta/episodes/chunk-NNN/file-NNN.parquet`,
//!   `data/chunk-NNN/file-NNN.parquet` and, with
//!   [`WriterOptions::video`], `videos/<key>/chunk-NNN/file-NNN.mp4`,
//!   rolling over to new files as LeRobot does. Output is atomic at the
//!   dataset level.
//! - [`Dataset`] opens a v3.0 or v2.1 dataset (distal's or LeRobot's),
//!   validates the metadata against itself and the data files' footers,
//!   and reads frames by episode or by global index range as typed
//!   [`Column`]s, decoding PNG images and mp4 video frames (only the
//!   cameras asked for, through a bounded frame cache) to [`RgbImage`];
//!   [`Dataset::stream`] reads sequential batches with the decoders kept
//!   open. It reads only the files, row groups and columns it needs.
//! - [`Dataset::success_labels`] finds per-episode success (columns,
//!   episode fields, or a mapping file; see [`labels`]);
//!   [`Dataset::variant_names`] reads `meta/variant_names.json`.
//! - distal's per-episode facts (success, variant, hidden parameters) go
//!   in its own sidecar file, [`sidecar`], which LeRobot ignores; its
//!   per-frame results go to [`write_frame_table`] files, or into a copy of
//!   the dataset ([`copy`]), never into the input.
//!
//! The on-disk details, and how they were checked against LeRobot, are in
//! the crate's `README.md` and `docs/FORMATS.md`.

#![warn(missing_docs)]

mod arrowutil;
pub mod copy;
mod episode;
mod error;
mod feature;
pub mod frametable;
mod fsutil;
mod imagecodec;
mod info;
pub mod labels;
mod meta_v30;
mod reader;
pub mod sidecar;
pub mod stats;
mod v21;
mod value;
mod video;
mod videocodec;
#[cfg(feature = "ffmpeg")]
mod videoenc;
#[cfg(not(feature = "ffmpeg"))]
#[path = "videoenc_none.rs"]
mod videoenc;
mod writer;

pub use copy::{
    ColumnNaming, check_copy_with_columns, write_copy_with_columns, write_copy_with_sidecar,
};
pub use episode::{Episode, VideoSpan};
pub use error::{Error, Result};
pub use feature::{DEFAULT_FEATURES, Dtype, FeatureSpec};
pub use frametable::{FrameTable, TableColumn, read_frame_table, write_frame_table};
pub use imagecodec::PngCompression;

/// Encode an image as PNG (LeRobot's default compression).
pub fn encode_png(img: &RgbImage) -> Result<Vec<u8>> {
    imagecodec::encode_png(img, PngCompression::default())
        .map_err(|e| Error::Usage(format!("PNG encoding failed: {e}")))
}
pub use info::{
    CODEBASE_VERSION, CODEBASE_VERSION_V21, DEFAULT_CHUNKS_SIZE, DEFAULT_DATA_FILE_SIZE_IN_MB,
    DEFAULT_DATA_PATH, DEFAULT_VIDEO_PATH, EPISODES_PATH, INFO_PATH, Info, STATS_PATH, TASKS_PATH,
};
pub use labels::{SuccessLabels, VARIANT_NAMES_PATH};
pub use reader::{Dataset, FrameStream, Frames};
pub use stats::FeatureStats;
pub use value::{Column, Frame, RgbImage, Value};
pub use video::{
    DEFAULT_FRAME_CACHE_BYTES, VideoBackend, decode_all_frames, decode_all_frames_with,
    decode_frames_with,
};
pub use videocodec::VideoCodec;
pub use writer::{DatasetWriter, WriterOptions};

#[cfg(test)]
mod tests {
    fn send_sync<T: Send + Sync>() {}
    fn send<T: Send>() {}

    #[test]
    fn thread_safety() {
        // A Dataset is shared by loader threads; errors cross threads.
        send_sync::<crate::Dataset>();
        send_sync::<crate::Error>();
        send::<crate::DatasetWriter>();
        send::<crate::FrameStream<'static>>();
    }
}
