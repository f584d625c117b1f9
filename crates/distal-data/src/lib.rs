//! LeRobot datasets for DistAL: write and read LeRobot's codebase
//! **v3.0** format with images stored in the parquet files (LeRobot's
//! `image` dtype).
//!
//! - [`DatasetWriter`] records episodes frame by frame and writes, on
//!   [`finish`](DatasetWriter::finish), a dataset that
//!   `lerobot.datasets.lerobot_dataset.LeRobotDataset(repo_id, root=…)`
//!   (lerobot 0.4.4) loads: `meta/info.json`, `meta/stats.json`,
//!   `meta/tasks.parquet`, `meta/episodes/chunk-NNN/file-NNN.parquet` and
//!   `data/chunk-NNN/file-NNN.parquet`, rolling over to new files at
//!   `data_files_size_in_mb` as LeRobot does. Output is atomic at the
//!   dataset level.
//! - [`Dataset`] opens such a dataset (distal's or LeRobot's), validates
//!   the metadata against itself and the data files' footers, and reads
//!   frames by episode or by global index range as typed [`Column`]s,
//!   decoding PNG images to [`RgbImage`]. It reads only the file, row
//!   groups and columns it needs.
//! - distal's per-episode facts (success, variant, hidden parameters) go
//!   in its own sidecar file, [`sidecar`], which LeRobot ignores.
//!
//! Not here yet (issue #6): v2.1 datasets, video features, sidecar
//! columns, the CLI. The reader already parses `video` features and the
//! episodes' `videos/*` columns so that they can be added without a new
//! model.
//!
//! The on-disk details, and how they were checked against LeRobot, are in
//! the crate's `README.md`.

#![warn(missing_docs)]

mod arrowutil;
pub mod copy;
mod error;
mod feature;
pub mod frametable;
mod imagecodec;
mod info;
pub mod labels;
mod reader;
pub mod sidecar;
pub mod stats;
mod v21;
mod value;
mod video;
mod videoenc;
mod writer;

pub use copy::{ColumnNaming, write_copy_with_columns, write_copy_with_sidecar};
pub use error::{Error, Result};
pub use feature::{DEFAULT_FEATURES, Dtype, FeatureSpec};
pub use frametable::{TableColumn, write_frame_table};
pub use imagecodec::PngCompression;
pub use info::{
    CODEBASE_VERSION, CODEBASE_VERSION_V21, DEFAULT_CHUNKS_SIZE, DEFAULT_DATA_FILE_SIZE_IN_MB,
    DEFAULT_DATA_PATH, DEFAULT_VIDEO_PATH, EPISODES_PATH, INFO_PATH, Info, STATS_PATH, TASKS_PATH,
};
pub use labels::{SuccessLabels, VARIANT_NAMES_PATH};
pub use reader::{Dataset, Episode, FrameStream, Frames, VideoSpan};
pub use stats::FeatureStats;
pub use value::{Column, Frame, RgbImage, Value};
pub use video::{DEFAULT_FRAME_CACHE_BYTES, decode_all_frames};
pub use videoenc::VideoCodec;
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
